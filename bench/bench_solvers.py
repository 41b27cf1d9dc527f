"""Solver choice by measurement: the in-process closed loop of a scenario with each NLP solver.

    .venv/bin/python bench/bench_solvers.py [SCENARIO ...] [--generated K] [--repeat 3] [--solvers a,b]
        [--qp-max-iter N,M]

For every solver, over all scenarios and repeats (the solvers run in turn on each scenario):
per-solve wall time (median, p95, max; all rungs of the ladder included), iterations, how
often IPOPT rescued the fast solver, fallbacks, infeasible starts, the loop time (median,
solver build excluded) and the final errors.
--qp-max-iter N,M: each solver once per qrqp max_iter (0: the project's own, nw + ng per OCP; casadi's default
is 1000), side by side, as solver@N.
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
from tubempc.agents.ocp import COMPILED, SOLVERS  # noqa: E402
from tubempc.problem.tube import design  # noqa: E402
from tubempc.plant.recorder import Recorder  # noqa: E402
from tubempc.plant.world import World  # noqa: E402
from tubempc.problem import scenario  # noqa: E402
from tubempc.sim import closed_loop  # noqa: E402


def _qp_max_iter(n: int):
    """ocp.cached_nlpsol with qrqp's max_iter forced to n (0: as the OCP sets it)."""
    from tubempc.agents import ocp
    real = ocp.cached_nlpsol.__wrapped__ if hasattr(ocp.cached_nlpsol, "__wrapped__") else ocp.cached_nlpsol

    def forced(name, plugin, nlp, opts, key=None):
        if n and opts.get("qpsol") == "qrqp":
            opts = {**opts, "qpsol_options": {**opts["qpsol_options"], "max_iter": n}}
            key = None
        return real(name, plugin, nlp, opts, key)
    forced.__wrapped__ = real
    ocp.cached_nlpsol = forced


def one_run(scn, d, solver: str) -> dict:
    """One closed loop of `scn` with `solver` (NAME@N: qrqp's max_iter N): its solves, final errors and loop time."""
    solver, _, cap = solver.partition("@")
    if cap and int(cap) and solver in COMPILED:  # its library would be cached under the OCP's own key
        return {"error": f"--qp-max-iter with the compiled '{solver}'"}
    _qp_max_iter(int(cap or 0))
    try:
        t0 = time.perf_counter()
        ctrls = in_process(scn, d, solver)
        build = time.perf_counter() - t0
    except Exception as exc:  # noqa: BLE001 - a plugin missing from this casadi build
        return {"error": f"{type(exc).__name__}: {str(exc).splitlines()[0][:120]}"}
    world, rec = World(scn), Recorder(scn, d)
    t0 = time.perf_counter()
    try:
        closed_loop(scn, d, ctrls, world, rec)
    except InfeasibleStart as exc:
        return {"infeasible": str(exc), "build": build}
    return {"loop": time.perf_counter() - t0, "build": build, "solves": rec.solves,
            "err": max(np.linalg.norm(world.x[a.id] - a.x_des) for a in scn.agents)}


def summary(solver: str, runs: list[dict]) -> dict:
    errors = [r["error"] for r in runs if "error" in r]
    if errors:
        return {"solver": solver, "error": errors[0]}
    ok = [r for r in runs if "solves" in r]
    solves = [s for r in ok for s in r["solves"]]
    times = sorted(s[5] for s in solves)
    return {"solver": solver, "runs": len(runs), "solves": len(times),
            "solve_median_ms": 1e3 * statistics.median(times), "solve_p95_ms": 1e3 * times[int(0.95 * (len(times) - 1))],
            "solve_max_ms": 1e3 * times[-1], "iterations_median": statistics.median(s[4] for s in solves),
            "rescued_by_ipopt": sum(1 for s in solves if s[7] == "ipopt-rescue"),
            "fallbacks": sum(s[6] for s in solves),
            "infeasible_starts": sum(1 for r in runs if "infeasible" in r),
            "loop_median_s": statistics.median(r["loop"] for r in ok), "build_median_s": statistics.median(
                r["build"] for r in runs), "worst_final_error": max(r["err"] for r in ok),
            "median_final_error": statistics.median(r["err"] for r in ok)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenarios", nargs="*", default=[str(ROOT / "scenarios" / "paper.toml")])
    ap.add_argument("--generated", type=int, default=0, help="also K generated scenarios (seeds 0..K-1)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--solvers", default=",".join(SOLVERS))
    ap.add_argument("--qp-max-iter", default="", help="comma-separated qrqp max_iter values (0: the project's)")
    args = ap.parse_args()
    cases = []
    for path in args.scenarios:
        scn = scenario.load(path)
        cases.append((scn, design(scn)))
    from tubempc.generate import GenerateError, generate
    for seed in range(args.generated):
        try:
            _, scn, d = generate(seed, 2 + seed % 3, None, "cycle" if seed % 2 else "random")
        except GenerateError:
            continue
        cases.append((scn, d))
    solvers = args.solvers.split(",")
    if args.qp_max_iter:
        solvers = [f"{s}@{n}" for s in solvers for n in args.qp_max_iter.split(",")]
    runs = {s: [] for s in solvers}
    for rep in range(args.repeat + 1):  # the first round, untimed, fills the caches (a compiled solver's first
        for scn, d in cases:            # build waits for its compiler)
            for s in solvers:  # side by side: every solver on the same scenario in turn
                r = one_run(scn, d, s)
                if rep:
                    runs[s].append(r)
    for s in solvers:
        print(json.dumps(summary(s, runs[s])), flush=True)


if __name__ == "__main__":
    main()
