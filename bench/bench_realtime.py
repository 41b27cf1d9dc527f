"""Realtime runs as separate processes: missed commands, candidates, solves recorded, latency, tube.

    .venv/bin/python bench/bench_realtime.py SCENARIO [--runs 10] [--agents-per-process K]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenario")
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--agents-per-process", type=int, default=1)
    args = ap.parse_args()
    print(f"{args.scenario}, realtime, {args.runs} runs, {args.agents_per_process} agent(s) per process, "
          f"load average before: {os.getloadavg()[0]:.2f}")
    print("run  missed  ticks  candidates  solves  expected  latency p50  p99      max |x-xbar|/z~  violated")
    for k in range(args.runs):
        with tempfile.TemporaryDirectory() as out:
            r = subprocess.run([sys.executable, "-m", "tubempc.cli", "run", args.scenario, "--out", out, "--rerun",
                                "off", "--clock", "realtime", "--agents-per-process", str(args.agents_per_process)],
                               cwd=ROOT, capture_output=True, text=True)
            if r.returncode != 0:
                print(f"{k:>3}  failed: {r.stderr.strip().splitlines()[-1]}")
                continue
            s = json.loads((Path(out) / "summary.json").read_text())
            run, ags = s["run"], s["agents"]
            n_agents = len(ags)
            solves = sum(1 for _ in open(Path(out) / "solves.csv")) - 1
            ticks = n_agents * (run["steps"] * round(len(open(Path(out) / "trajectory.csv").readlines()) - 1)
                                // max(n_agents * run["steps"], 1))
            ratio = max(a["max_tube_deviation"] / a["tube_radius"] for a in ags.values())
            print(f"{k:>3}  {run['missed_commands']:>6}  {ticks:>5}  {run['candidates']:>10}  {solves:>6}  "
                  f"{n_agents * (run['steps'] + 1):>8}  {1e3 * run['latency_p50_s']:>8.2f} ms {1e3 * run['latency_p99_s']:>6.2f} ms"
                  f"  {ratio:>14.3f}  {sum(a['tube_violated'] for a in ags.values())}")


if __name__ == "__main__":
    main()
