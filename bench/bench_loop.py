"""Loop time of the whole paper scenario: in-process `sim` against the multi-process lockstep `run`.

    .venv/bin/python bench/bench_loop.py [--repeat 5] [scenarios/paper.toml]

sim: loop time of closed_loop (solver build excluded). run: the plant's loop time (tick 0 to
the last record) with --rerun off and --rerun save, and the time from launching `tubempc run`
to the first solved step (CLOCK_MONOTONIC is shared by the processes of one machine).
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tubempc.agents.controller import in_process  # noqa: E402
from tubempc.problem.tube import design  # noqa: E402
from tubempc.plant.recorder import Recorder  # noqa: E402
from tubempc.plant.world import World  # noqa: E402
from tubempc.problem import scenario  # noqa: E402
from tubempc.sim import closed_loop  # noqa: E402


def q(xs):
    xs = sorted(xs)
    return {"median": statistics.median(xs), "p95": xs[int(0.95 * (len(xs) - 1))], "n": len(xs)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenario", nargs="?", default=str(ROOT / "scenarios" / "paper.toml"))
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    scn = scenario.load(args.scenario)
    d = design(scn)
    sims = []
    for _ in range(args.repeat):
        ctrls, world, rec = in_process(scn, d), World(scn), Recorder(scn, d)
        t0 = time.perf_counter()
        closed_loop(scn, d, ctrls, world, rec)
        sims.append(time.perf_counter() - t0)
    print(json.dumps({"what": "sim loop [s]", **q(sims)}), flush=True)
    for rerun in ("off", "save"):
        loops, first, ticks = [], [], []
        for _ in range(args.repeat):
            with tempfile.TemporaryDirectory() as out:
                t0 = time.monotonic()
                subprocess.run([sys.executable, "-m", "tubempc.cli", "run", args.scenario, "--out", out,
                                "--rerun", rerun], check=True, cwd=ROOT, capture_output=True)
                r = json.loads((Path(out) / "summary.json").read_text())["run"]
                loops.append(r["wall_time_s"])
                first.append(r["first_solve_monotonic_s"] - t0)
                ticks.append(r["tick_time_median_s"])
        print(json.dumps({"what": f"run lockstep loop [s], rerun {rerun}", **q(loops),
                          "ratio_to_sim": statistics.median(loops) / statistics.median(sims)}), flush=True)
        print(json.dumps({"what": f"launch to first solved step [s], rerun {rerun}", **q(first)}), flush=True)
        print(json.dumps({"what": f"median tick [ms], rerun {rerun}", **q([1e3 * t for t in ticks])}), flush=True)


if __name__ == "__main__":
    main()
