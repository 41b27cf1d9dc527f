"""`tubempc plant`: the world as a process; it owns time, injects the disturbances, records and logs.

lockstep: tick n+1 starts only when every agent's command for tick n has arrived, so the
run equals `tubempc sim` bit for bit.  realtime: ticks follow the wall clock; a command
missing when its tick's budget ends is a missed deadline (the previous one is held).
"""
from __future__ import annotations

import logging
import time

import zenoh

from tubempc.agents.tube import Design
from tubempc.plant.recorder import Recorder
from tubempc.plant.world import World
from tubempc.protocol import keys
from tubempc.protocol.codec import ProtocolError, RejectCounter, decode, encode
from tubempc.protocol.messages import Command, Control, Plan, Ready, State
from tubempc.net import STOP, Inbox, Stopped, publisher, worth_logging
from tubempc.problem.scenario import Scenario

log = logging.getLogger("tubempc.plant")
LOCKSTEP_TIMEOUT = 60.0
REALTIME_BUDGET = 1.0  # share of a tick within which commands must arrive


class PlantFailure(RuntimeError):
    pass


class PlantProcess:
    def __init__(self, scn: Scenario, design: Design, run: str, session: zenoh.Session, clock: str = "lockstep",
                 observer=None, join_timeout: float = 120.0):
        self.scn, self.design, self.run_name, self.s, self.clock = scn, design, run, session, clock
        self.observer, self.join_timeout = observer, join_timeout
        self.world, self.rec = World(scn), Recorder(scn, design)
        self.inbox, self.rejected = Inbox(), RejectCounter()
        self.decls: list = []
        self.alive: set[int] = set()
        self.ready: dict[int, tuple[int, ...]] = {}
        self.plans: dict[int, Plan] = {}
        self.unlogged: dict = {}  # agent -> SolveInfo whose plan has not arrived yet
        self.cmds: dict[int, Command] = {}
        self.last: dict[int, Command] = {}
        self.last_tick = {i: -1 for i in scn.ids}
        self.agent_rejected = {i: 0 for i in scn.ids}
        self.first_solve_at: float | None = None
        self.tick_times: list[float] = []

    def _declare(self) -> None:
        s, run = self.s, self.run_name
        self.decls.append(s.declare_subscriber(keys.cmd_all(run), self.inbox.sink("cmd")))
        self.decls.append(s.declare_subscriber(keys.plan_all(run), self.inbox.sink("plan")))
        self.decls.append(s.declare_subscriber(keys.ready_all(run), self.inbox.sink("ready")))
        self.decls.append(s.liveliness().declare_subscriber(keys.agent_alive_all(run), self.inbox.sink("alive"),
                                                            history=True))
        self.state_pub = {i: publisher(s, keys.state(run, i)) for i in self.scn.ids}
        self.control_pub = publisher(s, keys.control(run))
        self.decls += list(self.state_pub.values()) + [self.control_pub]
        self.decls.append(s.liveliness().declare_token(keys.plant_alive(run)))

    def _event(self, text: str, level: str = "INFO", observe: bool = True) -> None:
        getattr(log, {"WARN": "warning"}.get(level, level.lower()), log.info)("plant: %s", text)
        if self.observer and observe:
            self.observer.event(text, level, t=self.world.t)

    def _handle(self, ev) -> None:
        kind, key, data, sample_kind = ev
        try:
            if kind == "alive":
                i = keys.agent_id_of(key)
                if sample_kind == zenoh.SampleKind.PUT:
                    if i not in self.alive:
                        self._event(f"agent {i} joined" + ("" if i in self.scn.ids else " (not in the scenario)"))
                    self.alive.add(i)
                else:
                    self.alive.discard(i)
                    self._event(f"agent {i} left", "WARN")
            elif kind == "ready":
                r = decode(data, expect=Ready, key_agent_id=keys.agent_id_of(key))
                if r.agent_id in self.scn.ids:
                    want = self.design.agents[r.agent_id].neighbours
                    if r.agent_id not in self.ready and tuple(r.neighbours) != tuple(want):
                        self._event(f"agent {r.agent_id} discovered neighbours {list(r.neighbours)}, the scenario "
                                    f"gives {list(want)}", "WARN")
                    self.ready[r.agent_id] = r.neighbours
            elif kind == "plan":
                j = keys.agent_id_of(key)
                prev = self.plans.get(j)
                p = decode(data, expect=Plan, key_agent_id=j, after=prev.step if prev else -1)
                self.plans[j] = p
                self._log_plan(j)
            elif kind == "cmd":
                i = keys.agent_id_of(key)
                c = decode(data, expect=Command, key_agent_id=i, after=self.last_tick.get(i, -1))
                if i not in self.scn.ids:
                    raise ProtocolError(f"command from agent {i}, who is not in the scenario", "agent_id")
                if c.tick != self.world.tick:  # too late for its tick: already counted as missed
                    self._event(f"agent {i}: command for tick {c.tick} arrived during tick {self.world.tick}", "WARN")
                    self.last_tick[i] = c.tick
                    return
                self.last_tick[i] = c.tick
                self.cmds[i] = c
        except ProtocolError as exc:
            self.rejected.reject(key, exc)
            if worth_logging(self.rejected.total):
                self._event(f"rejected message #{self.rejected.total} on {key}: {exc.reason}", "WARN")

    def _log_plan(self, i: int) -> None:
        """Log a plan with its solve info once both have arrived: they travel as two messages,
        and over several links their order is not guaranteed."""
        solve, plan = self.unlogged.get(i), self.plans.get(i)
        if solve is not None and plan is not None and plan.step == solve.step:
            if self.observer:
                self.observer.plan(plan, solve)
            del self.unlogged[i]

    def _pump(self, done, deadline: float) -> bool:
        while not done():
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            ev = self.inbox.get(min(left, 0.5))
            if ev is not None:
                self._handle(ev)
        return True

    def _start(self) -> None:
        ids = set(self.scn.ids)
        deadline = time.monotonic() + self.join_timeout
        if not self._pump(lambda: ids <= self.alive, deadline):
            raise PlantFailure(f"agents {sorted(ids - self.alive)} did not join run '{self.run_name}' within "
                               f"{self.join_timeout:.0f} s")
        start = encode(Control(kind="start", roster=tuple(self.scn.ids), clock=self.clock))
        while not ids <= set(self.ready):  # repeated: a put can race a fresh subscription
            self.control_pub.put(start)
            if time.monotonic() > deadline:
                raise PlantFailure(f"agents {sorted(ids - set(self.ready))} never became ready")
            self._pump(lambda: ids <= set(self.ready), time.monotonic() + 0.5)

    def _tick(self) -> bool:
        """One feedback tick; True once the final state has been recorded."""
        w = self.world
        tick, t = w.tick, w.t
        self.cmds = {}
        t0 = time.monotonic()
        for i, pub in self.state_pub.items():
            pub.put(encode(State(agent_id=i, tick=tick, t=t, x=w.x[i])))
        ids = set(self.scn.ids)
        if self.clock == "lockstep" or tick == 0:
            # in realtime too, tick 0 waits for everyone: it holds each agent's first solve and
            # the last of the handshake, one-off costs; the wall clock starts after it
            ok = self._pump(lambda: ids <= set(self.cmds) or not ids <= self.alive, t0 + LOCKSTEP_TIMEOUT)
            if not ids <= self.alive:
                if STOP.is_set():  # stopped together with its agents (Ctrl-C, SIGTERM): not their failure
                    raise Stopped("interrupted")
                raise PlantFailure(f"agents {sorted(ids - self.alive)} left the run at t = {t:.2f} s")
            if not ok:
                raise PlantFailure(f"no command from agents {sorted(ids - set(self.cmds))} for tick {tick} within "
                                   f"{LOCKSTEP_TIMEOUT:.0f} s")
        else:
            self._pump(lambda: ids <= set(self.cmds), self._t_start + (tick + REALTIME_BUDGET) * w.h)
            for i in sorted(ids - set(self.cmds)):
                self.rec.counters["missed_commands"] += 1
                self._event(f"agent {i} missed the deadline of tick {tick}; previous command held", "WARN")
                if i in self.last:
                    self.cmds[i] = self.last[i]
            if not set(self.cmds) >= ids:
                raise PlantFailure(f"agents {sorted(ids - set(self.cmds))} sent no command before tick {tick}")
        for i, c in self.cmds.items():
            if c.solve is not None and c.tick == tick:
                self.rec.solve(i, c.solve, t)
                self.agent_rejected[i] = c.solve.rejected
                if self.first_solve_at is None:
                    self.first_solve_at = time.monotonic()
                if c.solve.fallback:
                    self._event(f"agent {i}: fallback at step {c.solve.step} ({c.solve.status})", "WARN",
                                observe=False)  # the observer logs it with the plan
                if c.solve.late_plans:
                    self._event(f"agent {i}: {c.solve.late_plans} late neighbour plan(s) at step {c.solve.step}",
                                "WARN", observe=False)
                self.unlogged[i] = c.solve
                self._log_plan(i)
        self.last.update(self.cmds)
        if tick == 0:
            self._t_start = time.monotonic() - w.h
        disturbances = {i: w.disturbance(i) for i in self.scn.ids}
        self.rec.record(tick, t, w.x, self.cmds, disturbances)
        if self.observer:
            self.observer.tick(tick, t, w.x, self.cmds)
        self.tick_times.append(time.monotonic() - t0)
        if w.done:
            return True
        w.step({i: c.u for i, c in self.cmds.items()})
        if self.clock == "realtime":  # the next tick starts on the wall clock
            self._pump(lambda: False, self._t_start + w.tick * w.h)
        return False

    def run(self, progress=None) -> float:
        """Run to the end; returns the loop's wall time (start of tick 0 to the last record)."""
        self._declare()
        self._start()
        t0 = self._t_start = time.monotonic()
        while not self._tick():
            if progress:
                progress.update(self.world.tick)
        loop = time.monotonic() - t0
        self._pump(lambda: not self.unlogged, time.monotonic() + 1.0)  # plans still on their way
        for i, solve in self.unlogged.items():
            self._event(f"agent {i}: its step-{solve.step} plan never reached the plant", "WARN")
        self.control_pub.put(encode(Control(kind="stop", roster=tuple(self.scn.ids), clock=self.clock)))
        self.rec.counters["rejected_messages"] = self.rejected.total + sum(self.agent_rejected.values())
        return loop

    def abort(self, reason: str) -> None:
        try:
            self.control_pub.put(encode(Control(kind="abort", roster=tuple(self.scn.ids), reason=reason[:200],
                                                clock=self.clock)))
        except Exception:  # noqa: BLE001 - best effort on the way out
            pass

    def close(self) -> None:
        for d in reversed(self.decls):
            try:
                d.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self.decls.clear()
