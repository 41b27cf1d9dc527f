"""`tubempc plant`: the plant's protocol session on a Zenoh session; transport and the wall clock only."""
from __future__ import annotations

import collections
import gc
import logging
import secrets
import threading
import time

import zenoh

from tubempc.problem.tube import Design
from tubempc.protocol.actions import Log, Observe
from tubempc.protocol.net import STOP, Shell, Stopped
from tubempc.problem.scenario import Scenario
from tubempc.protocol.rules import JOIN_TIMEOUT
from tubempc.plant.session import PlantSession

log = logging.getLogger("tubempc.plant")
DEFERRABLE = (Log, Observe)  # actions of a callback that wait for the loop's next pass


class PlantFailure(RuntimeError):
    pass


class PlantProcess:
    def __init__(self, scn: Scenario, design: Design, run: str, session: zenoh.Session, clock: str = "lockstep",
                 observer=None, join_timeout: float = JOIN_TIMEOUT):
        self.session = PlantSession(scn, design, run, clock, join_timeout, run_id=1 + secrets.randbits(62))
        self.shell = Shell(session, log, observer)
        self.world, self.rec = self.session.world, self.session.rec
        self.lock = threading.Lock()  # the session, between the loop and the commands' handler
        self.taken: list[list] = []  # actions of commands taken on the callback thread, for the loop to carry out
        # realtime commands as they came, (key, payload, when): taken together once as many processes' keys
        # have been heard from as in the last tick, else at the tick's deadline; one warm pass over them
        # instead of a cold callback each (bounded: a flood is taken one by one as it comes)
        self.pending: collections.deque = collections.deque()
        self.max_pending = 4 * len(scn.ids) + 16
        self.expect, self.came, self._tick = 1, set(), -1  # keys heard from per tick: the last tick's, this one's
        self.later: collections.deque = collections.deque()  # plans kept for the loop's next pass (key, data, when)

    def run(self, progress=None, out_dir=None) -> float:
        """Run to the end; returns the loop's wall time (start of tick 0 to the last record).
        With out_dir, the CSV files are written as the run goes: a block per sampling period, halfway
        through it (away from the solves at the instants); what was recorded is at most delta old on disk.
        The commands are taken where they arrive (`_on_commands`, on the subscription's callback thread); the loop wakes
        when a tick has all of them, at its deadline, or for anything else."""
        ps, shell = self.session, self.shell
        flushed, rate = 0, ps.scn.feedback_rate
        gc.freeze()  # the start-up's objects out of the collector (as the agents' hosts do)
        with self.lock:
            acts = ps.start(time.monotonic())
        shell.perform(acts, self._replies)
        shell.inbox.on_urgent, shell.inbox.on_lazy = self._on_commands, self._on_plan
        while shell.finished is None:
            with self.lock:
                dl = ps.next_deadline()
            ev = shell.inbox.get(max(dl - time.monotonic(), 0.0) if dl is not None else 0.5)
            while ev is not None:
                kind, key, value = ev
                if kind == "error":
                    raise value
                with self.lock:
                    self._drain()
                    self._take(self.later)  # the plans kept, in the order they came
                    now = time.monotonic()
                    acts = [] if kind == "wake" else ps.receive_message(key, value, now) if kind == "msg" \
                        else ps.receive_liveliness(key, value, now)
                    taken, self.taken = self.taken, []
                for a in taken + [acts]:
                    shell.perform(a)
                ev = shell.inbox.get(None)
            with self.lock:
                self._drain()
                acts = ps.advance(time.monotonic())
                if self.world.tick != self._tick:  # a new tick, whose states are not sent yet
                    # decays by one a tick: a tick in which some were late does not make the next one's batches small
                    self._tick, self.expect, self.came = self.world.tick, max(len(self.came), self.expect - 1, 1), set()
                taken, self.taken = self.taken, []
            for a in taken + [acts]:
                shell.perform(a)
            if self.later:
                with self.lock:  # plans no tick's commands took in time (or the drain has begun); checked under the
                    # lock: the commands' callback takes them too
                    taken = []
                    if self.later and (not ps.plans_can_wait() or time.monotonic() - self.later[0][2] > self.world.h):
                        self._take(self.later)
                        taken, self.taken = self.taken, []
                for a in taken:
                    shell.perform(a)
            if out_dir is not None and self.started and self.rec._files is None:
                self.rec.stream(out_dir)  # only once the run is this plant's: a refused one writes nothing
            due = self.world.tick - (self.world.tick - rate // 2) % rate  # the last halfway tick reached
            if due > flushed:
                flushed = due
                self.rec.flush()  # the recorder is the loop's alone
            if progress:
                progress.update(self.world.tick)
            if STOP.is_set() and ps.phase == "running" and not ps.ids <= ps.alive:
                raise Stopped("interrupted")  # stopped together with its agents (Ctrl-C): not their failure
        if shell.finished.status != "completed":
            raise PlantFailure(shell.finished.reason)
        return ps.loop_time

    def _drain(self) -> bool:
        """The commands kept since the last pass into the session, in order, each at the time it came (with
        `lock` held); their actions wait in `taken`. True if one of them must not wait for the loop."""
        return self._take(self.pending)

    def _take(self, kept: collections.deque) -> bool:
        urgent = False
        while kept:
            key, data, at = kept.popleft()
            acts = self.session.receive_message(key, data, at)
            if acts:
                self.taken.append(acts)
                urgent = urgent or any(type(a) not in DEFERRABLE for a in acts)
        return urgent

    def _on_plan(self, key: str, data: bytes) -> None:
        """On the plans subscription's callback thread: kept while nothing waits on it
        (`PlantSession.plans_can_wait`: a realtime run past tick 0), so that a burst of plans after a sampling
        instant does not wake the loop once each, and taken when the next tick has all its commands (the agents
        are idle then), else after the loop's next states went out; queued as before otherwise (or when too many
        wait)."""
        now = time.monotonic()
        with self.lock:
            if len(self.later) < self.max_pending and self.session.plans_can_wait():
                self.later.append((key, data, now))
                return
        self.shell.inbox.put(("msg", key, data))

    def _on_commands(self, key: str, data: bytes) -> None:
        """On the commands subscription's callback thread: a process's Commands. In realtime past tick 0
        (`PlantSession.needs_commands_at_once`), kept until as many processes have sent as in the last tick,
        then taken together; else taken into the tick here. The loop is woken only when it must run before the tick's
        deadline (`PlantSession.wants_loop`) or for an action other than a log or an observation; those wait
        for its next pass, at most a tick away."""
        now = time.monotonic()
        with self.lock:
            kept = len(self.pending) < self.max_pending and not self.session.needs_commands_at_once()
            if kept:
                self.pending.append((key, data, now))
                if len(self.came) < self.max_pending:
                    self.came.add(key)
                if len(self.came) < self.expect:
                    return
            wake = self._drain()  # this one among them when kept
            if kept:  # the tick has its commands: the agents are done with it, the plans kept are taken now
                wake = self._take(self.later) or wake
            else:
                acts = self.session.receive_message(key, data, now)
                if acts:
                    self.taken.append(acts)
                    wake = wake or any(type(a) not in DEFERRABLE for a in acts)
            wake = wake or self.session.wants_loop()
        if wake:
            self.shell.inbox.put(("wake", key, None))

    def _replies(self, replies) -> list:
        with self.lock:
            return self.session.receive_replies(replies, time.monotonic())

    @property
    def started(self) -> bool:
        return self.session.started

    @property
    def first_solve_at(self):
        return self.session.first_solve_at

    def abort(self, reason: str) -> None:
        try:
            if self.lock.acquire(timeout=1.0):
                try:
                    acts = self.session.abort(reason)
                finally:
                    self.lock.release()
                self.shell.perform(acts)
        except Exception:  # noqa: BLE001 - best effort on the way out
            pass

    def close(self) -> None:
        self.shell.close()
