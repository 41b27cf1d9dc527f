"""The plant's side of the protocol as a sans-I/O state machine: it owns time and the world.

Phases (TRANSITIONS, drawn in docs/architecture.md): joining (wait until every
agent's token is up) -> starting (`start`, repeated until every agent is ready)
-> running (one tick: states out, commands in; realtime: -> waiting for the
wall clock -> running) -> draining (plans still on their way, at most DRAIN s)
-> done.  The run's figures are in one RunStats (`stats`).

lockstep: tick n+1 starts when every command of tick n has arrived, so the run
equals `tubempc sim` bit for bit.  realtime: tick n's commands are due by the
end of the tick (tick 0, which holds the first solves and waits for the plans of
step 1, excepted); a missing one is a missed deadline and the previous command is
held.  Every solve is recorded however late its command arrives.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from tubempc.problem.tube import Design
from tubempc.plant.recorder import Recorder
from tubempc.plant.world import World, WorldError
from tubempc.problem.scenario import Scenario
from tubempc.protocol import keys
from tubempc.protocol.actions import Finish, Log, Observe, Publish, Query, Subscribe, Token, Watch
from tubempc.protocol.rules import JOIN_TIMEOUT, check_plan_shape, worth_logging
from tubempc.protocol.codec import KeyTemplates, ProtocolError, Template, decode, encode
from tubempc.protocol.native import Scanner
from tubempc.protocol.machine import Machine, every
from tubempc.protocol.messages import Command, Commands, Control, Plan, Ready, States, Unchanged

LOCKSTEP_TIMEOUT = 60.0  # s without a command for a lockstep tick: the agent has failed
START_REPEAT = 0.5  # s between repeated `start` broadcasts (a put can race a fresh subscription)
DRAIN = 1.0  # s to wait at the end for plans still on their way


_COMMAND = Command.positional()


def _ro(a) -> np.ndarray:
    """A read-only float64 array of a template's array value (a tuple of floats or a read-only view)."""
    if type(a) is np.ndarray:
        return a
    a = np.array(a)
    a.flags.writeable = False
    return a


@dataclass(frozen=True, slots=True)
class _Quick:
    """A commands key's template, checked once: where its varying fields are, the input boxes, each agent's
    slices (agent, u from, u to, x_bar from, x_bar to)."""
    at: tuple[int, int, int, int]  # tick, u, x_bar, u_bar among Template.names
    lo: tuple[float, ...]
    hi: tuple[float, ...]
    cuts: tuple[tuple[int, int, int, int, int], ...]
    scanner: Scanner | None = None  # the template in C (protocol/scan.c); None: Template.scan in Python
    spans: tuple = ()  # with it: the tick's index among the ints, then (start, end) of u, x_bar, u_bar in the floats


class Phase(StrEnum):
    JOINING = "joining"
    STARTING = "starting"
    RUNNING = "running"
    WAITING = "waiting"
    DRAINING = "draining"
    DONE = "done"


class Event(StrEnum):
    JOINED = "joined"  # every agent's liveliness token is up
    READY = "ready"  # every agent is ready: tick 0's states go out
    STEPPED = "stepped"  # realtime: a tick recorded and the world stepped; the next one starts on the wall clock
    DUE = "due"  # realtime: the next tick's time has come; its states go out
    LAST_TICK = "last tick"  # the last tick recorded: the last plans may still be on their way
    END = "end"  # `stop` after the drain, an abort, a failure (accepted anywhere: a shell may abort on its way out)


TRANSITIONS = {
    (Phase.JOINING, Event.JOINED): Phase.STARTING,
    (Phase.STARTING, Event.READY): Phase.RUNNING,
    (Phase.RUNNING, Event.STEPPED): Phase.WAITING,  # lockstep: the next tick's states go out at once, still running
    (Phase.WAITING, Event.DUE): Phase.RUNNING,
    (Phase.RUNNING, Event.LAST_TICK): Phase.DRAINING,
    **every(Phase, Event.END, Phase.DONE),
}
LIVE = (Phase.RUNNING, Phase.WAITING)  # the run is on: ticks go out
LEFT = "left the run"  # why an agent is lost when its liveliness token went


