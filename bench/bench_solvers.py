"""Solver choice by measurement: the in-process closed loop of a scenario with each NLP solver.

    .venv/bin/python bench/bench_solvers.py [scenarios/paper.toml] [--repeat 3]

For every solver: per-solve wall time (median, p95 over all solves of all repeats),
iterations, fallbacks, the loop time of the whole run (median over repeats, solver
build excluded) and whether the run met the objectives.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from tubempc.agents.controller import InfeasibleStart, in_process  # noqa: E402
from tubempc.agents.ocp import SOLVERS  # noqa: E402
from tubempc.agents.tube import design  # noqa: E402
from tubempc.plant.recorder import Recorder  # noqa: E402
from tubempc.plant.world import World  # noqa: E402
from tubempc.problem import scenario  # noqa: E402
from tubempc.sim import closed_loop  # noqa: E402


def bench(scn, d, solver: str, repeat: int) -> dict:
    times, iters, loops, fallbacks, errs = [], [], [], 0, []
    for _ in range(repeat):
        try:
            t0 = time.perf_counter()
            ctrls = in_process(scn, d, solver)
            build = time.perf_counter() - t0
        except Exception as exc:  # noqa: BLE001 - a plugin missing from this casadi build
            return {"solver": solver, "error": f"{type(exc).__name__}: {str(exc).splitlines()[0][:120]}"}
        world, rec = World(scn), Recorder(scn, d)
        t0 = time.perf_counter()
        try:
            closed_loop(scn, d, ctrls, world, rec)
        except InfeasibleStart as exc:
            return {"solver": solver, "error": str(exc)}
        loops.append(time.perf_counter() - t0)
        times += [s[5] for s in rec.solves]
        iters += [s[4] for s in rec.solves]
        fallbacks += sum(s[6] for s in rec.solves)
        errs.append(max(np.linalg.norm(world.x[a.id] - a.x_des) for a in scn.agents))
    times.sort()
    return {"solver": solver, "solves": len(times), "solve_median_ms": 1e3 * statistics.median(times),
            "solve_p95_ms": 1e3 * times[int(0.95 * (len(times) - 1))], "solve_max_ms": 1e3 * times[-1],
            "iterations_median": statistics.median(iters), "fallbacks": fallbacks,
            "loop_median_s": statistics.median(loops), "build_s": build, "worst_final_error": max(errs)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenario", nargs="?", default=str(ROOT / "scenarios" / "paper.toml"))
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--solvers", default=",".join(SOLVERS))
    args = ap.parse_args()
    scn = scenario.load(args.scenario)
    d = design(scn)
    for s in args.solvers.split(","):
        print(json.dumps(bench(scn, d, s, args.repeat)), flush=True)


if __name__ == "__main__":
    main()
