"""`tubempc agent`: one or several agents in one process over Zenoh; transport only.

Each hosted agent is an `AgentSession` with its own keys, liveliness token and
controller, so moving one to another host changes nothing.  The loop: drain every
event into the sessions (solutions included), answer the newest states (`respond`:
microseconds), then hand every solve that can start to the solver (agents/worker.py:
a forked process by default), round robin over the hosted agents.
"""
from __future__ import annotations

import gc
import logging
import threading
import time

import zenoh

from tubempc.agents import codegen, tick
from tubempc.agents.controller import AgentController, InfeasibleStart
from tubempc.problem.tube import DesignError, design_agent_cached
from tubempc.agents.worker import SolverExited, make_solver
from tubempc.protocol.net import NetError, Shell, config, open_session, set_rt_priority
from tubempc.problem.scenario import Scenario
from tubempc.protocol import keys
from tubempc.protocol.actions import Answer, Publish
from tubempc.agents.session import AgentSession, commands_message, quick_commands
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


SUBMIT_BURST = 4  # jobs handed to the solver per pass of the loop
SIMPLE = frozenset({"Publish", "Answer", "Log"})  # what the feedback handler may carry out on its callback thread


class AgentHost:
    """The sessions of one process between its two threads of control.

    The states are answered where they arrive (`_on_states`, on the subscription's callback thread: one
    wake-up per tick, none of the loop); the loop (`run`) takes the rest (plans, tokens, solutions,
    time-outs) and hands the solves to the solver.  `lock` guards the sessions; `sending` keeps their
    actions in order, and is never taken while `lock` is held; a common tick's commands go out without it
    when no command waits before them (`answers_out`), so a flush of plans does not delay them.  A Query
    (which waits for replies from Zenoh's threads) is carried out by the loop only."""

    def __init__(self, sessions: list[AgentSession], shell: Shell, solver, tick=None):
        self.sessions, self.shell, self.tick = sessions, shell, tick  # tick: agents/tick.py's C tick, or None
        self.by_id = {s.id: s for s in sessions}
        self.ids = tuple(self.by_id)  # the hosted ids, as the commands key names them
        self.live = list(sessions)  # those not done (_finished)
        self.done: dict[int, object] = {}
        self.jobs: dict[int, object] = {}  # agent id -> its job out with the solver
        self.solver = solver  # agents/worker.py: where the solves run
        self.solver.attach(shell.inbox.put)
        self._next = 0
        self.states_key = keys.states(sessions[0].run)
        self.lock, self.sending = threading.Lock(), threading.Lock()
        self.out: list[tuple[AgentSession, list]] = []  # actions not carried out yet, in order
        self.answers_out = False  # a flush under way holds commands not sent yet (_on_states then keeps the order)
        self.templates: dict = {}  # the last Commands sent, for the next (agents.session.commands_message)
        self._plan_subs: dict[int, list[AgentSession]] = {}  # agent j -> the hosted sessions reading its plans
        self.dirty: set[int] = set(self.by_id)  # sessions whose can_work may have turned since last asked (_submit)

    # ------------------------------------------------------------ the sessions (under lock)
    def _take(self, s: AgentSession, acts: list) -> None:
        self.dirty.add(s.id)  # it was called: what can_work reads may have changed
        if acts:
            self._finished(s, acts)
            self.out.append((s, acts))

    def _finished(self, s: AgentSession, acts: list) -> None:
        for a in acts:
            if type(a).__name__ == "Finish" and s.id not in self.done:
                self.done[s.id] = a
                self.live = [s for s in self.sessions if s.id not in self.done]

    def _route(self, ev, now: float) -> None:
        kind, key, value = ev
        if kind == "solved":
            s = self.by_id[key]
            job = self.jobs.pop(key)
            if s.id not in self.done:
                self._take(s, s.finish_work(job, value, now))
            return
        if kind == "solver_failed":
            raise AgentFailure(f"agent {key}: solve failed: {value}" if key else value)
        for s in self._targets(key):
            if s.id in self.done:
                continue
            self._take(s, s.receive_message(key, value, now) if kind == "msg" else s.receive_liveliness(key, value, now))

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
                subs = self._plan_subs.get(j)
                if subs is None:
                    subs = [s for s in self.sessions if s.ctrl is not None and j in s.ctrl.neighbours]
                    if all(s.ctrl is not None for s in self.sessions) and len(self._plan_subs) < len(self.sessions) \
                            * 64:  # once joined, a session's neighbours are fixed (AgentSession._join runs once)
                        self._plan_subs[j] = subs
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

    def _answer(self, now: float) -> None:
        """The newest states answered (microseconds each), plus the time-outs: only the sessions with a state
        pending or a deadline passed (respond and advance return [] and change nothing for the others)."""
        for s in self.sessions:
            if s.id not in self.done:
                dl = s.next_deadline()
                if s.state is not None or (dl is not None and now >= dl):
                    self._take(s, s.respond(now) + s.advance(now))

    def _wanted(self) -> bool:
        """The loop has work: a solve that can start, or actions only it may carry out."""
        return any(a for _, acts in self.out for a in acts if type(a).__name__ not in SIMPLE) or \
            any(s.id not in self.jobs and s.id not in self.done and s.can_work() for s in self.sessions)

    # ------------------------------------------------------------ carrying out
    def _flush(self, simple_only: bool = False) -> bool:
        """Carry out the actions taken so far, in order, then this pass's commands as one message (one per
        process and pass, not per agent); call with `sending` held, `lock` not.  simple_only (the callback thread):
        leave them to the loop, and return False, when one of them is not SIMPLE."""
        with self.lock:
            if simple_only and any(type(a).__name__ not in SIMPLE for _, acts in self.out for a in acts):
                return False
            batch, self.out = self.out, []
            if any(type(a) is Answer or type(a) is Publish and a.urgent for _, acts in batch for a in acts):
                self.answers_out = True
        for s, acts in batch:
            if self.shell.answers and any(type(a) is Publish and a.urgent for a in acts):
                self._send_answers()  # a later tick's commands (the feedback handler's) after the earlier ones
            self.shell.perform(acts, lambda replies, s=s: self._replies(s, replies))
        self._send_answers()
        self.answers_out = False
        return True

    def _send_answers(self) -> None:
        """The answers carried out so far as one Commands message per tick (agents.session.commands_message)."""
        if self.shell.answers:
            answers, self.shell.answers = self.shell.answers, []
            self.shell.perform(commands_message(answers, self.ids, self.templates))

    def _replies(self, s: AgentSession, replies) -> list:
        with self.lock:
            acts = s.receive_replies(replies, time.monotonic())
            self.dirty.add(s.id)
            self._finished(s, acts)
        return acts

    def _on_states(self, key: str, data: bytes) -> None:
        """On the States subscription's callback thread: a States answered at once by every hosted session
        whose plan is there; the loop is woken only when it has work."""
        if key != self.states_key:  # another urgent key (none today): the loop's
            self.shell.inbox.put(("msg", key, data))
            return
        got = self.sending.acquire(blocking=False)  # else the loop is sending (plans, a query's wait)
        try:
            direct = None
            with self.lock:
                live = self.live
                quick = quick_commands(live, self.ids, data, self.templates, self.tick) if live else None
                if quick is not None:  # the common tick: a solve may start only when it starts a sampling period
                    if not self.out and (got or not (self.answers_out or self.shell.answers)):
                        direct = quick[0]  # no command before it to keep in order: it need not wait for the loop's
                        # plans (measured: up to 5 ms behind a flush of a host's plans at a sampling instant)
                    else:
                        self.out.append((live[0], [quick[0]]))
                    if quick[1]:  # a sampling period starts: plan k+1 may start now (can_work)
                        self.dirty.update(self.by_id)
                    wake = quick[1] and self._wanted()
                else:
                    now = time.monotonic()
                    for s in live:
                        self._take(s, s.receive_message(key, data, now) + s.respond(now))
                    wake = self._wanted()
            if direct is not None:
                self.shell.publish(direct)
                sent = True
            else:
                got = got or self.sending.acquire(timeout=0.002)  # else a query's wait: the loop sends after it
                sent = got and self._flush(simple_only=True)
        finally:
            if got:
                self.sending.release()
        if wake or not sent:
            self.shell.inbox.put(("wake", key, None))

    def _submit(self, limit: int = SUBMIT_BURST) -> bool:
        """Hand up to `limit` solves that can start to the solver, round robin over the hosted agents;
        True if more could start (the loop comes back at once)."""
        live = [s for s in self.sessions if s.id not in self.done]
        n = len(live)
        with self.lock:  # the sessions called since they were last found unable, then the few that can
            dirty = self.dirty
            can = {i for i in dirty if i not in self.jobs and i not in self.done and self.by_id[i].can_work()}
            dirty &= can  # the others stay unable until called again (_take)
        for k in range(n):
            s = live[(self._next + k) % n]
            if s.id not in can:
                continue
            with self.lock:
                if s.id in self.jobs or not s.can_work():  # asked again: the feedback handler ran meanwhile
                    continue
                if limit == 0:
                    self._next = (self._next + k) % n
                    return True
                job = self.jobs[s.id] = s.begin_work(time.monotonic())
            try:
                self.solver.submit(s.id, job)  # outside the lock: the states are answered meanwhile
            except SolverExited as exc:  # the reader thread's EOF says the same, maybe not yet
                raise AgentFailure(str(exc)) from None
            limit -= 1
        self._next = (self._next + 1) % max(n, 1)
        return False

    def _step(self, ev) -> None:
        kind, key, value = ev
        if kind == "error":
            if isinstance(value, InfeasibleStart):
                raise AgentFailure(str(value)) from None
            raise value
        if kind == "wake":
            return
        try:
            with self.lock:
                self._route(ev, time.monotonic())
        except InfeasibleStart as exc:
            raise AgentFailure(str(exc)) from None

    def run(self) -> None:
        gc.freeze()  # the start-up's objects (imports, OCPs, the design) out of the collector: a collection on the
        # feedback path scans only what the run made (a plant's gen-1 pass took 1.5 ms of CPU at 33k objects)
        with self.sending:
            with self.lock:
                for s in self.sessions:
                    self._take(s, s.start(time.monotonic()))
            self.shell.inbox.on_urgent = self._on_states
            self._flush()
        more, noted = False, False
        while len(self.done) < len(self.sessions):
            if not noted and self.sessions[0].clock == "realtime":  # the plant's start says which clock
                noted = True
                if n := codegen.compiling():
                    log.warning("%s: %d solver librar%s still compiling in the background: until ready, this "
                                "realtime run solves uncompiled and shares the machine with the compiler (`tubempc "
                                "build SCENARIO` compiles ahead of a run)", _ids_text(self.by_id), n,
                                "y" if n == 1 else "ies")
            with self.lock:
                deadlines = [d for d in (s.next_deadline() for s in self.sessions if s.id not in self.done)
                             if d is not None]
            wait = 0.0 if more else (min(deadlines) - time.monotonic()) if deadlines else 0.5
            ev = self.shell.inbox.get(max(wait, 0.0))
            while ev is not None:  # drain
                self._step(ev)
                ev = self.shell.inbox.get(None)
            with self.sending:
                with self.lock:  # a plan or solution may have made a waiting state answerable; time-outs
                    self._answer(time.monotonic())
                self._flush()
            more = self._submit()
        failed = [f for f in self.done.values() if f.status != "completed"]
        if failed:
            raise AgentFailure(failed[0].reason)


def _ids_text(ids) -> str:
    """1-25 or 1,4,7 (as --id takes them)."""
    ids = sorted(ids)
    if len(ids) == 1:
        return f"agent {ids[0]}"
    return "agents " + (f"{ids[0]}-{ids[-1]}" if len(ids) > 2 and ids[-1] - ids[0] == len(ids) - 1
                        else ",".join(map(str, ids)))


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
    tk = tick.make()  # compiled once per cache
    placement = make_solver(solve_in, {s.id: s.ctrl_ready.ocp for s in sessions})  # forks before Zenoh starts
    try:
        set_rt_priority(rt_priority)  # this thread and Zenoh's; the solver process, forked, stays SCHED_OTHER
        session = open_session(conf)
        try:
            shell = Shell(session, log)
            try:
                AgentHost(sessions, shell, placement, tk).run()
            finally:
                shell.close()
        finally:
            session.close()
    finally:
        placement.close()


__all__ = ["AgentFailure", "AgentHost", "main", "NetError", "parse_ids", "zenoh"]
