"""Agent i's side of the protocol as a sans-I/O state machine (no Zenoh, no clock, no threads).

The shell feeds it what arrives (`receive_message`, `receive_liveliness`,
`receive_replies`) and the time, and carries out the actions it returns; it calls
`respond` after each batch of events (answer the newest state: microseconds) and
`work` when nothing is waiting (one solve).  Phases (TRANSITIONS, drawn in
docs/architecture.md):

joining      declared; waits for the plant's `start`
discovering  every roster agent alive -> query their announcements
ready        neighbours from the announced x0, plans subscribed, `ready` sent
restarting   states arrive, no plan of its own yet: its first plan (of step
             first_step: 0 at the start, later after a restart) starts from the
             measured state of that instant, whenever Algorithm 1 lets it start
running      answers states; plans step k+1 as soon as Algorithm 1 allows it
done         a Finish action was returned

Plan one period ahead: Algorithm 2 never resets the nominal state, so the OCP of
step k+1 needs only stage 1 of plan k and the neighbours' plans; it is solved
during [t_k, t_{k+1}) and a feedback tick only evaluates u = u_bar - k (x - x_bar).
In realtime a plan still missing when the state of its first tick arrives is
replaced by the Appendix B candidate, published as this agent's plan of that step.
"""
from __future__ import annotations

import ctypes
import functools
from enum import StrEnum
from typing import TYPE_CHECKING

import numpy as np

from tubempc.agents.controller import AgentController, PlanJob
from tubempc.agents.ocp import Solution
from tubempc.problem.tube import AgentDesign
from tubempc.problem.graph import neighbour_graph, priority_rank
from tubempc.problem.scenario import Scenario
from tubempc.protocol import keys
from tubempc.problem import spatial
from tubempc.protocol.actions import (Answer, Finish, Log, Publish, Query, Serve, Subscribe, Token, Unsubscribe,
                                      Watch)
from tubempc.protocol.codec import KeyTemplates, ProtocolError, Template, decode, encode, encode_trusted
from tubempc.protocol.machine import Machine, every
from tubempc.protocol.messages import Announce, Command, Commands, Control, Plan, Ready, State, States, Unchanged
from tubempc.protocol.rules import JOIN_TIMEOUT, check_plan_shape, worth_logging

from tubempc.agents.tick import C_STARTS, INT64

if TYPE_CHECKING:
    from tubempc.agents.tick import Tick

PLAN_TEMPLATES = KeyTemplates()  # the plans' keys' templates, shared by the sessions of a process
LOCKSTEP_PLAN_TIMEOUT = 60.0  # s: a lockstep neighbour this late has failed, not lagged
PLAN_WINDOW = 2  # a neighbour's plan may be this many steps ahead of the newest state seen
PLANT_GRACE = 1.0  # s between the plant's token going and giving up on it: its `stop` may be on its way
REQUERY_INTERVAL = 0.5  # s between two queries for the roster's announcements while one is missing (a token
# without its agent, e.g. an impostor's, or an agent still starting): a bounded rate, never a tight loop


def commands_message(answers: list[Answer], ids, templates: dict | None = None) -> list[Publish]:
    """The answers of one pass of a process hosting agents `ids` on cmds/<ids>: one Commands message per tick
    answered (always one, unless a session lags its process's others). templates: the host's last Commands
    per key (codec.Template), rendered instead of encoded when the new one has its shape."""
    by_tick: dict[int, list[Command]] = {}
    for a in answers:
        by_tick.setdefault(a.command.tick, []).append(a.command)
    key = _cmds_key(answers[0].run, tuple(ids))
    out = []
    for _, cmds in sorted(by_tick.items()):
        msg = Commands.pack(cmds)
        template = templates.get(key) if templates is not None else None
        data = template.render(msg) if template is not None else None
        if data is None:
            data = encode_trusted(msg)
            if templates is not None:
                templates[key] = Template.of(msg, data)
        out.append(Publish(key, data, droppable=answers[0].droppable, urgent=True))
    return out


