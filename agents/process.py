"""`tubempc agent`: one agent as a standalone process over Zenoh.

Transport, discovery and timing only; every control decision is the controller's.
Handshake: declare the state/control subscribers, the announce queryable and the
liveliness token (in that order, so whoever sees the token can already reach
them); on the plant's `start`, query every roster agent's announcement, take
N_i = {j : ||x_j(0) - x_i(0)|| < d_i}, subscribe to those plans, declare one
`alive/sub/<i>/<j>` token per subscription, and answer `ready`.  The first plan
is published only once every agent that needs it has declared its subscription.
"""
from __future__ import annotations

import logging
import time
from dataclasses import replace

import numpy as np
import zenoh

from tubempc.agents.controller import AgentController, InfeasibleStart
from tubempc.agents.tube import DesignError, design_agent
from tubempc.protocol import keys
from tubempc.protocol.codec import ProtocolError, RejectCounter, decode, encode
from tubempc.protocol.messages import Announce, Command, Control, Plan, Ready, State
from tubempc.net import Inbox, NetError, config, open_session, publisher, worth_logging
from tubempc.problem.scenario import Scenario, neighbours

log = logging.getLogger("tubempc.agent")
LOCKSTEP_PLAN_TIMEOUT = 60.0  # s: a lockstep neighbour this late has failed, not lagged
JOIN_TIMEOUT = 120.0


class AgentFailure(RuntimeError):
    pass


def _track(ids: set[int], j: int, sample_kind) -> bool:
    """Follow a liveliness token: add j on PUT, drop it on DELETE; True if it is up."""
    if sample_kind == zenoh.SampleKind.PUT:
        ids.add(j)
        return True
    ids.discard(j)
    return False


