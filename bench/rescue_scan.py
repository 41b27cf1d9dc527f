"""Which generated scenarios need the solver ladder: `sim` of each seed, and the solves whose plan came from
the IPOPT rescue, the Appendix B candidate, or an infeasible start.

    .venv/bin/python bench/rescue_scan.py [FIRST LAST] [--agents 4] [--family paper_family] [--graph cycle]

Seeds FIRST..LAST-1 (default 0..60), 0.5 s each (t = 0 and four steps), the default solver uncompiled
(TUBEMPC_COMPILE=off: the same iterates as compiled). Prints one line per seed that needed anything.
"""
from __future__ import annotations

import argparse
import csv
import os
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("TUBEMPC_COMPILE", "off")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tubempc import sim  # noqa: E402
from tubempc.generate import generate  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("first", nargs="?", type=int, default=0)
    ap.add_argument("last", nargs="?", type=int, default=60)
    ap.add_argument("--agents", type=int, default=4)
    ap.add_argument("--family", default="paper_family")
    ap.add_argument("--graph", default="cycle")
    args = ap.parse_args()
    for seed in range(args.first, args.last):
        _, scn, d = generate(seed, args.agents, args.family, args.graph, duration=0.5)
        with tempfile.TemporaryDirectory() as out:
            try:
                sim.run(scn, d, Path(out))
            except Exception as exc:  # noqa: BLE001 - an infeasible start is a finding here
                print(f"seed {seed}: {str(exc).splitlines()[0][:120]}", flush=True)
                continue
            rows = list(csv.DictReader(open(Path(out) / "solves.csv")))
        odd = [f"agent {r['agent']} step {r['step']}: {r['solver']}" for r in rows
               if r["solver"] in ("ipopt-rescue", "candidate") or r["fallback"] == "1"]
        if odd:
            print(f"seed {seed}: " + "; ".join(odd[:4]) + (" ..." if len(odd) > 4 else ""), flush=True)


if __name__ == "__main__":
    main()
