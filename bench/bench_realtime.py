"""Realtime runs as separate processes: missed commands, candidates, solves recorded, latency, tube.

    .venv/bin/python bench/bench_realtime.py SCENARIO [--runs 10] [--agents-per-process K] [--solve-in worker,inline]

With several placements (`--solve-in worker,inline`) the runs alternate between them, so that both see the same
machine.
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
    ap.add_argument("--solve-in", default="worker", help="comma-separated placements of the solves: worker, inline")
    ap.add_argument("--feedback-rate", type=int, default=None, help="override the scenario's feedback_rate")
    args = ap.parse_args()
    placements = args.solve_in.split(",")
    print(f"{args.scenario}, realtime, {args.runs} runs, {args.agents_per_process} agent(s) per process, "
          f"load average before: {os.getloadavg()[0]:.2f}")
    from tubempc.problem.scenario import load
    scn = load(args.scenario)
    rate = args.feedback_rate or scn.feedback_rate
    commands = len(scn.ids) * (scn.steps * rate + 1)
    print(f"commands per run {commands}, solves per run {len(scn.ids) * (scn.steps + 1)}")
    print("run  solves in  missed  candidates  solves  latency p50  p99      max |x-xbar|/z~  tube violated")
    for k in range(args.runs * len(placements)):
        where = placements[k % len(placements)]
        with tempfile.TemporaryDirectory() as out:
            path = args.scenario
            if args.feedback_rate:
                text = Path(args.scenario).read_text()
                path = str(Path(out) / Path(args.scenario).name)
                Path(path).write_text(text.replace(f"feedback_rate = {scn.feedback_rate}",
                                                   f"feedback_rate = {args.feedback_rate}"))
            r = subprocess.run([sys.executable, "-m", "tubempc.cli", "run", path, "--out", out, "--rerun",
                                "off", "--clock", "realtime", "--agents-per-process", str(args.agents_per_process),
                                "--solve-in", where], cwd=ROOT, capture_output=True, text=True)
            if r.returncode != 0:
                print(f"{k:>3}  {where:>9}  failed: {r.stderr.strip().splitlines()[-1]}")
                continue
            s = json.loads((Path(out) / "summary.json").read_text())
            run, ags = s["run"], s["agents"]
            solves = sum(1 for _ in open(Path(out) / "solves.csv")) - 1
            ratio = max(a["max_tube_deviation"] / a["tube_radius"] for a in ags.values())
            print(f"{k:>3}  {where:>9}  {run['missed_commands']:>6}  {run['candidates']:>10}  {solves:>6}  "
                  f"{1e3 * run['latency_p50_s']:>8.2f} ms {1e3 * run['latency_p99_s']:>6.2f} ms"
                  f"  {ratio:>14.3f}  {sum(a['tube_violated'] for a in ags.values())}")


if __name__ == "__main__":
    main()
