"""`tubempc sim`: the closed loop in one process, a thin shell around the controllers and the world.

Algorithm 1 in one pass per tick: agents act in the scenario's priority order and
each new plan is delivered to every other controller before the next one acts.
"""
from __future__ import annotations

import time
from dataclasses import replace

from tubempc.agents.controller import AgentController, in_process
from tubempc.problem.tube import Design
from tubempc.plant.recorder import Recorder
from tubempc.plant.world import World
from tubempc.problem.scenario import Scenario
from tubempc.protocol.codec import encode
from tubempc.protocol.messages import Plan
from tubempc.status import Status, sim_fields


def closed_loop(scn: Scenario, design: Design, controllers: dict[int, AgentController], world: World,
                recorder: Recorder, observer=None, progress: Status | None = None) -> None:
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
        recorder.record(tick, t, world.X, outputs, world.W)
        if observer:
            observer.tick(tick, t, world.x, outputs)
        if progress:
            progress.update(tick)
        if world.done:
            break
        world.step({i: outputs[i].u for i in order}, {i: outputs[i].x_bar for i in order} if world.steers else None)


def send_size(msg, solve) -> tuple[str, int]:
    """("plan" | "notice", bytes) of a message as an agent process publishes it (run_id 0)."""
    if isinstance(msg, Plan):
        return "plan", len(encode(replace(msg, solve=solve)))
    return "notice", len(encode(msg))


def run(scn: Scenario, design: Design, out_dir, observer=None, solver: str | None = None) -> dict:
    controllers = in_process(scn, design, solver)
    world = World(scn)
    rec = Recorder(scn, design)
    progress = Status(world.ticks, "sim", sim_fields(world, rec))
    t0 = time.perf_counter()
    try:
        closed_loop(scn, design, controllers, world, rec, observer, progress)
        loop = time.perf_counter() - t0
    finally:
        progress.close()
    return rec.write(out_dir, {"wall_time_s": loop, "mode": "sim"})