def quick_commands(sessions: list["AgentSession"], ids, data: bytes, templates: dict,
                   tk: "Tick | None" = None) -> tuple[Publish, bool] | None:
    """The common tick of a host's live sessions, all at once: a States payload of the shape of the last one
    (the first session's template) that is every session's common tick (`AgentSession.quick`), answered with the
    Commands of the shape of the host's last one (`templates`, as `commands_message` keeps them), in Python
    floats and by template: what `receive_message`, `respond` and `commands_message` return for it, bit for bit
    (tests/test_sessions.py), with neither a message object nor a NumPy call. Returns the Publish and whether the
    tick starts a sampling period (a solve may start); None: the full path decides. tk: agents/tick.py's C tick,
    the same bytes again, where it takes the templates."""
    s0 = sessions[0]
    st = s0._states_template
    if st is None:
        return None
    if tk is not None:
        key = _cmds_key(s0.run, tuple(ids))
        ct = templates.get(key)
        if ct is None or (ct is not tk.ct and ct.fixed["ids"] != tuple(s.id for s in sessions)):
            ct = _all_answer(sessions, st.fixed["run_id"], ids, templates)
            if ct is None:
                return None
        if (tk.st is st and tk.ct is ct) or tk.bind(st, ct, sessions):
            return _quick_c(sessions, data, st, ct, key, tk)
    vals = st.scan(data, floats=True)
    if vals is None:
        return None
    got = dict(zip(st.names, vals))
    tick, run_id, lost = got["tick"], st.fixed["run_id"], st.fixed["lost"]
    for s in sessions:
        if s.id in lost or not s.quick(tick, run_id):
            return None
    key, hosted = _cmds_key(s0.run, tuple(ids)), tuple(s.id for s in sessions)
    ct = templates.get(key)
    if ct is None or ct.fixed["ids"] != hosted:
        ct = _all_answer(sessions, run_id, ids, templates)
    if ct is None or ct.fixed["run_id"] != run_id or ct.fixed["ids"] != hosted:
        return None
    x, u, x_bar, u_bar = got["x"], [], [], []
    if type(x) is not tuple:
        x = x.tolist()
    for s in sessions:
        a, b = s._offset
        su, sx, sb = s.ctrl.feedback_values(tick, x[a:b])
        u += su
        x_bar += sx
        u_bar += sb
    out = ct.render_values([{"tick": tick, "u": u, "x_bar": x_bar, "u_bar": u_bar}[n] for n in ct.names])
    if out is None:
        return None
    starts = False
    for s in sessions:
        starts = starts or s.last_tick // s.ctrl.rate != tick // s.ctrl.rate
        s.last_tick, s.waiting_since = tick, None
    return Publish(key, out, droppable=s0.clock == "realtime", urgent=True), starts


def _all_answer(sessions: list["AgentSession"], run_id: int, ids, templates: dict) -> Template | None:
    """The Commands template of every live session answering one tick, kept in `templates` by commands_message
    itself: the sessions answer their first tick as their first solves end, in several passes, so the last
    Commands sent holds some of them, and the next tick would take the full path. None until every session runs
    with a plan (then its shape is known)."""
    if not all(s.phase is Phase.RUNNING and s.ctrl is not None and s.ctrl.plan is not None for s in sessions):
        return None
    answers = []
    for s in sessions:
        a, b = s._offset
        answers.append(Answer(s.run, Command.trusted(agent_id=s.id, tick=0, u=np.zeros(s.ctrl.m),
                                                     x_bar=np.zeros(b - a), u_bar=np.zeros(s.ctrl.m), run_id=run_id)))
    commands_message(answers, ids, templates)
    return templates.get(_cmds_key(sessions[0].run, tuple(ids)))


def _quick_c(sessions: list["AgentSession"], data: bytes, st: Template, ct: Template, key: str,
             tk: "Tick") -> tuple[Publish, bool] | None:
    """quick_commands by agents/tick.c's tk_tick, in one call: the same checks, on the sessions' rows (a row
    disarmed since the last tick is armed again here, once), the arithmetic and the bytes."""
    if len(sessions) != len(tk.ids):
        return None  # a session left: the next tick binds the template of those still here
    while True:
        n = tk.tick(tk.ctx_at, data, len(data))
        if n >= 0:
            return Publish(key, ctypes.string_at(tk.addr[2], n), droppable=sessions[0].clock == "realtime",
                           urgent=True), bool(tk.ctx[C_STARTS])
        if n == -1 or not sessions[-2 - n]._arm():
            return None


@functools.lru_cache(maxsize=64)
def _cmds_key(run: str, ids: tuple[int, ...]) -> str:
    return keys.cmds(run, ids)


def _graph_and_rank(anns: dict[int, Announce], priority: str) -> tuple[dict, dict]:
    """The neighbour graph of the announced x0 and ranges, and its priority rank; the agents a process
    hosts see the same announcements, so it is computed once for all of them (O(N^2))."""
    return _graph_of(priority, tuple((j, tuple(a.x0.tolist()), a.sensing_range) for j, a in sorted(anns.items())))


@functools.lru_cache(maxsize=4)
def _graph_of(priority: str, anns: tuple) -> tuple[dict, dict]:
    """_graph_and_rank on a hashable key: (priority, ((j, x0_j, d_j), ...)) sorted by j."""
    graph = neighbour_graph({j: np.array(x0) for j, x0, _ in anns}, {j: d for j, _, d in anns})
    return graph, priority_rank(graph, priority)


class Phase(StrEnum):
    JOINING = "joining"
    DISCOVERING = "discovering"
    READY = "ready"
    RESTARTING = "restarting"
    RUNNING = "running"
    DONE = "done"


class Event(StrEnum):
    START = "start"  # the plant's first `start`, this agent in its roster
    JOINED = "joined"  # every roster agent's announcement: neighbours known, plans subscribed, `ready` sent
    FIRST_STATE = "first state"  # the plant's first state reached this agent
    RESTART = "restart"  # its nominal state starts over from a later measurement (restart_at)
    FIRST_PLAN = "first plan"  # its first plan since joining or restarting is adopted
    END = "end"  # stop, abort, or a failure: a Finish action goes with it (accepted anywhere: idempotent)


TRANSITIONS = {
    (Phase.JOINING, Event.START): Phase.DISCOVERING,
    (Phase.DISCOVERING, Event.JOINED): Phase.READY,
    (Phase.READY, Event.FIRST_STATE): Phase.RESTARTING,
    (Phase.RESTARTING, Event.RESTART): Phase.RESTARTING,
    (Phase.RESTARTING, Event.FIRST_PLAN): Phase.RUNNING,
    (Phase.RUNNING, Event.RESTART): Phase.RESTARTING,
    **every(Phase, Event.END, Phase.DONE),
}
LIVE = (Phase.RESTARTING, Phase.RUNNING)  # the run is on: states arrive and are answered


