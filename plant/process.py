"""`tubempc plant`: the plant's protocol session on a Zenoh session; transport and the wall clock only."""
from __future__ import annotations

import logging
import secrets
import time

import zenoh

from tubempc.problem.tube import Design
from tubempc.protocol.net import STOP, Shell, Stopped
from tubempc.problem.scenario import Scenario
from tubempc.protocol.rules import JOIN_TIMEOUT
from tubempc.plant.session import PlantSession

log = logging.getLogger("tubempc.plant")


class PlantFailure(RuntimeError):
    pass


class PlantProcess:
    def __init__(self, scn: Scenario, design: Design, run: str, session: zenoh.Session, clock: str = "lockstep",
                 observer=None, join_timeout: float = JOIN_TIMEOUT):
        self.session = PlantSession(scn, design, run, clock, join_timeout, run_id=1 + secrets.randbits(62))
        self.shell = Shell(session, log, observer)
        self.world, self.rec = self.session.world, self.session.rec

    def run(self, progress=None, out_dir=None) -> float:
        """Run to the end; returns the loop's wall time (start of tick 0 to the last record).
        With out_dir, the CSV files are written as the run goes: a block per sampling period, halfway
        through it (away from the solves at the instants); what was recorded is at most delta old on disk."""
        ps, shell = self.session, self.shell
        flushed, rate = 0, ps.scn.feedback_rate
        shell.perform(ps.start(time.monotonic()), lambda replies: ps.receive_replies(replies, time.monotonic()))
        while shell.finished is None:
            dl = ps.next_deadline()
            ev = shell.inbox.get(max(dl - time.monotonic(), 0.0) if dl is not None else 0.5)
            while ev is not None:
                kind, key, value = ev
                now = time.monotonic()
                shell.perform(ps.receive_message(key, value, now) if kind == "msg"
                              else ps.receive_liveliness(key, value, now))
                ev = shell.inbox.get(None)
            shell.perform(ps.advance(time.monotonic()))
            if out_dir is not None and self.started and self.rec._files is None:
                self.rec.stream(out_dir)  # only once the run is this plant's: a refused one writes nothing
            due = self.world.tick - (self.world.tick - rate // 2) % rate  # the last halfway tick reached
            if due > flushed:
                flushed = due
                self.rec.flush()
            if progress:
                progress.update(self.world.tick)
            if STOP.is_set() and ps.phase == "running" and not ps.ids <= ps.alive:
                raise Stopped("interrupted")  # stopped together with its agents (Ctrl-C): not their failure
        if shell.finished.status != "completed":
            raise PlantFailure(shell.finished.reason)
        return ps.loop_time

    @property
    def started(self) -> bool:
        return self.session.started

    @property
    def first_solve_at(self):
        return self.session.first_solve_at

    def abort(self, reason: str) -> None:
        try:
            self.shell.perform(self.session.abort(reason))
        except Exception:  # noqa: BLE001 - best effort on the way out
            pass

    def close(self) -> None:
        self.shell.close()
