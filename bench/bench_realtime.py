"""Realtime runs as separate processes: missed commands, candidates, solves, agents dropped for silence, latency.

    .venv/bin/python bench/bench_realtime.py SCENARIO [--runs 10] [--agents-per-process K|auto] [--solve-in worker,inline]
                                             [--feedback-rate N] [--probe] [--rt off,10]

With several placements (`--solve-in worker,inline`) the runs alternate between them, so that both see the same
machine; so do they with several `--rt` values (off: SCHED_OTHER; P: `run --rt-priority P`).  --probe: a
thread of this process sleeps 1 ms at a time during each run and reports how late it woke
(max, and how many wake-ups were more than 10 ms late): a stall there is the machine's, not the run's.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _per_process(v: str) -> str:
    if v != "auto" and not v.isdigit():
        raise argparse.ArgumentTypeError(f"expected a number of agents or auto, got {v!r}")
    return v


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenario")
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--agents-per-process", type=_per_process, default="1",
                    help="K, or auto (`tubempc run` picks it and says which)")
    ap.add_argument("--solve-in", default="worker", help="comma-separated placements of the solves: worker, inline")
    ap.add_argument("--feedback-rate", type=int, default=None, help="override the scenario's feedback_rate")
    ap.add_argument("--probe", action="store_true", help="measure the machine's wake-up lateness during each run")
    ap.add_argument("--rt", default="off", help="comma-separated: off, or a SCHED_FIFO priority for `run "
                    "--rt-priority`; runs alternate between them (and the placements)")
    args = ap.parse_args()
    placements = [(w, rt) for w in args.solve_in.split(",") for rt in args.rt.split(",")]
    print(f"{args.scenario}, realtime, {args.runs} runs, {args.agents_per_process} agent(s) per process, "
          f"load average before: {os.getloadavg()[0]:.2f}")
    from tubempc.problem.scenario import load
    scn = load(args.scenario)
    rate = args.feedback_rate or scn.feedback_rate
    commands = len(scn.ids) * (scn.steps * rate + 1)
    print(f"commands per run {commands}, solves per run {len(scn.ids) * (scn.steps + 1)}")
    from warm import build
    build(args.scenario, ROOT)
    print("run  solves in / rt  missed  candidates  solves  dropped  latency p50  p99      max |x-xbar|/z~  "
          "tube violated"
          + ("  probe max  >10 ms" if args.probe else ""))
    for k in range(args.runs * len(placements)):
        where, rt = placements[k % len(placements)]
        with tempfile.TemporaryDirectory() as out:
            path = args.scenario
            if args.feedback_rate:
                text = Path(args.scenario).read_text()
                path = str(Path(out) / Path(args.scenario).name)
                Path(path).write_text(text.replace(f"feedback_rate = {scn.feedback_rate}",
                                                   f"feedback_rate = {args.feedback_rate}"))
            probe = Probe() if args.probe else None
            r = subprocess.run([sys.executable, "-m", "tubempc.cli", "run", path, "--out", out, "--rerun",
                                "off", "--clock", "realtime", "--agents-per-process", str(args.agents_per_process),
                                "--solve-in", where] + ([] if rt == "off" else ["--rt-priority", rt]),
                               cwd=ROOT, capture_output=True, text=True)
            extra = probe.stop() if probe else ""
            if r.returncode != 0:
                print(f"{k:>3}  {where + ' / ' + rt:>14}  failed: {r.stderr.strip().splitlines()[-1]}")
                continue
            s = json.loads((Path(out) / "summary.json").read_text())
            run, ags = s["run"], s["agents"]
            solves = sum(1 for _ in open(Path(out) / "solves.csv")) - 1
            ratio = max(a["max_tube_deviation"] / a["tube_radius"] for a in ags.values())
            print(f"{k:>3}  {where + ' / ' + rt:>14}  {run['missed_commands']:>6}  {run['candidates']:>10}  "
                  f"{solves:>6}  "
                  f"{run['unreachable']:>7}  "
                  f"{1e3 * run['latency_p50_s']:>8.2f} ms {1e3 * run['latency_p99_s']:>6.2f} ms"
                  f"  {ratio:>14.3f}  {sum(a['tube_violated'] for a in ags.values()):>13}{extra}")


class Probe:
    """Wakes every 1 ms while a run goes on; how late it wakes is the machine's scheduling delay."""

    def __init__(self):
        self.late: list[float] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        prev = time.monotonic()
        while not self._stop.is_set():
            time.sleep(0.001)
            now = time.monotonic()
            self.late.append(now - prev - 0.001)
            prev = now

    def stop(self) -> str:
        self._stop.set()
        self._t.join()
        worst = max(self.late, default=0.0)
        return f"  {1e3 * worst:>6.1f} ms  {sum(x > 0.010 for x in self.late):>6}"


if __name__ == "__main__":
    main()
