"""The in-memory bus that stands in for the network when the sessions are driven directly, without Zenoh.

The bus delivers what a session publishes to every session subscribed to the key, liveliness tokens to every watcher
(with history), and answers queries from the served announcements; the plant and the agents on it are real
PlantSession and AgentSession objects, with real controllers and solvers."""
from __future__ import annotations

from collections import deque
from dataclasses import replace

from tubempc import sim
from tubempc.agents.controller import AgentController, in_process
from tubempc.agents import tick
from tubempc.agents.session import LIVE, AgentSession, Phase, commands_message, quick_commands
from tubempc.plant.recorder import Recorder
from tubempc.plant.session import PlantSession
from tubempc.plant.world import World
from tubempc.protocol.actions import (Answer, Finish, Log, Observe, Publish, Query, Serve, Subscribe, Token,
                                      Unsubscribe, Watch)
from tubempc.protocol.codec import encode
from tubempc.protocol.messages import Command, Commands

RUN = "t"
RID = 1  # PlantSession's default run id


def match(expr: str, key: str) -> bool:
    a, b = expr.split("/"), key.split("/")
    return len(a) == len(b) and all(x == "*" or x == y for x, y in zip(a, b))


def check_phase(s: AgentSession) -> None:
    """The named phase says what the controller holds: no plan of its own exactly while ready or restarting."""
    if s.ctrl is not None and (s.phase is Phase.READY or s.phase in LIVE):
        assert (s.phase is not Phase.RUNNING) == (s.ctrl.plan is None), (s.id, s.phase, s.ctrl.plan)


class Peer:
    def __init__(self, name, session):
        self.name, self.s = name, session
        self.subs, self.watches = set(), set()
        self.inbox: deque = deque()
        self.finished: Finish | None = None
        self.logs: list[str] = []
        self.observed: list = []
        self.templates: dict = {}  # its last Commands, as an agent process keeps them (AgentHost.templates)
        self.tick = tick.make() if isinstance(session, AgentSession) else None  # its C tick (AgentHost.tick)


class Bus:
    def __init__(self):
        self.peers: list[Peer] = []
        self.tokens: dict[str, Peer] = {}
        self.served: dict[str, bytes] = {}
        self.now = 0.0
        self.drop = lambda peer, key: False  # a partition: drop this delivery
        self.held: list = []  # (job, solution, when it is delivered): slow solves under way

    def add(self, name, session) -> Peer:
        p = Peer(name, session)
        self.peers.append(p)
        self.perform(p, session.start(self.now))
        return p

    def remove(self, p: Peer) -> None:
        self.peers.remove(p)
        for k in [k for k, o in self.tokens.items() if o is p]:
            del self.tokens[k]
            for q in self.peers:
                if any(match(w, k) for w in q.watches):
                    q.inbox.append(("live", k, False))

    def perform(self, p: Peer, actions) -> None:
        for a in actions:
            match a:
                case Subscribe():
                    p.subs.add(a.key)
                case Unsubscribe():
                    p.subs.discard(a.key)
                case Watch():
                    p.watches.add(a.key)
                    p.inbox.extend(("live", k, True) for k in self.tokens if match(a.key, k))
                case Token():
                    self.tokens[a.key] = p
                    for q in self.peers:
                        if any(match(w, a.key) for w in q.watches):
                            q.inbox.append(("live", a.key, True))
                case Serve():
                    self.served[a.key] = a.data
                case Query():
                    pool = {k: b"" for k in self.tokens} if a.liveliness else self.served
                    replies = [(k, d) for k, d in pool.items() if match(a.selector, k)]
                    self.perform(p, p.s.receive_replies(replies, self.now))
                case Publish():
                    for q in self.peers:
                        if any(match(s, a.key) for s in q.subs) and not self.drop(q, a.key):
                            q.inbox.append(("msg", a.key, a.data))
                case Answer():
                    self.perform(p, commands_message([a], [a.command.agent_id], p.templates))
                case Finish():
                    p.finished = p.finished or a
                case Log():
                    p.logs.append(a.text)
                case Observe():
                    p.observed.append(a)
                case _:
                    raise TypeError(f"unknown action {a!r}")

    @staticmethod
    def solve_delay(agent_id, step) -> float:
        return 0.0

    def inject(self, key: str, data: bytes) -> None:
        self.perform(Peer("intruder", None), [Publish(key, data)])

    def step(self) -> bool:
        """Deliver everything, then let every session act once; False if nothing happened."""
        moved = False
        for p in list(self.peers):
            while p.inbox and p.finished is None:
                kind, key, value = p.inbox.popleft()
                moved = True
                if kind == "msg" and isinstance(p.s, AgentSession) and key == p.s._key_states:
                    quick = quick_commands([p.s], [p.s.id], value, p.templates, p.tick)  # as agents/process.py
                    if quick is not None:
                        self.perform(p, [quick[0]])
                        continue
                f = p.s.receive_message if kind == "msg" else p.s.receive_liveliness
                self.perform(p, f(key, value, self.now))
            if p.finished is not None:
                continue
            if isinstance(p.s, AgentSession):
                acts = p.s.respond(self.now) + p.s.advance(self.now)
                for job, sol, due in [h for h in self.held if h[0].agent_id == p.s.id and h[2] <= self.now]:
                    self.held.remove((job, sol, due))
                    acts += p.s.finish_work(job, sol, self.now) + p.s.respond(self.now)
                if p.s.can_work():
                    delay = self.solve_delay(p.s.id, p.s.ctrl.next_step)
                    if delay:  # a slow solve: its solution arrives `delay` s later, the feedback goes on
                        job = p.s.begin_work(self.now)
                        self.held.append((job, p.s.ctrl.ocp.solve_job(job), self.now + delay))
                    else:
                        acts += p.s.work(self.now) + p.s.respond(self.now)
            else:
                acts = p.s.advance(self.now)
            moved = moved or bool(acts)
            self.perform(p, acts)
            if isinstance(p.s, AgentSession):
                check_phase(p.s)
        return moved

    def run(self, plant: Peer, dt: float = 0.001, limit: float = 300.0, each=None) -> None:
        while plant.finished is None and self.now < limit:
            if each:
                each(self)
            if not self.step():
                self.now += dt
        for _ in range(3):  # the agents hear the end
            self.step()


def cmds(*commands: Command) -> bytes:
    return encode(Commands.pack(commands))


def short(scn, steps=5, **kw):
    """`scn` cut to `steps` sampling periods (and any other field replaced)."""
    return replace(scn, duration=steps * scn.delta, **kw)


def agent(scn, des, i, run=RUN):
    """Agent i's session, with its controller (and the factory of the controller it restarts with)."""
    d = des.agents[i]
    ctrl = AgentController(scn, d, {j: des.agents[j].z_tilde for j in d.neighbours})
    return AgentSession(scn, d, ctrl, run, lambda z, rank: AgentController(scn, d, z, None, rank))


def on_bus(s, des, **plant_kw):
    """A bus with the plant and every agent of `s` on it."""
    bus = Bus()
    plant = bus.add("plant", PlantSession(s, des, RUN, **plant_kw))
    return bus, plant, {i: bus.add(i, agent(s, des, i)) for i in s.ids}


def sim_rows(scn, des) -> Recorder:
    """The in-process closed loop of `tubempc sim`, recorded: the reference of every lockstep run on the bus."""
    rec = Recorder(scn, des)
    sim.closed_loop(scn, des, in_process(scn, des), World(scn), rec)
    return rec
