"""The sampled tube under the worst-case disturbance (docs/tube.md), for scenarios too large for the tests.

    .venv/bin/python bench/tube_worst_case.py [--duration S] scenarios/chain12.toml scenarios/grid30.toml ...

Each agent's disturbance becomes `worst_case` at the design's w (||w|| at the bound along x - x_bar; the design
is unchanged), `sim` runs, and per scenario it prints the largest max ||x - x_bar|| / z_s and / z_tilde; it exits 1
if any agent leaves its sampled tube z_s.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time

from tubempc import sim
from tubempc.problem.disturbances import Disturbance
from tubempc.problem.scenario import load
from tubempc.problem.tube import design


def worst_case(scn, d, duration: float):
    agents = [dataclasses.replace(a, disturbance=Disturbance("worst_case", a.n, {"bound": d.agents[a.id].used["w"]}))
              for a in scn.agents]
    return dataclasses.replace(scn, agents=agents, duration=min(duration, scn.duration))


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("scenarios", nargs="+")
    p.add_argument("--duration", type=float, default=3.0)
    args = p.parse_args()
    bad = 0
    for path in args.scenarios:
        t0 = time.perf_counter()
        scn = load(path)
        d = design(scn)
        with tempfile.TemporaryDirectory() as out:
            s = sim.run(worst_case(scn, d, args.duration), d, out)
        A = s["agents"]
        worst = max(A.values(), key=lambda a: a["tube_ratio_sampled"])
        over = [i for i, a in A.items() if a["max_tube_deviation"] > d.agents[int(i)].z_sampled]
        bad += bool(over)
        print(f"{path}: {len(A)} agents, {args.duration:g} s, status {s['run']['status']}; max dev / z_s = "
              f"{worst['tube_ratio_sampled']:.3f}, / z_tilde = {max(a['tube_ratio'] for a in A.values()):.3f}; "
              f"z_s = {worst['tube_radius_sampled']:.4g}, z_tilde = {worst['tube_radius']:.4g}; "
              + (f"OUT OF z_s: agents {over}" if over else "inside z_s") + f" ({time.perf_counter() - t0:.0f} s)",
              flush=True)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