@dataclass
class RunStats:
    """The run's figures: what summary.json, the status line and the record report; the protocol decides
    nothing on them."""
    latency: list[float] = field(default_factory=list)  # state out -> command in, per agent and tick
    tick_times: list[float] = field(default_factory=list)  # states out -> the tick had every command (or its deadline)
    missed: dict[int, int] = field(default_factory=dict)  # missed deadlines per agent (logs: the first ten, then
    # every hundredth)
    late: dict[int, int] = field(default_factory=dict)  # commands per agent that came after their tick (logs: alike)
    rejected: int = 0  # messages the plant rejected
    agent_rejected: dict[int, int] = field(default_factory=dict)  # what each agent rejected (its newest solve says)
    first_solve_at: float | None = None  # when the first solve's record arrived
    loop_t0: float = 0.0  # when tick 0 went out
    loop_time: float = 0.0  # tick 0 out -> the last tick recorded
    # one list per fact, each entry {"agent", "t"[, "why"]}: whose process left the run (its token went), who was
    # dropped for silence (its body driven by the safe input), who was taken back
    left: list[dict] = field(default_factory=list)
    dropped: list[dict] = field(default_factory=list)
    rejoined: list[dict] = field(default_factory=list)

    def rejected_total(self) -> int:
        return self.rejected + sum(self.agent_rejected.values())

    def info(self, lost) -> dict:
        """Timing figures of the run for summary.json."""
        lat, tt = np.array(self.latency), np.array(self.tick_times)
        pct = (lambda a, q: float(np.percentile(a, q)) if a.size else None)
        return {"latency_p50_s": pct(lat, 50), "latency_p99_s": pct(lat, 99), "tick_time_median_s": pct(tt, 50),
                "tick_time_p95_s": pct(tt, 95), "lost": sorted(lost), "left": self.left, "dropped": self.dropped,
                "rejoined": self.rejoined}