# AgentSession._row, what agents/tick.c's tk_tick reads of a session (tick.c's R_* indices)
R_ARMED, R_LAST, R_MAX, R_RATE, R_REALTIME, R_RUN, R_STEP_A, R_PLAN_A, R_STEP_B, R_PLAN_B, R_SIZE = range(11)
_ARMING = frozenset({"phase", "state", "ctrl", "clock", "run_id", "_max_tick", "waiting_since"})  # what quick reads


class AgentSession(Machine):
    TRANSITIONS = TRANSITIONS

    def __setattr__(self, name: str, value) -> None:
        if name in _ARMING:  # a change of what `quick` checks disarms the row (agents/tick.c reads it)
            row = self.__dict__.get("_row")
            if row is not None and row[R_ARMED] and self.__dict__.get(name, _ARMING) is not value:
                row[R_ARMED] = 0
        object.__setattr__(self, name, value)

    @property
    def last_tick(self) -> int:
        """The newest tick answered (or taken), -1 before the first: kept in the row, where tk_tick writes it."""
        return int(self._row[R_LAST])

    @last_tick.setter
    def last_tick(self, tick: int) -> None:
        self._row[R_LAST] = tick

    def __init__(self, scn: Scenario, design: AgentDesign, controller: AgentController, run: str,
                 make_controller=None, join_timeout: float = JOIN_TIMEOUT):
        self._row = np.zeros(R_SIZE, dtype=np.int64)  # AgentSession.quick's inputs as tk_tick reads them (_arm)
        self._armed: tuple = ()  # the packed plans the row points at, kept alive with it
        self.scn, self.d, self.run, self.id = scn, design, run, design.id
        self._plant_key = keys.plant_alive(run)
        self.spec = scn.agent(self.id)
        self.ctrl_ready, self.make_controller = controller, make_controller
        self.join_timeout = join_timeout
        self.phase = Phase.JOINING
        self.ctrl: AgentController | None = None
        self.clock = "lockstep"
        self.run_id = 0  # the identity of the plant's run, bound at its first `start`
        self.roster: tuple[int, ...] = ()
        self.alive: set[int] = set()
        self.subscribers: set[int] = set()
        self.consumers: set[int] = set()
        self.plant_alive = False
        self.querying = False
        self.query_again_at: float | None = None  # an announcement was missing: ask again then (REQUERY_INTERVAL)
        self.missing: set[int] = set()  # roster agents alive whose announcement the last query did not return
        self.pending_query = ""  # what the last liveliness Query asked: "self" (a twin of this id?) or "plant"
        self.plant_gone_at: float | None = None
        self.sent_plans: dict[int, bytes] = {}  # the two newest plans published, for a neighbour joining late
        self.deadline: float | None = None
        self.state: State | None = None  # the newest unanswered state
        self.first_state: State | None = None  # the measured state of the first plan's instant
        self.last_tick = -1
        self.waiting_since: float | None = None
        self.counters = {"rejected": 0, "dropped_states": 0, "candidates": 0, "late_plans": 0, "stale_solves": 0,
                         "late_steps": 0, "fallbacks": 0}
        self.solving = False  # a job from begin_work is out (with its shell's solver)
        ends = np.cumsum([0] + [a.n for a in scn.agents])
        k = scn.ids.index(self.id)
        self._offset, self._total_n = (int(ends[k]), int(ends[k + 1])), int(ends[-1])
        self.near_cells: frozenset[tuple[int, int]] = frozenset()  # collision avoidance: the cells subscribed
        self._key_states, self._key_control = keys.states(run), keys.control(run)
        self._states_template: Template | None = None  # the last States decoded, for the next (codec.Template)
        self._sent_templates: dict[type, Template | None] = {}  # its last plan and notice sent, for the next
        self._max_tick = scn.steps * scn.feedback_rate

    # ------------------------------------------------------------ set-up
    def start(self, now: float) -> list:
        """Subscriptions, and a query for another process answering for this id; then `_declare`."""
        run, i = self.run, self.id
        self.deadline = now + self.join_timeout
        return [Subscribe(keys.states(run), urgent=True), Subscribe(keys.control(run)),
                self._ask("self", Query(keys.announce(run, i)))]  # a twin of this id? (then _declare)

    def _declare(self) -> list:
        """Declarations, in an order where whoever sees the token can already reach the rest."""
        run, i = self.run, self.id
        ann = encode(Announce(agent_id=i, x0=self.spec.x0, radius=self.spec.radius,
                              sensing_range=self.spec.sensing_range, z_tilde=self.d.z_tilde, trigger=self.spec.trigger,
                              speed=self.d.speed or 0.0))
        return [Serve(keys.announce(run, i), ann),
                Watch(keys.subscribed_to(run, i)), Watch(keys.plant_alive(run)), Watch(keys.agent_alive_all(run)),
                Token(keys.agent_alive(run, i))]

    def _ask(self, what: str, query: Query) -> Query:
        self.pending_query = what
        return query

    def _reject(self, key: str, exc: ProtocolError) -> list:
        self.counters["rejected"] += 1
        n = self.counters["rejected"]
        return [Log("WARN", f"agent {self.id}: rejected message #{n} on {key}: {exc.reason}")] if worth_logging(n) \
            else []

    def _fail(self, reason: str) -> list:
        self.fire(Event.END)
        return [Finish("failed", f"agent {self.id}: {reason}")]

    # ------------------------------------------------------------ events
    def receive_message(self, key: str, data: bytes, now: float) -> list:
        if self.phase is Phase.DONE:
            return []
        try:
            if key == self._key_states:
                sts = self._states_template.match(data) if self._states_template is not None else None
                if sts is None:  # the first States, or one of another shape (a new `lost`, a new run)
                    sts = decode(data, expect=States)
                    self._states_template = Template.of(sts, data)
                return self._state(self._own(sts), now, dropped=self.id in sts.lost)
            if key == self._key_control:
                return self._control(decode(data, expect=Control), now)
            j = keys.agent_id_of(key)
            cell = keys.cell_of_key(key)
            if cell is not None:
                return self._near_plan(cell, PLAN_TEMPLATES.decode(key, data, Plan, j))
            msg = PLAN_TEMPLATES.decode(key, data, (Plan, Unchanged), j)
            return self._plan(msg) if isinstance(msg, Plan) else self._unchanged(msg)
        except ProtocolError as exc:
            return self._reject(key, exc)

    def _control(self, ctl: Control, now: float) -> list:
        if self.phase is not Phase.JOINING and ctl.run_id != self.run_id:
            raise ProtocolError(f"control '{ctl.kind}' of run id {ctl.run_id}, not of the plant this agent joined",
                                "run_id")
        if self.phase is Phase.JOINING and ctl.kind != "start":  # no plant joined yet: no `stop` can be its
            raise ProtocolError(f"control '{ctl.kind}' before any start", "run_id")
        if ctl.kind == "start":
            if self.phase is Phase.JOINING:
                if self.id not in ctl.roster:
                    return self._fail(f"not in the plant's roster {list(ctl.roster)}")
                self.roster, self.clock = ctl.roster, ctl.clock
                self.fire(Event.START)
                self.run_id = ctl.run_id
                return self._maybe_query()
            if self.phase is Phase.READY or self.phase in LIVE:  # the plant repeats `start` until everyone is ready
                return [Publish(keys.ready(self.run, self.id), self._ready())]
            return []
        self.fire(Event.END)
        if ctl.kind == "abort":
            return [Finish("aborted", f"agent {self.id}: the plant aborted the run: {ctl.reason}")]
        return [Finish("completed")]

    def _ready(self) -> bytes:
        return encode(Ready(agent_id=self.id, neighbours=self.ctrl.neighbours, run_id=self.run_id,
                            from_step=self.ctrl.first_step))

    def _maybe_query(self) -> list:
        if self.phase is Phase.DISCOVERING and not self.querying and self.query_again_at is None \
                and set(self.roster) <= self.alive:
            self.querying = True
            return [Query(keys.announce_all(self.run))]
        return []

    def _own(self, sts: States) -> State:
        """This agent's state in the plant's States of a tick."""
        if sts.x.shape != (self._total_n,):
            raise ProtocolError(f"states of {sts.x.size} values at tick {sts.tick}; the scenario's agents have "
                                f"{self._total_n}", "shape")
        a, b = self._offset
        return State.trusted(agent_id=self.id, tick=sts.tick, t=sts.t, x=sts.x[a:b], run_id=sts.run_id)

    def _state(self, st: State, now: float, dropped: bool = False) -> list:
        """dropped: the plant drives this agent's body with the safe input (it heard no command for a
        sampling period: a link cut toward the plant alone, a stall) and has not taken it back."""
        if self.ctrl is None:
            raise ProtocolError(f"state for tick {st.tick} before the start", "stale")
        if st.run_id != self.run_id:
            raise ProtocolError(f"state of run id {st.run_id}, not of the plant this agent joined", "run_id")
        if st.tick <= self.last_tick:
            raise ProtocolError(f"state for tick {st.tick}, not after {self.last_tick}", "stale")
        if st.tick > self.scn.steps * self.scn.feedback_rate:
            raise ProtocolError(f"state for tick {st.tick}, after the last tick of the run", "range")
        if st.x.shape != (self.spec.n,):
            raise ProtocolError(f"state of shape {st.x.shape}, agent {self.id} has {self.spec.n} states", "shape")
        out = []
        first_tick = self.first_tick
        planless = self.phase is not Phase.RUNNING  # ready or restarting: its first plan is not made yet
        gap = self.last_tick >= 0 and self.clock == "realtime" and st.tick - self.last_tick > self.ctrl.rate
        # dropped while it thought itself running (not while it is restarting: no plan yet, or its first
        # instant not reached, by which time the plant has its `ready`; if not, it asks again)
        dropped = dropped and not planless and st.tick >= first_tick
        # restarting, and the state of its first instant never came (dropped, or overtaken by a newer one):
        # its first plan cannot start from it, so it asks for a later instant
        missed = planless and self.first_state is None and self.last_tick >= 0 and st.tick > first_tick
        # realtime, restarting, a whole sampling period past its first instant, and its first solve cannot
        # start: a neighbour plan it waits for was lost (sent while this process was frozen, say) and never
        # comes (B9). A solve that is merely slow is waited for: its plan is late, not missing.
        missed = missed or (planless and self.clock == "realtime" and self.last_tick >= 0 and not self.solving
                            and st.tick >= first_tick + self.ctrl.rate
                            and bool(self.ctrl.waiting_for(self.ctrl.first_step)))
        restart = (self.last_tick < 0 and st.tick > 0) or gap or dropped or missed
        if not restart and self.clock == "lockstep" and st.tick != self.last_tick + 1:
            raise ProtocolError(f"state for tick {st.tick} while tick {self.last_tick + 1} is due", "range")
        if self.phase is Phase.READY:
            self.fire(Event.FIRST_STATE)
        if restart:
            # joining a running run (a restart), back after a whole sampling period without states (a
            # partition: its nominal state is stale and the plant has driven its body), dropped by the plant,
            # or without the state of its first instant: start over from the measurement three instants on,
            # so that every neighbour plan it needs is made after now
            why = f"no state for {st.tick - self.last_tick} ticks" if gap else \
                "the plant drives its body with the safe input" if dropped else \
                f"no first plan for its first instant {self.ctrl.first_step}" if missed else \
                "joined a running run"
            self.ctrl.restart_at(st.tick // self.ctrl.rate + 3)
            self.fire(Event.RESTART)
            self.first_state = None
            out = [Publish(keys.ready(self.run, self.id), self._ready()),
                   Log("WARN", f"agent {self.id}: {why} at tick {st.tick}; its nominal state restarts from the "
                               f"measurement at step {self.ctrl.first_step}")]
        if self.state is not None:  # newest state wins: the older one is never answered
            self.counters["dropped_states"] += 1
        if self.phase is Phase.RESTARTING and st.tick == self.first_tick:
            self.first_state = st  # the first plan starts from it, whenever Algorithm 1 lets it start
        self.last_tick, self.state = st.tick, st
        return out

    @property
    def first_tick(self) -> int:
        """The tick of its first plan's instant (step first_step: 0, or the step it restarts from)."""
        return self.ctrl.first_step * self.ctrl.rate

    def _neighbours_message(self, p: Plan | Unchanged, what: str = "plan") -> None:
        """The checks every plan or notice of a neighbour passes."""
        if self.ctrl is None or p.agent_id not in self.ctrl.neighbours:
            raise ProtocolError(f"{what} of agent {p.agent_id}, not a neighbour of agent {self.id}", "agent_id")
        self._check_window(p, what)

    def _check_window(self, p: Plan | Unchanged, what: str = "plan") -> None:
        if p.run_id != self.run_id:
            raise ProtocolError(f"{what} of run id {p.run_id}, not of this run", "run_id")
        newest = max(self.last_tick, 0) // self.scn.feedback_rate
        if p.step > newest + PLAN_WINDOW:
            raise ProtocolError(f"{what} for step {p.step} while step {newest} is the newest", "range")

    def _check_shape(self, p: Plan) -> None:
        check_plan_shape(self.scn, p)

    def _unchanged(self, u: Unchanged) -> list:
        """A neighbour's "unchanged at step k": its last sent plan, shifted, is its plan of step k."""
        if self.scn.exchange != "triggered":
            raise ProtocolError(f"unchanged notice of agent {u.agent_id} in a run with exchange = "
                                f"'{self.scn.exchange}'", "tag")
        self._neighbours_message(u, "notice")
        self.ctrl.receive_unchanged(u)
        return []

    def _plan(self, p: Plan) -> list:
        self._neighbours_message(p)
        self._check_shape(p)
        out = []
        if self.ctrl.rejoin(p.agent_id):  # it came back: coupled again from its first plan on
            out.append(Log("WARN", f"agent {self.id}: neighbour {p.agent_id} rejoined at step {p.step}"))
        self.ctrl.receive_plan(p)
        return out

    def _near_plan(self, cell: tuple[int, int], p: Plan) -> list:
        """A plan on a spatial key: validated as plans are, and its key's cell must be its position's."""
        if p.agent_id == self.id:  # its own, back from a cell it subscribes to
            return []
        if self.ctrl is None or not self.ctrl.collide or p.agent_id not in self.ctrl.near_inbox:
            raise ProtocolError(f"near plan of agent {p.agent_id}, not of another agent of this run", "agent_id")
        self._check_window(p)
        self._check_shape(p)
        p0 = self.ctrl.plan_position(p, 0)
        if spatial.cell_of(p0, self.ctrl.reach.cell) != cell:
            raise ProtocolError(f"near plan of agent {p.agent_id} under cell {cell}, not the cell of its position "
                                f"{p0.tolist()}", "range")
        out = []
        j = p.agent_id
        if j in self.ctrl.lost and j not in self.ctrl.neighbours and j in self.alive and self.ctrl.rejoin(j):
            # a near-only agent that left is back (its token, then a plan): avoided again from this plan on (a
            # neighbour comes back at its first plan on its own key, _plan); a plan in flight after its token
            # went is not enough
            out.append(Log("WARN", f"agent {self.id}: agent {j} is back; it is avoided again"))
        if j not in self.ctrl.lost:
            self.ctrl.receive_plan(p)
        return out

    def receive_liveliness(self, key: str, alive: bool, now: float) -> list:
        if self.phase is Phase.DONE:
            return []
        if key == self._plant_key:
            if alive:
                self.plant_alive = True
            elif self.plant_alive and self.phase is not Phase.JOINING:
                # a token under this key went; ask whether the plant's own is still there (an impostor's
                # token, or one the ACL never let through, can go without the plant going)
                self.pending_query = "plant"
                return [Query(keys.plant_alive(self.run), liveliness=True)]
            return []
        try:
            j = keys.agent_id_of(key)
        except ProtocolError as exc:
            return self._reject(key, exc)
        if "/alive/sub/" in key:  # "agent j has subscribed to my plans"
            new = alive and j not in self.subscribers
            (self.subscribers.add if alive else self.subscribers.discard)(j)
            if new and self.phase in LIVE and self.sent_plans:
                # a neighbour that (re)joined mid-run: its subscription may have come after my newest plans
                return [Publish(keys.plan(self.run, self.id), data) for _, data in sorted(self.sent_plans.items())]
            return []
        if alive:
            self.alive.add(j)
            return self._maybe_query()
        self.alive.discard(j)
        if self.ctrl is not None and j in self.ctrl.neighbours and self.last_tick < self.scn.steps * self.scn.feedback_rate:
            self.ctrl.drop(j)
            return [Log("WARN", f"agent {self.id}: neighbour {j} left the run; its coupling constraint is dropped")]
        if self.ctrl is not None and j in self.ctrl.near_inbox and j not in self.ctrl.lost:
            self.ctrl.drop(j)  # nobody waits for the plans of an agent that left
            return [Log("WARN", f"agent {self.id}: agent {j} left the run; it is no longer avoided")]
        return []

    def receive_replies(self, replies: list[tuple[str, bytes]], now: float) -> list:
        """The replies of the last Query: announcements of the roster, or the plant's liveliness token."""
        if self.pending_query == "self":  # is another process already agent i of this run? (its announcement:
            self.pending_query = ""       # a token alone may be anyone's, and must not keep the real agent out)
            for key, data in replies[:8]:
                try:
                    decode(data, expect=Announce, key_agent_id=keys.agent_id_of(key))
                except ProtocolError:
                    continue
                return self._fail(f"another process is already agent {self.id} of run '{self.run}' (it answers "
                                  "for that id): two processes may not share an id")
            return self._declare()
        if self.pending_query == "plant":
            self.pending_query = ""
            if not replies:  # gone; its `stop` may still be on its way (another path than the token's)
                self.plant_gone_at = now
            return []
        self.querying = False
        out, found = [], {}
        replies = replies[:4 * len(self.roster) + 4]  # anyone may declare a queryable here: bounded work
        for key, data in replies:
            try:
                a = decode(data, expect=Announce, key_agent_id=keys.agent_id_of(key))
            except ProtocolError as exc:
                out += self._reject(key, exc)
                continue
            if a.agent_id in self.roster:
                found[a.agent_id] = a
        missing = set(self.roster) - set(found)
        if self.phase is not Phase.DISCOVERING:
            return out
        if missing:  # asked again in REQUERY_INTERVAL s, from `advance`: never from here (B11: that recursed)
            self.missing = missing
            self.query_again_at = now + REQUERY_INTERVAL
            return out
        self.query_again_at = None
        return out + self._join(found)

    def _join(self, anns: dict[int, Announce]) -> list:
        graph, rank = _graph_and_rank(anns, self.scn.priority)
        nb = graph[self.id]
        if not nb:
            return self._fail(f"no announced agent lies within sensing range {self.spec.sensing_range} of "
                              f"x0 = {self.spec.x0.tolist()}")
        self.consumers = {j for j in anns if self.id in graph[j]}
        z = {j: anns[j].z_tilde for j in nb}
        trigger = {j: anns[j].trigger for j in nb}  # delta_j: the coupling limit is tightened by it (triggered)
        out = []
        if set(nb) == set(self.ctrl_ready.neighbours) and rank == self.ctrl_ready.rank:
            self.ctrl_ready.set_neighbour_z(z, trigger)
            self.ctrl = self.ctrl_ready
        else:
            out.append(Log("WARN", f"agent {self.id}: discovered neighbours {list(nb)}, the scenario gives "
                                   f"{list(self.ctrl_ready.neighbours)}"))
            self.ctrl = self.make_controller(z, rank)
            self.ctrl.set_neighbour_z(z, trigger)
        for j in nb:
            out += [Subscribe(keys.plan(self.run, j)), Token(keys.subscribed(self.run, self.id, j))]
        if self.scn.collision_avoidance:
            out += self._join_near(anns, set(nb))
        out.append(Log("INFO", f"agent {self.id}: neighbours {list(nb)}, consumers {sorted(self.consumers)}"))
        out.append(Publish(keys.ready(self.run, self.id), self._ready()))
        self.fire(Event.JOINED)
        return out

    def _join_near(self, anns: dict[int, Announce], nb: set[int]) -> list:
        """Collision avoidance: every agent's body, the cells around x0, and a token alive/sub/<i>/<j> for every
        j whose first plan this agent may need (declared after the subscriptions: one link, in order), so that j
        publishes it only once it can arrive; j, likewise, counts this agent among its consumers."""
        self.ctrl.set_bodies({j: (a.x0, a.radius, a.z_tilde, a.speed) for j, a in anns.items()})
        out = self._resubscribe([self.ctrl.position(self.id, 0)])
        x0 = {j: self.ctrl.position(j, 0) for j in anns}
        reach = self.ctrl.reach
        near0 = {j for j in anns if j != self.id and spatial.distance(x0[self.id], x0[j]) < reach.first_consumer(self.id, j)}
        self.consumers |= near0
        out += [Token(keys.subscribed(self.run, self.id, j)) for j in sorted(near0 - nb)]
        out.append(Log("INFO", f"agent {self.id}: collision avoidance, cell size {reach.cell:.4g}, "
                               f"{len(self.near_cells)} cells subscribed, may need the first plans of {sorted(near0)}"))
        return out

    def _resubscribe(self, centres) -> list:
        """Subscribe to the cells around `centres` first, then drop those no longer touched."""
        cells = self.ctrl.reach.cells(centres)
        new = [Subscribe(keys.near_cell(self.run, *c)) for c in sorted(cells - self.near_cells)]
        gone = [Unsubscribe(keys.near_cell(self.run, *c)) for c in sorted(self.near_cells - cells)]
        self.near_cells = cells
        return new + gone

    def _near_publish(self, plan: Plan, data: bytes) -> list:
        """The plan also under the cell of p_i^k, then the cells around p_i^k and p_i^{k+1}."""
        p0, p1 = self.ctrl.plan_position(plan, 0), self.ctrl.plan_position(plan, 1)
        cell = spatial.cell_of(p0, self.ctrl.reach.cell)
        return [Publish(keys.near(self.run, *cell, self.id), data, droppable=self.clock == "realtime")] + \
            self._resubscribe([p0, p1])

    # ------------------------------------------------------------ the loop
    def _command(self, st: State) -> list:
        out = self.ctrl.feedback(st.tick, st.x)  # checked finite when its Commands is encoded
        return [Answer(self.run, Command.trusted(agent_id=self.id, tick=st.tick, u=out.u, x_bar=out.x_bar,
                                                 u_bar=out.u_bar, run_id=self.run_id),
                       droppable=self.clock == "realtime")]

    def _publish_plan(self, plan: Plan, solve) -> list:
        solve = solve.but(rejected=self.counters["rejected"])
        msg = self.ctrl.outgoing(plan, solve)  # the plan, or a notice that it stays within delta_j (triggered)
        msg = msg.but(run_id=self.run_id, solve=solve)
        template = self._sent_templates.get(type(msg))
        data = template.render(msg) if template is not None else None  # encode's bytes, or None
        if data is None:
            data = encode(msg)
            self._sent_templates[type(msg)] = Template.of(msg, data)
        basis = self.ctrl.sent.step if self.ctrl.sent is not None else -1  # a notice's plan, for a late joiner
        self.sent_plans = {s: d for s, d in self.sent_plans.items() if s >= plan.step - 1 or s == basis} \
            | {plan.step: data}
        out = [Publish(keys.plan(self.run, self.id), data, droppable=self.clock == "realtime")]
        if self.scn.collision_avoidance:
            out += self._near_publish(plan, data)
        if solve.late_plans:
            self.counters["late_plans"] += solve.late_plans
            self.counters["late_steps"] += 1
            if worth_logging(n := self.counters["late_steps"]):  # an overload must not flood the log: counted
                out.append(Log("WARN", f"agent {self.id}: step {plan.step}: {solve.late_plans} neighbour plan(s) "
                                       f"late, shifted previous plans used (its step #{n} with late plans)"))
        if solve.fallback:
            self.counters["fallbacks"] += 1
            if worth_logging(n := self.counters["fallbacks"]):
                out.append(Log("WARN", f"agent {self.id}: step {plan.step}: {solve.status}; the Appendix B "
                                       f"candidate is its plan (its fallback #{n})"))
        return out

    def respond(self, now: float) -> list:
        """Answer the newest state if its plan exists; in realtime, replace a missing plan by the candidate."""
        st = self.state
        if self.phase not in LIVE or st is None:
            return []
        step = st.tick // self.ctrl.rate
        out = []
        if self.phase is Phase.RESTARTING and st.tick < self.first_tick:
            self.state = None  # joined mid-run: the plant drives this body until the first plan
            return []
        if not self.ctrl.has_plan(step):
            if self.clock != "realtime" or self.phase is Phase.RESTARTING:
                if self.waiting_since is None:
                    self.waiting_since = now
                return []
            while self.ctrl.next_step <= step:  # not ready in time: Appendix B's candidate is the plan
                self.counters["candidates"] += 1
                out += self._publish_plan(*self.ctrl.candidate(self.ctrl.next_step))
        self.state, self.waiting_since = None, None
        return out + self._command(st)

    def quick(self, tick: int, run_id: int) -> bool:
        """A state of `tick` (of run `run_id`, not dropped) is the common case: running, nothing unanswered, the
        tick after the last (in realtime, within a sampling period of it), and its instant's plan here; then
        `receive_message` and `respond` only answer it, with last_tick = tick (`quick_commands`)."""
        last = self.last_tick
        return self.phase is Phase.RUNNING and self.state is None and run_id == self.run_id and 0 <= last < tick \
            and tick <= self._max_tick and (tick - last <= self.ctrl.rate if self.clock == "realtime"
                                            else tick == last + 1) and self.ctrl.has_plan(tick // self.ctrl.rate)

    def _arm(self) -> bool:
        """The row of `quick`'s inputs for agents/tick.c: True once armed (the phase running, no state pending,
        no plan awaited, and the plans of the two newest instants packed); False: the full path decides."""
        row, c = self._row, self.ctrl
        row[R_ARMED] = 0
        if self.phase is not Phase.RUNNING or self.state is not None or self.waiting_since is not None or c is None \
                or not INT64[0] <= self.run_id < INT64[1]:
            return False
        steps = sorted(c.plans)[-2:]
        addrs = [c.plan_address(k * c.rate) for k in steps]
        if not steps or not all(addrs):
            return False
        if len(steps) == 1:
            steps, addrs = steps * 2, addrs * 2
        self._armed = tuple(c._packed[k] for k in steps)  # their arrays, alive while the row points at them
        row[R_MAX], row[R_RATE], row[R_REALTIME], row[R_RUN] = self._max_tick, c.rate, self.clock == "realtime", \
            self.run_id
        row[R_STEP_A], row[R_PLAN_A], row[R_STEP_B], row[R_PLAN_B] = steps[0], addrs[0], steps[1], addrs[1]
        row[R_ARMED] = 1
        return True

    def can_work(self) -> bool:
        """A solve is possible now: the next plan's inputs are all here."""
        if self.phase not in LIVE or self.solving:
            return False
        step = self.ctrl.next_step
        if step > self.scn.steps or step > self.last_tick // self.ctrl.rate + 1:  # plan k+1 during [t_k, t_k+1)
            return False
        first = self.first_state
        if self.phase is Phase.RESTARTING and not (first is not None and first.tick == step * self.ctrl.rate
                                                   and not self._unsubscribed()):
            return False  # the first plan (step 0, or a rejoin) starts from the measured state of its instant
        return not self.ctrl.waiting_for(step)

    def _unsubscribed(self) -> set[int]:
        """The consumers still in the run (their token up) not yet subscribed to its plans: its first plan
        waits for them, so that it reaches them."""
        return (self.consumers & self.alive) - self.subscribers

    def work(self, now: float) -> list:
        """One solve of Algorithm 1, here (call only when can_work())."""
        job = self.begin_work(now)
        return self.finish_work(job, self.ctrl.ocp.solve_job(job), now)

    def begin_work(self, now: float) -> PlanJob:
        """The next solve as a job for the shell's solver (call only when can_work()); its solution
        goes to finish_work.  Feedback goes on meanwhile."""
        self.solving = True
        return self.ctrl.prepare(self.ctrl.next_step, self.first_state.x if self.phase is Phase.RESTARTING else None)

    def finish_work(self, job: PlanJob, sol: Solution, now: float) -> list:
        """Publish the plan of a solved job; a job overtaken meanwhile (its step got the candidate, or the
        agent restarted) is dropped and counted."""
        self.solving = False
        adopted = self.ctrl.complete(job, sol)
        if adopted is None:
            self.counters["stale_solves"] += 1
            n = self.counters["stale_solves"]
            return [Log("WARN", f"agent {self.id}: the step-{job.step} solve ended after its plan was replaced "
                                f"({sol.solve_time_s * 1e3:.1f} ms); dropped (its #{n})")] if worth_logging(n) else []
        if self.phase is Phase.RESTARTING:
            self.fire(Event.FIRST_PLAN)
        elif self._row[R_ARMED]:
            self._arm()  # the new plan's instant among the row's two
        return self._publish_plan(*adopted)

    def next_deadline(self) -> float | None:
        if self.plant_gone_at is not None and self.phase is not Phase.DONE:
            return self.plant_gone_at + PLANT_GRACE
        if self.phase is Phase.DISCOVERING and self.query_again_at is not None:
            return min(self.query_again_at, self.deadline)
        if self.phase in (Phase.JOINING, Phase.DISCOVERING, Phase.READY):
            return self.deadline
        if self.phase in LIVE and self.waiting_since is not None and self.clock == "lockstep":
            return self.waiting_since + LOCKSTEP_PLAN_TIMEOUT
        return None

    def advance(self, now: float) -> list:
        """Time-outs."""
        dl = self.next_deadline()
        if dl is None or now < dl:
            return []
        if self.plant_gone_at is not None:
            return self._fail("the plant left the run")
        if self.phase is Phase.DISCOVERING and self.query_again_at is not None and now < self.deadline:
            self.query_again_at = None
            return self._maybe_query()
        if self.phase is Phase.JOINING:
            return self._fail(f"no start from a plant on run '{self.run}' within {self.join_timeout:.0f} s")
        if self.phase is Phase.DISCOVERING:
            missing = sorted(set(self.roster) - self.alive)
            return self._fail(f"agents {missing} never appeared" if missing else
                              f"no announcement from agents {sorted(self.missing)} within {self.join_timeout:.0f} s "
                              "although their liveliness tokens are up (a token without its agent?)")
        if self.phase is Phase.READY:
            return self._fail("the plant sent no state within the join timeout")
        step = self.ctrl.next_step
        if self.phase is Phase.RESTARTING and self._unsubscribed():
            return self._fail(f"agents {sorted(self._unsubscribed())} never subscribed to its plans")
        return self._fail(f"no step-{step} plan from agents {list(self.ctrl.waiting_for(step))} within "
                          f"{LOCKSTEP_PLAN_TIMEOUT:.0f} s")
