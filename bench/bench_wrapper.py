"""The Python around the compiled solve: per plan, the wall time of AgentController.make_plan (prepare
the job, NominalOCP.solve, adopt the plan) minus the time inside the solver call itself.

    .venv/bin/python bench/bench_wrapper.py [--scenario scenarios/paper.toml] [--solver sqpmethod-c] [--repeat 3]

In-process closed loops (tubempc sim's loop), the libraries from the cache (run `tubempc build` first).
Prints the median and p95 over every plan of every agent, of the wrapper and of the solver call.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tubempc import sim  # noqa: E402
from tubempc.agents.controller import in_process  # noqa: E402
from tubempc.plant.recorder import Recorder  # noqa: E402
from tubempc.plant.world import World  # noqa: E402
from tubempc.problem import scenario  # noqa: E402
from tubempc.problem.tube import design  # noqa: E402


def one_run(scn, d, solver: str) -> tuple[list[float], list[float]]:
    ctrls = in_process(scn, d, solver)
    wrap, inside = [], []
    for c in ctrls.values():
        def timed(step, x0=None, _c=c, _make=c.make_plan):
            t0 = time.perf_counter()
            out = _make(step, x0)
            total = time.perf_counter() - t0
            s = _c._sol
            wrap.append(total - s.solve_time_s)
            inside.append(s.solve_time_s)
            return out
        c.make_plan = timed
    sim.closed_loop(scn, d, ctrls, World(scn), Recorder(scn, d))
    return wrap, inside


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "paper.toml"))
    ap.add_argument("--solver", default="sqpmethod-c")
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    scn = scenario.load(a.scenario)
    d = design(scn)
    wrap, inside = [], []
    for _ in range(a.repeat):
        w, i = one_run(scn, d, a.solver)
        wrap += w
        inside += i
    for name, v in (("python around the solve", wrap), ("solver call", inside)):
        v = np.array(v) * 1e6
        print(f"{name:24s} median {statistics.median(v):8.1f} us   p95 {np.percentile(v, 95):8.1f} us   ({len(v)} plans)")


if __name__ == "__main__":
    main()
