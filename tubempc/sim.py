"""`tubempc sim`: the closed loop in one process, a thin shell around the controllers and the world.

Algorithm 1 in one pass per tick: agents act in the scenario's priority order and
each new plan is delivered to every other controller before the next one acts.
The feedback of every agent, eq. (15), is one batched evaluation per tick (`Feedback`, the same bits as
each controller's), written into the world's inputs and the recorder's row without per-agent objects.
"""
from __future__ import annotations

import math
import time
from dataclasses import replace
from operator import attrgetter

import msgpack

from tubempc.agents.controller import AgentController, Feedback, Output, in_process
from tubempc.problem.tube import Design
from tubempc.plant.recorder import Recorder
from tubempc.plant.world import World
from tubempc.problem.scenario import Scenario
from tubempc.protocol.codec import encode
from tubempc.protocol.messages import Plan, SolveInfo
from tubempc.status import Status, sim_fields


def closed_loop(scn: Scenario, design: Design, controllers: dict[int, AgentController], world: World,
                recorder: Recorder, observer=None, progress: Status | None = None) -> None:
    order = sorted(controllers, key=scn.rank.__getitem__)
    readers = {i: [controllers[j] for j in order if controllers[j].reads(i)] for i in order}  # who uses i's plans
    ids, rate = world.ids, scn.feedback_rate
    feedback = Feedback([controllers[i] for i in ids])  # stacked in the world's order: world.X's
    slices = [world.state_slice(i) for i in ids]  # m = n: the inputs' slices too
    sizes = SendSize()
    while True:
        tick, t = world.tick, world.t
        step, sub = divmod(tick, rate)
        if sub == 0:
            x = world.x
            for i in order:  # AgentController.on_tick's plan, if it is due
                c = controllers[i]
                if c.has_plan(step):
                    continue
                plan, solve = c.make_plan(step, x[i])
                msg = c.outgoing(plan, solve)  # the plan, or a notice (triggered exchange)
                if type(msg) is Plan:
                    for r in readers[i]:
                        r.receive_plan(msg)
                else:
                    for r in readers[i]:
                        r.receive(msg)
                recorder.solve(i, solve)
                recorder.sent(i, *sizes(msg, solve))
                if observer:
                    observer.plan(c.as_sent(msg), solve)
        X = world.X
        u, x_bar, u_bar = feedback(tick, X)
        recorder.record_arrays(tick, t, X, x_bar, u_bar, u, world.W)
        if observer:
            observer.tick(tick, t, world.x, {i: Output(tick, u[s].copy(), x_bar[s].copy(), u_bar[s].copy())
                                             for i, s in zip(ids, slices)})
        if progress:
            progress.update(tick)
        if world.done:
            break
        if world.steers:
            world.step({i: u[s] for i, s in zip(ids, slices)}, {i: x_bar[s] for i, s in zip(ids, slices)})
        else:
            world.U[:] = u  # every agent's command, in the world's order
            world.step_held()


def send_size(msg, solve) -> tuple[str, int]:
    """("plan" | "notice", bytes) of a message as an agent process publishes it (run_id 0)."""
    if isinstance(msg, Plan):
        return "plan", len(encode(replace(msg, solve=solve)))
    return "notice", len(encode(msg))


_PACK = msgpack.Packer(use_bin_type=True, use_single_float=False).pack
_SOLVE_VALUES = attrgetter(*(name for name, _ in SolveInfo.SCHEMA))


class SendSize:
    """`send_size` without encoding every message: a message's msgpack encoding is a map, whose length is the
    sum of its keys' and values' lengths, and an array's entry has the same length at the same shape.  So per
    agent and kind (and shapes), the first message is encoded (and validated) whole, and a later one's length is
    that one's with its scalar values (step, t, the solve record's, ...) packed anew: the same number.  A plan with a
    non-finite value, or a value msgpack does not pack as `encode` would, goes through `send_size`."""

    def __init__(self):
        self._base: dict[tuple, tuple[int, attrgetter]] = {}

    @staticmethod
    def _values(values: attrgetter, msg, solve) -> int:
        """The packed length of the message's scalar values and its solve record's, as one array (whose header
        and the maps' keys are the same for the same fields: in the base)."""
        return len(_PACK((values(msg), _SOLVE_VALUES(solve))))

    def __call__(self, msg, solve) -> tuple[str, int]:
        plan = type(msg) is Plan
        if plan:
            x, u = msg.x_bar, msg.u_bar
            # an accepted solve's plan is finite (its violation is NaN otherwise: ocp.violation); a candidate's
            # is checked, and with a non-finite value goes to encode, which names it (an overflow: counted there)
            if solve.fallback and not math.isfinite(float(x.sum()) + float(u.sum())):
                return send_size(msg, solve)
            key = (Plan, msg.agent_id, x.shape, u.shape)
        else:
            key = (type(msg), msg.agent_id)
            solve = msg.solve
        base = self._base.get(key)
        if base is None:
            kind, full = send_size(msg, solve)
            cls = type(msg)
            values = attrgetter(*(name for name, _ in cls.SCHEMA if name not in cls._ARRAYS and name != "solve"))
            try:
                self._base[key] = (full - self._values(values, msg, solve), values)
            except (TypeError, ValueError, OverflowError, AttributeError):  # e.g. a NumPy integer: stays with send_size
                pass
            return kind, full
        try:
            return ("plan" if plan else "notice"), base[0] + self._values(base[1], msg, solve)
        except (TypeError, ValueError, OverflowError, AttributeError):  # e.g. a NumPy integer: encode names it
            return send_size(msg, solve)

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
