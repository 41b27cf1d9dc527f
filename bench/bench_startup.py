"""Whole-process start-up of `tubempc sim`, this tree against another installation, alternating.

    .venv/bin/python bench/bench_startup.py [--before OTHER/.venv/bin/tubempc] [--rounds 10] [SCENARIO]
    .venv/bin/python bench/bench_startup.py --solvers sqpmethod,sqpmethod-auto [--rounds 10] [SCENARIO]

Each round runs, for --rerun off and --rerun save: the other installation (if given), this one,
and this one with an empty disk cache (TUBEMPC_CACHE pointing to a fresh directory: the first run
of a scenario). Prints the median, min and max wall time of each.
--solvers A,B: instead, each round runs this installation with an empty disk cache once per solver (`--solver`),
the order alternating from round to round: the first run of a scenario with one solver against another.
"""
from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def once(exe: str, scenario: str, mode: str, env: dict | None = None, extra: tuple = ()) -> float:
    out = tempfile.mkdtemp(prefix="tubempc-startup-")
    t0 = time.perf_counter()
    subprocess.run([exe, "sim", scenario, "--out", out, "--rerun", mode, *extra], check=True, capture_output=True,
                   env={**os.environ, **(env or {})})
    dt = time.perf_counter() - t0
    shutil.rmtree(out, ignore_errors=True)
    return dt


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenario", nargs="?", default=str(ROOT / "scenarios" / "paper.toml"))
    ap.add_argument("--before", help="another installation's tubempc executable")
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--modes", default="off,save", help="--rerun modes to measure")
    ap.add_argument("--solvers", help="comma-separated solvers, each run with an empty cache, alternating")
    args = ap.parse_args()
    here = str(Path(sys.executable).with_name("tubempc"))
    times: dict[str, list[float]] = {}
    for r in range(args.rounds if args.solvers else 0):
        order = args.solvers.split(",")
        for solver in order if r % 2 == 0 else order[::-1]:
            for mode in args.modes.split(","):
                cold = tempfile.mkdtemp(prefix="tubempc-cache-")
                times.setdefault(f"{solver}, cold cache, rerun={mode}", []).append(
                    once(here, args.scenario, mode, {"TUBEMPC_CACHE": cold}, ("--solver", solver)))
                shutil.rmtree(cold, ignore_errors=True)
    for _ in range(0 if args.solvers else args.rounds):
        for mode in args.modes.split(","):
            if args.before:
                times.setdefault(f"before rerun={mode}", []).append(once(args.before, args.scenario, mode))
            times.setdefault(f"after rerun={mode}", []).append(once(here, args.scenario, mode))
            cold = tempfile.mkdtemp(prefix="tubempc-cache-")
            times.setdefault(f"after, cold cache, rerun={mode}", []).append(
                once(here, args.scenario, mode, {"TUBEMPC_CACHE": cold}))
            shutil.rmtree(cold, ignore_errors=True)
    for k, v in times.items():
        print(f"{k:34s} median {statistics.median(v):.2f} s  min {min(v):.2f}  max {max(v):.2f}  (n = {len(v)})")


if __name__ == "__main__":
    main()