class AgentProcess:
    def __init__(self, scn: Scenario, agent_id: int, run: str, session: zenoh.Session, solver: str | None = None,
                 join_timeout: float = JOIN_TIMEOUT):
        try:
            self.spec = scn.agent(agent_id)
        except KeyError:
            raise AgentFailure(f"agent id {agent_id} is not in {scn.path} (ids: {list(scn.ids)})") from None
        self.scn, self.id, self.run_name, self.s, self.solver = scn, agent_id, run, session, solver
        self.join_timeout = join_timeout
        positions = {a.id: a.x0 for a in scn.agents}
        try:
            self.design = design_agent(scn, self.spec, neighbours(agent_id, positions, self.spec.sensing_range))
        except DesignError as exc:
            raise AgentFailure(str(exc)) from None
        # built now, with the scenario's neighbour set, so that the solver build is off the
        # critical path; the discovered neighbours and their announced tubes are checked at start
        self.ctrl_ready = AgentController(scn, self.design, {j: self.design.z_tilde for j in self.design.neighbours},
                                          solver)
        self.inbox = Inbox()
        self.rejected = RejectCounter()
        self.decls: list = []
        self.ctrl: AgentController | None = None
        self.subscribers_seen: set[int] = set()
        self.last_plan_step: dict[int, int] = {}
        self.last_tick = -1
        self.clock = "lockstep"
        self.pending: list[State] = []
        self.stopped = False
        self.plant_alive = False
        self.alive: set[int] = set()  # agents whose liveliness token is up

    # ------------------------------------------------------------ set-up
    def _declare(self) -> None:
        s, run, i = self.s, self.run_name, self.id
        self.decls.append(s.declare_subscriber(keys.state(run, i), self.inbox.sink("state")))
        self.decls.append(s.declare_subscriber(keys.control(run), self.inbox.sink("control")))
        ann = encode(Announce(agent_id=i, x0=self.spec.x0, radius=self.spec.radius,
                              sensing_range=self.spec.sensing_range, z_tilde=self.design.z_tilde))
        self.decls.append(s.declare_queryable(keys.announce(run, i), lambda q: q.reply(keys.announce(run, i), ann)))
        lv = s.liveliness()
        self.decls.append(lv.declare_subscriber(keys.subscribed_to(run, i), self.inbox.sink("sub"), history=True))
        self.decls.append(lv.declare_subscriber(keys.plant_alive(run), self.inbox.sink("plant"), history=True))
        self.decls.append(lv.declare_subscriber(keys.agent_alive_all(run), self.inbox.sink("alive"), history=True))
        self.decls.append(lv.declare_token(keys.agent_alive(run, i)))
        self.cmd_pub = publisher(s, keys.cmd(run, i))
        self.plan_pub = publisher(s, keys.plan(run, i))
        self.ready_pub = publisher(s, keys.ready(run, i))
        self.decls += [self.cmd_pub, self.plan_pub, self.ready_pub]

    def _discover(self, roster: tuple[int, ...]) -> dict[int, Announce]:
        """Wait until every roster agent's liveliness token is seen, then query their announcements
        (retrying until all have answered)."""
        found: dict[int, Announce] = {}
        deadline = time.monotonic() + self.join_timeout
        if not self._pump_until(lambda: set(roster) <= self.alive, deadline):
            raise AgentFailure(f"agent {self.id}: agents {sorted(set(roster) - self.alive)} never appeared")
        while set(roster) - set(found):
            for reply in self.s.get(keys.announce_all(self.run_name), timeout=2.0):
                if reply.ok is None:
                    continue
                key = str(reply.ok.key_expr)
                try:
                    a = decode(reply.ok.payload.to_bytes(), expect=Announce, key_agent_id=keys.agent_id_of(key))
                except ProtocolError as exc:
                    self.rejected.reject(key, exc)
                    continue
                found[a.agent_id] = a
            if time.monotonic() > deadline:
                raise AgentFailure(f"agent {self.id}: no announcement from agents "
                                   f"{sorted(set(roster) - set(found))} within {self.join_timeout:.0f} s")
        return found

    def _join(self, ctl: Control) -> None:
        self.clock = ctl.clock
        if self.id not in ctl.roster:
            raise AgentFailure(f"agent {self.id} is not in the plant's roster {list(ctl.roster)}")
        anns = self._discover(ctl.roster)
        positions = {j: a.x0 for j, a in anns.items() if j in ctl.roster}
        nb = neighbours(self.id, positions, self.spec.sensing_range)
        if not nb:
            raise AgentFailure(f"agent {self.id}: no announced agent lies within sensing range "
                               f"{self.spec.sensing_range} of x0 = {self.spec.x0.tolist()}")
        self.consumers = {j for j, a in anns.items() if j != self.id and j in ctl.roster
                          and float(np.linalg.norm(a.x0 - self.spec.x0)) < a.sensing_range}
        z = {j: anns[j].z_tilde for j in nb}
        if set(nb) == set(self.ctrl_ready.neighbours):
            self.ctrl_ready.set_neighbour_z(z)
            self.ctrl = self.ctrl_ready
        else:
            log.warning("agent %d: discovered neighbours %s, the scenario gives %s", self.id, list(nb),
                        list(self.ctrl_ready.neighbours))
            self.ctrl = AgentController(self.scn, self.design, z, self.solver)
        for j in nb:
            self.decls.append(self.s.declare_subscriber(keys.plan(self.run_name, j), self.inbox.sink("plan")))
            self.decls.append(self.s.liveliness().declare_token(keys.subscribed(self.run_name, self.id, j)))
        log.info("agent %d: neighbours %s, consumers %s", self.id, list(nb), sorted(self.consumers))
        self.ready_pub.put(encode(Ready(agent_id=self.id, neighbours=nb)))

    # ------------------------------------------------------------ events
    def _handle(self, ev) -> None:
        kind, key, data, sample_kind = ev
        try:
            if kind == "state":
                st = decode(data, expect=State, key_agent_id=self.id, after=self.last_tick)
                self.last_tick = st.tick
                self.pending.append(st)
            elif kind == "plan":
                j = keys.agent_id_of(key)
                p = decode(data, expect=Plan, key_agent_id=j, after=self.last_plan_step.get(j, -1))
                self.last_plan_step[j] = p.step
                if self.ctrl is not None:
                    self.ctrl.receive_plan(p)
            elif kind == "control":
                ctl = decode(data, expect=Control)
                if ctl.kind == "start":
                    if self.ctrl is None:
                        self._join(ctl)
                    else:  # the plant repeats `start` until everyone is ready
                        self.ready_pub.put(encode(Ready(agent_id=self.id, neighbours=self.ctrl.neighbours)))
                else:
                    self.stopped = True
                    if ctl.kind == "abort":
                        raise AgentFailure(f"agent {self.id}: the plant aborted the run: {ctl.reason}")
            elif kind == "sub":
                _track(self.subscribers_seen, keys.agent_id_of(key), sample_kind)
            elif kind == "alive":
                j = keys.agent_id_of(key)
                if not _track(self.alive, j, sample_kind):
                    final = self.scn.steps * self.scn.feedback_rate
                    if self.ctrl is not None and j in self.ctrl.neighbours and self.last_tick < final:
                        log.warning("agent %d: neighbour %d left the run", self.id, j)
            elif kind == "plant":
                if sample_kind == zenoh.SampleKind.PUT:
                    self.plant_alive = True
                elif self.plant_alive and not self.stopped:
                    raise AgentFailure(f"agent {self.id}: the plant left the run")
        except ProtocolError as exc:
            self.rejected.reject(key, exc)
            if worth_logging(self.rejected.total):
                log.warning("agent %d: rejected message #%d on %s: %s", self.id, self.rejected.total, key, exc.reason)

    def _pump_until(self, done, deadline: float | None) -> bool:
        """Process events until done() or the deadline; False if the deadline passed."""
        while not done():
            if self.stopped:
                return False
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                return False
            ev = self.inbox.get(0.5 if left is None else min(left, 0.5))
            if ev is not None:
                self._handle(ev)
        return True

    # ------------------------------------------------------------ the loop
    def _act(self, st: State) -> None:
        ctrl = self.ctrl
        step, sub = divmod(st.tick, ctrl.rate)
        if sub == 0:
            if step == 0:
                ok = self._pump_until(lambda: self.consumers <= self.subscribers_seen,
                                      time.monotonic() + self.join_timeout)
                if not ok and not self.stopped:
                    raise AgentFailure(f"agent {self.id}: agents {sorted(self.consumers - self.subscribers_seen)} "
                                       "never subscribed to its plans")
            wait = self.scn.plan_deadline if self.clock == "realtime" else LOCKSTEP_PLAN_TIMEOUT
            ok = self._pump_until(lambda: not ctrl.waiting_for(step), time.monotonic() + wait)
            if not ok and self.clock == "lockstep" and not self.stopped:
                raise AgentFailure(f"agent {self.id}: no step-{step} plan from agents {list(ctrl.waiting_for(step))} "
                                   f"within {wait:.0f} s")
        out = ctrl.on_tick(st.tick, st.x)
        solve = out.solve
        if out.plan is not None:
            self.plan_pub.put(encode(out.plan))
            solve = replace(solve, rejected=self.rejected.total)
            if solve.late_plans:
                log.warning("agent %d: step %d: %d neighbour plan(s) late, shifted previous plans used",
                            self.id, step, solve.late_plans)
            if solve.fallback:
                log.warning("agent %d: step %d: solver failed (%s), fallback candidate of Appendix B applied",
                            self.id, step, solve.status)
        self.cmd_pub.put(encode(Command(agent_id=self.id, tick=st.tick, u=out.u, x_bar=out.x_bar, u_bar=out.u_bar,
                                        solve=solve)))

    def run(self) -> None:
        self._declare()
        log.info("agent %d: waiting for the plant's start on run '%s'", self.id, self.run_name)
        deadline = time.monotonic() + self.join_timeout
        while self.ctrl is None:
            if self.stopped:
                return
            if time.monotonic() > deadline:
                raise AgentFailure(f"agent {self.id}: no start from a plant on run '{self.run_name}' within "
                                   f"{self.join_timeout:.0f} s")
            ev = self.inbox.get(0.5)
            if ev is not None:
                self._handle(ev)
        while not self.stopped:
            if self.pending:
                self._act(self.pending.pop(0))
                continue
            ev = self.inbox.get(0.5)
            if ev is not None:
                self._handle(ev)

    def close(self) -> None:
        for d in reversed(self.decls):
            try:
                d.undeclare()
            except Exception:  # noqa: BLE001 - already gone with the session
                pass
        self.decls.clear()


def main(scn: Scenario, agent_id: int, run: str, listen, connect, zenoh_config, mode, solver=None,
         join_timeout: float = JOIN_TIMEOUT) -> None:
    conf = config(listen, connect, zenoh_config, mode)
    session = open_session(conf)
    proc = None
    try:
        proc = AgentProcess(scn, agent_id, run, session, solver, join_timeout)
        proc.run()
    except InfeasibleStart as exc:
        raise AgentFailure(str(exc)) from None
    finally:
        if proc is not None:
            proc.close()
        session.close()


__all__ = ["AgentFailure", "AgentProcess", "main", "NetError"]