class PlantSession(Machine):
    TRANSITIONS = TRANSITIONS

    def __init__(self, scn: Scenario, design: Design, run: str, clock: str = "lockstep",
                 join_timeout: float = JOIN_TIMEOUT, run_id: int = 1):
        """run_id: this run's identity (the shell draws it at random): agents bind to it and
        messages of any other run are rejected."""
        self.scn, self.design, self.run, self.clock, self.run_id = scn, design, run, clock, run_id
        self._cmds_prefix = keys.cmds_all(run)[:-1]
        self._states_key = keys.states(run)
        self._dims = {a.id: (a.n, a.m) for a in scn.agents}
        self._cmd_keys: dict[str, tuple[int, ...]] = {}  # cmds/<ids> key -> ids
        self._boxes: dict[tuple[int, ...], tuple] = {}
        self.join_timeout = join_timeout
        self.world, self.rec = World(scn), Recorder(scn, design)
        self.ids = set(scn.ids)
        self.phase = Phase.JOINING
        self._handlers = {Phase.JOINING: self._joining, Phase.STARTING: self._starting, Phase.RUNNING: self._running,
                          Phase.WAITING: self._waiting, Phase.DRAINING: self._draining}
        self.stats = RunStats(agent_rejected={i: 0 for i in scn.ids})
        self.started = False  # the run is this plant's: every agent is ready and tick 0 went out
        self.alive: set[int] = set()
        self.ready: dict[int, tuple[int, ...]] = {}
        self.recorded: set[tuple[int, int]] = set()  # (agent, step) of every plan recorded
        self.sent: dict[int, Plan] = {}  # each agent's newest full plan: what its notices refer to
        self.cmds: dict[int, Command] = {}
        self.last: dict[int, Command] = {}
        self._safe: dict[int, tuple] = {}  # _safe_parts
        self._said: dict[int, list[int]] = {}  # per agent: fallbacks, steps with late plans (_solve's log)
        self.last_tick = {i: -1 for i in scn.ids}
        self.deadline = 0.0
        self.next_start = 0.0
        self.tick_start = 0.0  # when the current tick's states went out
        self.complete_at: float | None = None  # when the current tick had every command
        self._states_template: Template | None = None  # the last States sent, for the next (codec.Template)
        self._plan_templates = KeyTemplates(2 * len(self.ids) + 16)  # each agent's plans, by its last one
        self.t0: float | None = None  # wall time of tick 0 in realtime (ticks follow t0 + n h)
        self.lost: set[int] = set()  # agents lost mid-run: their bodies get the safe input
        self.rejoining: dict[int, int] = {}  # lost agents ready again -> the step from which they plan
        self.rejoined: set[int] = set()  # agents taken back whose first command has not come yet
        self.last_heard: dict[int, float] = {}
        self.silent: dict[int, int] = {}  # consecutive realtime ticks without a command

    @property
    def loop_time(self) -> float:
        return self.stats.loop_time

    @property
    def first_solve_at(self) -> float | None:
        return self.stats.first_solve_at

    # ------------------------------------------------------------ set-up
    def start(self, now: float) -> list:
        """First make sure that no other plant runs under this name."""
        self.deadline = now + self.join_timeout
        return [Query(keys.plant_alive(self.run), liveliness=True)]

    def receive_replies(self, replies: list, now: float) -> list:
        if replies:  # refused before it said anything: nothing to abort
            self.fire(Event.END)
            return [Finish("failed", f"another plant is already running run '{self.run}': choose another --run name")]
        run = self.run
        return [Subscribe(keys.cmds_all(run), urgent=True), Subscribe(keys.plan_all(run), lazy=True),
                Subscribe(keys.ready_all(run)),
                Watch(keys.agent_alive_all(run)), Token(keys.plant_alive(run))]

    def _event(self, text: str, level: str = "INFO", observe: bool = True) -> list:
        if level != "INFO":
            self.rec.events.append({"t": self.world.t, "level": level, "text": text})
        return [Log(level, f"plant: {text}", observe, self.world.t)]

    def _lose(self, i: int, why: str) -> list:
        """Agent i is lost: with on_agent_loss = "continue" its body gets the terminal controller of its own
        design, u = u_ss - K (x - x_des) clipped to U (Section 4.3's u_loc: u = 0 lets the paper's
        x1' = 0.25 x1^2 escape in finite time), and its neighbours drop it from their coupling constraints."""
        if self.scn.on_agent_loss == "stop":
            return self._fail(f"agent {i} {why} at t = {self.world.t:.2f} s (on_agent_loss = 'stop')")
        self.lost.add(i)
        self.rec.counters["lost_agents"] += 1
        (self.stats.left if why == LEFT else self.stats.dropped).append(
            {"agent": i, "t": round(self.world.t, 9), **({} if why == LEFT else {"why": why})})
        return self._event(f"agent {i} lost at t = {self.world.t:.2f} s ({why}); the terminal controller u_loc is "
                           "applied to it and the others go on", "WARN")

    def _safe_command(self, i: int) -> Command:
        """u_loc (`_safe_input`) with NaN for the nominal pair; built trusted, from the session's own arrays (each
        lost agent's, every tick: at a hundred agents the checked constructor was a third of the plant's tick)."""
        nan_n, nan_m = self._safe_parts(i)[5:]
        return Command.trusted(agent_id=i, tick=self.world.tick, u=self._safe_input(i), x_bar=nan_n, u_bar=nan_m,
                               run_id=0)

    def _safe_parts(self, i: int) -> tuple:
        """Agent i's u_ss, K, x_des, input box bounds and the read-only NaN pair, gathered once."""
        parts = self._safe.get(i)
        if parts is None:
            d, spec = self.design.agents[i], self.scn.agent(i)
            nan_n, nan_m = np.full(spec.n, np.nan), np.full(spec.m, np.nan)
            nan_n.setflags(write=False)
            nan_m.setflags(write=False)
            parts = self._safe[i] = (d.u_ss, d.terminal.K, spec.x_des, spec.input_box[:, 0].copy(),
                                     spec.input_box[:, 1].copy(), nan_n, nan_m)
        return parts

    def _safe_input(self, i: int) -> np.ndarray:
        u_ss, K, x_des, lo, hi = self._safe_parts(i)[:5]
        u = u_ss - K @ (self.world.x[i] - x_des)
        np.minimum(np.maximum(u, lo, out=u), hi, out=u)  # np.clip's values, without its Python layers
        u.setflags(write=False)
        return u

    def _reject(self, key: str, exc: ProtocolError) -> list:
        self.stats.rejected += 1
        n = self.stats.rejected
        return self._event(f"rejected message #{n} on {key}: {exc.reason}", "WARN") if worth_logging(n) else []

    def _control(self, kind: str, reason: str = "") -> bytes:
        return encode(Control(kind=kind, roster=tuple(self.scn.ids), reason=reason[:200], clock=self.clock,
                              run_id=self.run_id))

    def abort(self, reason: str) -> list:
        """The run cannot go on: tell the agents."""
        self.fire(Event.END)
        return [Publish(keys.control(self.run), self._control("abort", reason))]

    def _fail(self, reason: str) -> list:
        return self.abort(reason) + [Finish("failed", reason)]

    # ------------------------------------------------------------ events
    def receive_liveliness(self, key: str, alive: bool, now: float) -> list:
        try:
            i = keys.agent_id_of(key)
        except ProtocolError as exc:
            return self._reject(key, exc)
        if alive:
            out = [] if i in self.alive else self._event(
                f"agent {i} joined" + ("" if i in self.ids else " (not in the scenario)"))
            self.alive.add(i)
            if i in self.lost and self.phase in LIVE:  # a restart: let it join the run
                out.append(Publish(keys.control(self.run), self._control("start")))
            return out
        was_alive = i in self.alive
        self.alive.discard(i)
        if i in self.ids and was_alive and self.phase is Phase.JOINING:  # B10: do not wait the join out for it
            return self._fail(f"agent {i} left before the run started (its process ended while the others joined)")
        if i in self.ids and (self.phase is Phase.STARTING or (self.phase is Phase.RUNNING and self.world.tick == 0)):
            return self._fail(f"agent {i} left before the run started")  # the others' t = 0 plans need it
        if i in self.ids and i not in self.lost and self.phase in LIVE:
            return self._lose(i, LEFT)
        return self._event(f"agent {i} left", "WARN")

    def receive_message(self, key: str, data: bytes, now: float) -> list:
        if self.phase is Phase.DONE:
            return []
        try:
            if key.startswith(self._cmds_prefix):
                known = self._cmd_keys.get(key)
                if known is None:  # parsed once per process's key (bounded: an adversary's keys do not pile up)
                    known = [keys.ids_of_cmds(key, self.ids), None, None]  # ids, Template, _Quick
                    if len(self._cmd_keys) >= 4 * len(self.ids):
                        self._cmd_keys.clear()
                    self._cmd_keys[key] = known
                ids, template, quick = known
                if quick is not None:
                    out = self._quick_commands(quick, template, data, now)
                    if out is not None:
                        return out
                msg = template.match(data) if template is not None else None
                if msg is None:  # the key's first message, or one not of the last one's shape
                    msg = decode(data, expect=Commands)
                    known[1], known[2] = Template.of(msg, data), None
                out = self._commands(ids, msg, key, now)
                if known[2] is None and known[1] is not None:
                    known[2] = self._quickable(ids, msg, known[1])
                return out
            i = keys.agent_id_of(key)
            if i not in self.ids:
                raise ProtocolError(f"message from agent {i}, who is not in the scenario", "agent_id")
            kind = key.rsplit("/", 1)[-1]
            typ = {"ready": Ready, "plan": (Plan, Unchanged)}.get(kind)
            if typ is None:
                raise ProtocolError(f"unexpected key {key[:120]!r}", "malformed")
            msg = self._plan_templates.decode(key, data, typ, i) if kind == "plan" else \
                decode(data, expect=typ, key_agent_id=i)
            if msg.run_id != self.run_id:
                raise ProtocolError(f"{kind} of run id {msg.run_id}, not this run's", "run_id")
            if kind == "ready":
                return self._ready(msg)
            return self._plan(msg, now, len(data))
        except ProtocolError as exc:
            return self._reject(key, exc)

    def _commands(self, ids: tuple[int, ...], msg: Commands, key: str, now: float) -> list:
        """A process's commands of one tick: each judged alone, and only for the agents its key names."""
        if msg.run_id != self.run_id:
            raise ProtocolError(f"commands of run id {msg.run_id}, not this run's", "run_id")
        dims, n, m, lo, hi = self._shape(msg.ids)
        if msg.x_bar.shape != (n,) or msg.u.shape != (m,):
            raise ProtocolError(f"commands of {msg.u.size} inputs and {msg.x_bar.size} states for agents "
                                f"{list(msg.ids)}, who have {m} and {n}", "shape")
        if msg.tick > self.world.tick:
            raise ProtocolError(f"commands for tick {msg.tick} during tick {self.world.tick}", "range")
        outside = not (lo <= msg.u).all() or not (msg.u <= hi).all()
        out = []
        for c in msg.unpack(dims):
            try:
                i = c.agent_id
                if i not in ids:
                    raise ProtocolError(f"command for agent {i} on the key of agents {list(ids)}", "agent_id")
                if c.tick <= self.last_tick[i]:
                    raise ProtocolError(f"command for tick {c.tick}, not after {self.last_tick[i]}", "stale")
                U = self.scn.agent(i).input_box if outside else None
                if outside and (np.any(c.u < U[:, 0]) or np.any(c.u > U[:, 1])):
                    raise ProtocolError(f"command u = {np.round(c.u, 6).tolist()} outside the input box "
                                        f"{U.tolist()}", "range")
                out += self._command(c, now)
            except ProtocolError as exc:
                out += self._reject(key, exc)
        return out

    def _quickable(self, ids: tuple[int, ...], msg: Commands, template: Template) -> "_Quick | None":
        """What `_quick_commands` needs of a key's template, once its fixed fields (the agents, the run id, the
        shapes) have passed `_commands`' checks; None where they do not."""
        if template.cls is not Commands or sorted(template.names) != ["tick", "u", "u_bar", "x_bar"] \
                or msg.run_id != self.run_id or not set(msg.ids) <= set(ids):
            return None
        try:
            dims, n, m, lo, hi = self._shape(msg.ids)
        except ProtocolError:
            return None
        if msg.x_bar.shape != (n,) or msg.u.shape != (m,):
            return None
        cuts, a, b = [], 0, 0
        for i, (ni, mi) in zip(msg.ids, dims):
            cuts.append((i, a, a + mi, b, b + ni))
            a, b = a + mi, b + ni
        at = tuple(template.names.index(f) for f in ("tick", "u", "x_bar", "u_bar"))
        sc, spans = Scanner.of(template), ()
        if sc is not None:
            (_, ti), *arrays = [sc.at[f] for f in ("tick", "u", "x_bar", "u_bar")]
            spans = (ti, *((a, a + c) for _, a, c in arrays))
        return _Quick(at, tuple(lo.tolist()), tuple(hi.tolist()), tuple(cuts), sc, spans)

    def _quick_commands(self, q: "_Quick", template: Template, data: bytes, now: float) -> list | None:
        """The common Commands, the running tick's, in the input boxes, each agent's next and none of them lost,
        decoded by its key's template with the checks in Python floats; None for any other payload, which
        `_commands` then judges. The same commands as `_commands` makes, to the bit (tests/test_sessions.py)."""
        row = None  # in C with u, x_bar, u_bar in a row (the template's order): their floats, one copy, three views
        if q.scanner is not None:  # in C: the same values, the same checks
            got = q.scanner.scan(data)
            if got is None:
                return None
            ints, fl = got
            ti, (a, b), (c, d), (e, f) = q.spans
            tick = int(ints[ti])
            if tick != self.world.tick or self.phase is not Phase.RUNNING:
                return None
            if b == c and d == e:
                u, row = fl[a:b].tolist(), (fl[a:f], b - a, d - a)
            else:
                u, x_bar, u_bar = tuple(fl[a:b].tolist()), tuple(fl[c:d].tolist()), tuple(fl[e:f].tolist())
        else:
            v = template.scan(data, floats=True)
            if v is None:
                return None
            tick = v[q.at[0]]
            if tick != self.world.tick or self.phase is not Phase.RUNNING:
                return None
            u, x_bar, u_bar = v[q.at[1]], v[q.at[2]], v[q.at[3]]
        for x, lo, hi in zip(u if type(u) is not np.ndarray else u.tolist(), q.lo, q.hi):
            if not lo <= x <= hi:
                return None
        last, lost = self.last_tick, self.lost
        for i, *_ in q.cuts:
            if tick <= last[i] or i in lost:
                return None
        if row is not None:
            buf, m, mn = row[0].copy(), row[1], row[2]
            buf.flags.writeable = False
            u, x_bar, u_bar = buf[:m], buf[m:mn], buf[mn:]
        elif type(u) is tuple and type(x_bar) is tuple and type(u_bar) is tuple:  # one array, three views
            buf = np.array(u + x_bar + u_bar)
            buf.flags.writeable = False
            m, n = len(u), len(x_bar)
            u, x_bar, u_bar = buf[:m], buf[m:m + n], buf[m + n:]
        else:
            u, x_bar, u_bar = _ro(u), _ro(x_bar), _ro(u_bar)
        out, rid = [], self.run_id
        for i, a, a1, b, b1 in q.cuts:
            out += self._command(_COMMAND(i, tick, u[a:a1], x_bar[b:b1], u_bar[a:a1], rid), now)
        return out

    def _shape(self, ids: tuple[int, ...]) -> tuple:
        """(dims, n, m, lo, hi) of agents `ids`: each one's (n, m), their sums and their input boxes
        concatenated (kept per ids, at most a few per process: a process sends the same ones)."""
        shape = self._boxes.get(ids)
        if shape is None:
            unknown = [i for i in ids if i not in self.ids]
            if unknown:
                raise ProtocolError(f"commands for agent {unknown[0]}, who is not in the scenario", "agent_id")
            dims = [self._dims[i] for i in ids]
            U = np.concatenate([self.scn.agent(i).input_box for i in ids])
            if len(self._boxes) >= 4 * len(self.ids):
                self._boxes.clear()
            shape = self._boxes[ids] = (dims, sum(d[0] for d in dims), sum(d[1] for d in dims), U[:, 0], U[:, 1])
        return shape

    def _ready(self, r: Ready) -> list:
        out = []
        want = self.design.agents[r.agent_id].neighbours
        if r.agent_id not in self.ready and tuple(r.neighbours) != tuple(want):
            out = self._event(f"agent {r.agent_id} discovered neighbours {list(r.neighbours)}, the scenario gives "
                              f"{list(want)}", "WARN")
        self.ready[r.agent_id] = r.neighbours
        step = self.world.tick // self.scn.feedback_rate
        if r.agent_id in self.lost and r.from_step > step and r.agent_id not in self.rejoining:
            self.rejoining[r.agent_id] = r.from_step
            out += self._event(f"agent {r.agent_id} is back; it rejoins at step {r.from_step}", "WARN")
        return out

    def _plan(self, p: Plan | Unchanged, now: float, nbytes: int) -> list:
        """A plan or an "unchanged" notice, with the record of its solve: recorded once, however late it
        arrives.  What is recorded (and shown) is what was sent: for a notice, the last sent plan, shifted."""
        newest = self.world.tick // self.scn.feedback_rate
        what = "plan" if isinstance(p, Plan) else "notice"
        if what == "notice" and self.scn.exchange != "triggered":
            raise ProtocolError(f"unchanged notice in a run with exchange = '{self.scn.exchange}'", "tag")
        if p.step > newest + 2 or p.step > self.scn.steps:  # plans are made one sampling period ahead
            raise ProtocolError(f"{what} for step {p.step} during step {newest}", "range")
        if what == "plan":
            check_plan_shape(self.scn, p)
        if p.solve is None or p.solve.step != p.step:
            raise ProtocolError(f"{what} for step {p.step} without the record of its solve", "field")
        if (p.agent_id, p.step) in self.recorded:  # re-sent for a neighbour that rejoined: the first counts
            return []
        self.recorded.add((p.agent_id, p.step))
        self.rec.sent(p.agent_id, what, nbytes)
        if what == "plan":
            if p.agent_id not in self.sent or p.step > self.sent[p.agent_id].step:
                self.sent[p.agent_id] = p
            shown = p
        else:
            last = self.sent.get(p.agent_id)
            shown = last.shifted(p.step, p.step * self.scn.delta) if last is not None and last.step == p.since \
                else None
        return self._solve(p.agent_id, p.solve, now) + ([Observe("plan", (shown, p.solve))] if shown else [])

    def _command(self, c: Command, now: float) -> list:
        self.last_tick[c.agent_id] = c.tick
        out = []
        if c.tick != self.world.tick or self.phase is not Phase.RUNNING:  # too late for its tick: counted as missed
            late = self.stats.late[c.agent_id] = self.stats.late.get(c.agent_id, 0) + 1
            if not worth_logging(late):
                return out
            return out + self._event(f"agent {c.agent_id}: command for tick {c.tick} arrived during tick "
                                     f"{self.world.tick} (its late command #{late})", "WARN")
        if c.agent_id in self.lost:  # its body is driven by the safe input until it rejoins
            return out
        self.cmds[c.agent_id] = c
        self.silent[c.agent_id] = 0
        self.rejoined.discard(c.agent_id)
        self.last_heard[c.agent_id] = now
        self.stats.latency.append(now - self.tick_start)
        if self.complete_at is None and len(self.cmds) + len(self.lost) >= len(self.ids) and self.tick_complete():
            self.complete_at = now
        return out

    def _solve(self, i: int, solve, now: float) -> list:
        self.rec.solve(i, solve)
        self.stats.agent_rejected[i] = solve.rejected
        if self.stats.first_solve_at is None:
            self.stats.first_solve_at = now
        out = []  # each agent's first ten, then every hundredth (the counts are exact in summary.json)
        said = self._said.setdefault(i, [0, 0])
        if solve.fallback:
            said[0] += 1
            if worth_logging(said[0]):
                out += self._event(f"agent {i}: fallback at step {solve.step} ({solve.status}; its fallback "
                                   f"#{said[0]})", "WARN", observe=False)
        if solve.late_plans:
            said[1] += 1
            if worth_logging(said[1]):
                out += self._event(f"agent {i}: {solve.late_plans} late neighbour plan(s) at step {solve.step} (its "
                                   f"step #{said[1]} with late plans)", "WARN", observe=False)
        return out

    def run_info(self) -> dict:
        """Timing figures of the run for summary.json."""
        return self.stats.info(self.lost)

    def tick_complete(self) -> bool:
        """The running tick has every command it waits for (the lost agents' are the safe input)."""
        return self.phase is Phase.RUNNING and self.cmds.keys() | self.lost >= self.ids

    def needs_commands_at_once(self) -> bool:
        """A command must be taken when it comes: in lockstep, and at tick 0 in realtime, a tick ends when it
        has them all. A later realtime tick needs its commands at its deadline only, so a shell may take them
        all there, in one pass, each with the time it came (`receive_message`'s `now`)."""
        return self.clock == "lockstep" or self.world.tick == 0

    def plans_can_wait(self) -> bool:
        """A plan (with its solve's record) may be taken at the loop's next pass, up to a tick after it came
        (`receive_message`'s `now` its arrival): nothing waits on it while a realtime run is on past tick 0. In
        lockstep, at the start and in the drain (which ends when the last plans are in) it is taken at once."""
        return self.clock == "realtime" and self.phase in LIVE and self.world.tick > 0

    def wants_loop(self) -> bool:
        """The tick has every command and the next one starts when it is recorded: in lockstep, and at tick 0
        in realtime (the wall clock starts with it). A later realtime tick is recorded at its deadline, in the
        loop's one pass per tick that also sends the next states."""
        return self.needs_commands_at_once() and self.tick_complete()

    # ------------------------------------------------------------ time
    def next_deadline(self) -> float | None:
        return None if self.phase is Phase.DONE else self.deadline

    def advance(self, now: float) -> list:
        """Everything that the events so far and the time allow: start, ticks, the end."""
        out: list = []
        while self.phase is not Phase.DONE:  # each phase's handler: True if it moved on
            if not self._handlers[self.phase](now, out):
                break
        return out

    def _joining(self, now: float, out: list) -> bool:
        if self.ids <= self.alive:
            self.fire(Event.JOINED)
            self.deadline = now + self.join_timeout
            self.next_start = now
            return True
        if now >= self.deadline:
            out += self._fail(f"agents {sorted(self.ids - self.alive)} did not join run '{self.run}' within "
                              f"{self.join_timeout:.0f} s")
        return False

    def _starting(self, now: float, out: list) -> bool:
        if self.ids <= set(self.ready):
            self.fire(Event.READY)
            self.stats.loop_t0, self.started = now, True
            self.last_heard = {i: now for i in self.ids}
            out += self._states(now)
            return True
        if now >= self.deadline:
            out += self._fail(f"agents {sorted(self.ids - set(self.ready))} never became ready")
        elif now >= self.next_start:
            out.append(Publish(keys.control(self.run), self._control("start")))
            self.next_start = now + START_REPEAT
        return False

    def _states(self, now: float) -> list:
        w = self.world
        self.cmds, self.tick_start, self.complete_at = {}, now, None
        out = []
        for i in sorted(i for i, s in self.rejoining.items() if s * self.scn.feedback_rate <= w.tick):
            del self.rejoining[i]
            self.lost.discard(i)
            self.last_heard[i], self.silent[i] = now, 0
            self.rejoined.add(i)  # its first command needs the solve from this tick's state: it may be late
            self.stats.rejoined.append({"agent": i, "t": round(w.t, 9)})
            out += self._event(f"agent {i} rejoined the run at t = {w.t:.2f} s", "WARN")
        if self.clock == "lockstep" or w.tick == 0:
            self.deadline = now + min(LOCKSTEP_TIMEOUT, self.scn.agent_timeout + 1e-3)
        else:
            self.deadline = self.t0 + (w.tick + 1) * w.h
        x = w.X  # every agent's state, in the order of scn.ids
        if not np.isfinite(x).all():
            bad = next(i for i in self.scn.ids if not np.isfinite(w.x[i]).all())
            return self._fail(f"agent {bad}: the state became non-finite at t = {w.t:.2f} s")
        lost = tuple(sorted(self.lost - set(self.rejoining)))  # an agent that finds itself here starts over
        sts = States(tick=w.tick, t=w.t, x=x, run_id=self.run_id, lost=lost)
        data = self._states_template.render(sts) if self._states_template is not None else None
        if data is None:  # the first tick's, or a new `lost`
            data = encode(sts)
            self._states_template = Template.of(sts, data)
        return out + [Publish(self._states_key, data, droppable=self.clock == "realtime", urgent=True)]

    def _running(self, now: float, out: list) -> bool:
        w = self.world
        for i in sorted(self.ids - self.lost - self.cmds.keys()):
            if now - self.last_heard[i] > self.scn.agent_timeout and w.tick > 0:
                out += self._lose(i, f"sent no command for {self.scn.agent_timeout:g} s")
        if self.phase is Phase.DONE:
            return False
        for i in self.lost:
            self.cmds[i] = self._safe_command(i)
        complete = self.cmds.keys() >= self.ids
        if self.clock == "lockstep" or w.tick == 0:
            if not complete:
                if now >= self.deadline:
                    out += self._fail(f"no command from agents {sorted(self.ids - set(self.cmds))} for tick "
                                      f"{w.tick} within {self.deadline - self.tick_start:.0f} s")
                return False
            if self.clock == "realtime" and not self._first_plans_in(now):
                return False
        else:
            if not complete and now < self.deadline:
                return False
            for i in sorted(self.ids - set(self.cmds)):
                if i in self.rejoined:  # taken back, its first plan still being solved (from the state of the
                    # rejoin tick, after its higher-priority neighbours'): u_loc until its first command, no
                    # strike (agent_timeout still applies)
                    self.cmds[i] = self._safe_command(i)
                    continue
                self.rec.counters["missed_commands"] += 1
                self.silent[i] = self.silent.get(i, 0) + 1
                if self.silent[i] >= self.scn.feedback_rate:  # a held command is outside Lemma 2's tube
                    out += self._event(f"agent {i} sent no command for a whole sampling period (t = {w.t:.2f} s): "
                                       "its body gets the safe input until it is back", "WARN")
                    self.lost.add(i)
                    self.rec.counters["unreachable"] += 1
                    self.stats.dropped.append({"agent": i, "t": round(w.t, 9),
                                               "why": "sent no command for a whole sampling period"})
                    self.cmds[i] = self._safe_command(i)
                    continue
                missed = self.stats.missed[i] = self.stats.missed.get(i, 0) + 1
                if worth_logging(missed):
                    out += self._event(f"agent {i} missed the deadline of tick {w.tick} (its miss #{missed}); "
                                       "previous command held", "WARN")
                if i in self.last:
                    self.cmds[i] = self.last[i]
            if not self.ids <= set(self.cmds):
                out += self._fail(f"agents {sorted(self.ids - set(self.cmds))} sent no command before tick {w.tick}")
                return False
        out += self._record(now)
        if w.done:
            self.stats.loop_time = now - self.stats.loop_t0
            self.fire(Event.LAST_TICK)
            self.deadline = now + DRAIN
            return True
        try:
            w.step({i: c.u for i, c in self.cmds.items()},
                   {i: c.x_bar for i, c in self.cmds.items()} if w.steers else None)
        except WorldError as exc:
            out += self._fail(str(exc))
            return False
        if self.clock == "realtime":
            if self.t0 is None:  # the wall clock starts after tick 0 (the first solves)
                self.t0 = now - w.h
            self.fire(Event.STEPPED)
            self.deadline = self.t0 + w.tick * w.h
            return True
        out += self._states(now)
        return True

    def _first_plans_in(self, now: float) -> bool:
        """Realtime, tick 0 complete: the wall clock starts once every agent's step-1 plan is in as well, at most a
        sampling period after the tick had its commands. Plan 1 needs no measurement past x(0) (Algorithm 2: its
        x_bar(t_1) is plan 0's nominal successor), so it is the same plan made now or during [t_0, t_1); made now,
        the run's first warm solves, every agent's at once and each key's first decodes, are off the clock as the
        cold ones of tick 0 are, and no tick waits behind them."""
        if self.scn.steps < 1:
            return True
        done = self.complete_at if self.complete_at is not None else now
        if now >= done + self.scn.delta or all((i, 1) in self.recorded for i in self.ids - self.lost):
            return True
        self.deadline = min(self.deadline, done + self.scn.delta)  # the loop comes back then at the latest
        return False

    def _waiting(self, now: float, out: list) -> bool:
        """realtime: the next tick starts on the wall clock."""
        if now < self.deadline:
            return False
        self.fire(Event.DUE)
        out += self._states(now)
        return True

    def _record(self, now: float) -> list:
        w = self.world
        self.last.update(self.cmds)
        self.rec.record(w.tick, w.t, w.X, self.cmds, w.W)
        self.stats.tick_times.append((now if self.complete_at is None else self.complete_at) - self.tick_start)
        return [Observe("tick", (w.tick, w.t, w.x, dict(self.cmds)))]  # w.x: a fresh dict of read-only views

    def _draining(self, now: float, out: list) -> bool:
        """Wait (at most DRAIN s) for the plans of the last instant, which travel apart from the commands."""
        last = self.scn.steps
        missing = [i for i in sorted(self.ids - self.lost) if (i, last) not in self.recorded]
        if missing and now < self.deadline:
            return False
        for i in missing:
            out += self._event(f"agent {i}: its step-{last} plan never reached the plant", "WARN")
        out.append(Publish(keys.control(self.run), self._control("stop")))
        self.rec.counters["rejected_messages"] = self.stats.rejected_total()
        self.fire(Event.END)
        out.append(Finish("completed"))
        return False
