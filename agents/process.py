"""`tubempc agent`: one or several agents in one process over Zenoh; transport only.

Each hosted agent is an `AgentSession` with its own keys, liveliness token and
controller, so moving one to another host changes nothing.  The loop: drain every
event into the sessions (solutions included), answer the newest states (`respond`:
microseconds), then hand every solve that can start to the solver (agents/worker.py:
a forked process by default), round robin over the hosted agents.
"""
from __future__ import annotations

import logging
import time

import zenoh

from tubempc.agents.controller import AgentController, InfeasibleStart
from tubempc.problem.tube import DesignError, design_agent_cached
from tubempc.agents.worker import make_solver
from tubempc.protocol.net import NetError, Shell, config, open_session, set_rt_priority
from tubempc.problem.scenario import Scenario
from tubempc.protocol import keys
from tubempc.agents.session import AgentSession, commands_message
from tubempc.protocol.rules import JOIN_TIMEOUT

log = logging.getLogger("tubempc.agent")


class AgentFailure(RuntimeError):
    pass


def build_session(scn: Scenario, agent_id: int, run: str, solver: str | None, join_timeout: float) -> AgentSession:
    """Agent i's design and controller, built before the start so that the solver build is off the critical
    path (the discovered neighbours and their announced tubes are checked at the start)."""
    try:
        spec = scn.agent(agent_id)
    except KeyError:
        raise AgentFailure(f"agent id {agent_id} is not in {scn.path} (ids: {list(scn.ids)})") from None
    try:
        d = design_agent_cached(scn, spec, scn.graph[agent_id])
    except DesignError as exc:
        raise AgentFailure(str(exc)) from None
    ctrl = AgentController(scn, d, {j: d.z_tilde for j in d.neighbours}, solver)

    def make(z, rank):
        return AgentController(scn, d, z, solver, rank)
    return AgentSession(scn, d, ctrl, run, make, join_timeout)


SUBMIT_BURST = 4  # jobs prepared per pass of the loop: the states that arrive meanwhile wait for at most these


class AgentHost:
    def __init__(self, sessions: list[AgentSession], shell: Shell, solver):
        self.sessions, self.shell = sessions, shell
        self.by_id = {s.id: s for s in sessions}
        self.done: dict[int, object] = {}
        self.jobs: dict[int, object] = {}  # agent id -> its job out with the solver
        self.solver = solver  # agents/worker.py: where the solves run
        self.solver.attach(shell.inbox.put)
        self._next = 0
        self.states_key = keys.states(sessions[0].run)

    def _route(self, ev, now: float) -> None:
        kind, key, value = ev
        if kind == "solved":
            s = self.by_id[key]
            job = self.jobs.pop(key)
            if s.id not in self.done:
                self._perform(s, s.finish_work(job, value, now))
            return
        if kind == "solver_failed":
            raise AgentFailure(f"agent {key}: solve failed: {value}" if key else value)
        for s in self._targets(key):
            if s.id in self.done:
                continue
            acts = s.receive_message(key, value, now) if kind == "msg" else s.receive_liveliness(key, value, now)
            self._perform(s, acts)

    def _targets(self, key: str) -> list[AgentSession]:
        """The hosted sessions an event is for: plans to the agents that subscribed to them, near-key plans
        to the agents subscribed to their cell, a token alive/sub/<s>/<p> to p, the rest to all (a stray
        message goes to one session, which rejects and counts it)."""
        if key == self.states_key:
            return self.sessions
        parts = key.split("/")
        try:
            if len(parts) == 5 and parts[2] == "agent" and parts[4] == "plan":
                j = int(parts[3])
                subs = [s for s in self.sessions if s.ctrl is not None and j in s.ctrl.neighbours]
                return subs or self.sessions[:1]
            if len(parts) == 6 and parts[2:4] == ["alive", "sub"] and int(parts[5]) in self.by_id:
                return [self.by_id[int(parts[5])]]
            if len(parts) == 6 and parts[2] == "near":  # to the sessions subscribed to its cell, but its sender
                cell, j = (int(parts[3]), int(parts[4])), int(parts[5])
                subs = [s for s in self.sessions if cell in s.near_cells and s.id != j]
                return subs if subs or j in self.by_id else self.sessions[:1]
        except ValueError:
            return self.sessions[:1]
        return self.sessions

    def _perform(self, s: AgentSession, acts) -> None:
        if not acts:
            return
        self.shell.finished = None
        self.shell.perform(acts, lambda replies: s.receive_replies(replies, time.monotonic()))
        if self.shell.finished is not None:
            self.done[s.id] = self.shell.finished

    def _send_answers(self) -> None:
        """This pass's commands of every hosted agent as one message (one per process and pass, not per agent)."""
        if self.shell.answers:
            answers, self.shell.answers = self.shell.answers, []
            self.shell.perform(commands_message(answers, self.by_id))

    def _submit(self, limit: int = SUBMIT_BURST) -> bool:
        """Hand up to `limit` solves that can start to the solver, round robin over the hosted agents, and
        none once a state is waiting (an inline solve holds the loop); True if more could start (the loop
        comes back at once, after the states that arrived meanwhile)."""
        live = [s for s in self.sessions if s.id not in self.done]
        n = len(live)
        for k in range(n):
            s = live[(self._next + k) % n]
            if s.id in self.jobs or not s.can_work():
                continue
            if limit == 0 or self.shell.inbox.urgent_waiting():
                self._next = (self._next + k) % n
                return True
            job = s.begin_work(time.monotonic())
            self.jobs[s.id] = job
            self.solver.submit(s.id, job)
            limit -= 1
        self._next = (self._next + 1) % max(n, 1)
        return False

    def _answer(self, live: list[AgentSession]) -> None:
        """The newest states answered (microseconds each), all in one Commands message, plus the time-outs."""
        now = time.monotonic()
        for s in live:
            if s.id not in self.done:
                self._perform(s, s.respond(now) + s.advance(now))
        self._send_answers()

    def run(self) -> None:
        for s in self.sessions:
            self._perform(s, s.start(time.monotonic()))
        more = False
        while len(self.done) < len(self.sessions):
            live = [s for s in self.sessions if s.id not in self.done]
            deadlines = [d for d in (s.next_deadline() for s in live) if d is not None]
            wait = 0.0 if more else (min(deadlines) - time.monotonic()) if deadlines else 0.5
            ev = self.shell.inbox.get(max(wait, 0.0))
            answered = False  # the last event was a state, answered at once
            while ev is not None:  # drain: newest state wins
                try:
                    self._route(ev, time.monotonic())
                except InfeasibleStart as exc:
                    raise AgentFailure(str(exc)) from None
                answered = ev[1] == self.states_key
                if answered:  # the feedback first, before the plans and solutions queued behind
                    self._answer(live)
                ev = self.shell.inbox.get(None)
            if not answered:  # a plan or solution may have made a waiting state answerable; time-outs
                self._answer(live)
            more = self._submit()
        failed = [f for f in self.done.values() if f.status != "completed"]
        if failed:
            raise AgentFailure(failed[0].reason)


