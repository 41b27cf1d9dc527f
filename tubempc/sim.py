"""`tubempc sim`: the closed loop in one process, a thin shell around the controllers and the world.

Algorithm 1 in one pass per tick: agents act in the scenario's priority order and
each new plan is delivered to every other controller before the next one acts.
"""
from __future__ import annotations

import sys
import time
from dataclasses import replace

from tubempc.agents.controller import AgentController, in_process
from tubempc.problem.tube import Design
from tubempc.plant.recorder import Recorder
from tubempc.plant.world import World
from tubempc.problem.scenario import Scenario
from tubempc.protocol.codec import encode
from tubempc.protocol.messages import Plan


class Progress:
    """A percentage line on a terminal, for runs longer than a second."""

    def __init__(self, total: int, label: str, stream=sys.stderr):
        self.total, self.label, self.stream = total, label, stream
        self.t0 = time.perf_counter()
        self.shown = -1
        self.tty = hasattr(stream, "isatty") and stream.isatty()

    def update(self, done: int) -> None:
        if not self.tty or time.perf_counter() - self.t0 < 1.0:
            return
        pct = int(100 * done / max(self.total, 1))
        if pct != self.shown:
            self.shown = pct
            self.stream.write(f"\r{self.label} {pct:3d}%")
            self.stream.flush()

    def close(self) -> None:
        if self.shown >= 0:
            self.stream.write("\n")


def closed_loop(scn: Scenario, design: Design, controllers: dict[int, AgentController], world: World,
                recorder: Recorder, observer=None, progress: Progress | None = None) -> None:
    order = sorted(controllers, key=scn.rank.__getitem__)
    readers = {i: [j for j in order if controllers[j].reads(i)] for i in order}  # who uses i's plans
    while True:
        tick, t = world.tick, world.t
        outputs = {}
        for i in order:
            out = controllers[i].on_tick(tick, world.x[i])
            outputs[i] = out
            if out.plan is not None:
                msg = controllers[i].outgoing(out.plan, out.solve)  # the plan, or a notice (triggered exchange)
                for j in readers[i]:
                    controllers[j].receive(msg)
                recorder.solve(i, out.solve)
                sent = send_size(msg, out.solve)
                recorder.sent(i, *sent)
                if observer:
                    observer.plan(controllers[i].as_sent(msg), out.solve)
        w = {i: world.disturbance(i) for i in order}
        recorder.record(tick, t, world.x, outputs, w)
        if observer:
            observer.tick(tick, t, world.x, outputs)
        if progress:
            progress.update(tick)
        if world.done:
            break
        world.step({i: outputs[i].u for i in order}, {i: outputs[i].x_bar for i in order})


def send_size(msg, solve) -> tuple[str, int]:
    """("plan" | "notice", bytes) of a message as an agent process publishes it (run_id 0)."""
    if isinstance(msg, Plan):
        return "plan", len(encode(replace(msg, solve=solve)))
    return "notice", len(encode(msg))


def run(scn: Scenario, design: Design, out_dir, observer=None, solver: str | None = None) -> dict:
    controllers = in_process(scn, design, solver)
    world = World(scn)
    rec = Recorder(scn, design)
    progress = Progress(world.ticks, "sim")
    t0 = time.perf_counter()
    closed_loop(scn, design, controllers, world, rec, observer, progress)
    loop = time.perf_counter() - t0
    progress.close()
    return rec.write(out_dir, {"wall_time_s": loop, "mode": "sim"})