MAX_IDS = 100000  # agents one process may host: a bound checked before any range is listed (B3)


def parse_ids(text: str) -> list[int]:
    """'3', '1-25' or '1,4,7-9' -> ids; the ranges are checked as numbers before they are listed."""
    bounds: list[tuple[int, int]] = []
    try:
        if len(text) > 4096:
            raise ValueError
        for part in text.split(","):
            lo, _, hi = part.strip().partition("-")
            a, b = int(lo), int(hi or lo)
            if a < 1 or b < a or b > keys.MAX_AGENT_ID:
                raise ValueError
            bounds.append((a, b))
    except ValueError:
        raise ValueError(f"invalid agent ids {text[:100]!r}: expected e.g. 3, 1-25 or 1,4,7-9") from None
    if sum(b - a + 1 for a, b in bounds) > MAX_IDS:
        raise ValueError(f"invalid agent ids {text[:100]!r}: more than {MAX_IDS} agents in one process")
    out = [i for a, b in bounds for i in range(a, b + 1)]
    if len(set(out)) != len(out):
        raise ValueError(f"invalid agent ids {text[:100]!r}: an id appears twice")
    return out


def main(scn: Scenario, agent_ids: list[int], run: str, listen, connect, zenoh_config, mode, solver=None,
         join_timeout: float = JOIN_TIMEOUT, solve_in: str = "worker", rt_priority: int | None = None) -> None:
    sessions = [build_session(scn, i, run, solver, join_timeout) for i in agent_ids]
    conf = config(listen, connect, zenoh_config, mode)
    placement = make_solver(solve_in, {s.id: s.ctrl_ready.ocp for s in sessions})  # forks before Zenoh starts
    try:
        set_rt_priority(rt_priority)  # this thread and Zenoh's; the solver process, forked, stays SCHED_OTHER
        session = open_session(conf)
        try:
            shell = Shell(session, log)
            try:
                AgentHost(sessions, shell, placement).run()
            finally:
                shell.close()
        finally:
            session.close()
    finally:
        placement.close()


__all__ = ["AgentFailure", "AgentHost", "main", "NetError", "parse_ids", "zenoh"]
