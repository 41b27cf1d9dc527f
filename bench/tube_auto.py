"""Figures of docs/tube.md (issue 21): each scenario at its own rho, k_under (1, 1) against rho = k_under = "auto".

    .venv/bin/python bench/tube_auto.py [--duration S] [--generated SEEDS] scenarios/paper.toml ...

Per variant: max z_tilde, max k z_tilde, max z_s, certified; then `sim` with the scenario's own disturbance:
the largest final error, the cost sum_i int e'Qe + (u - u_ss)'R(u - u_ss) dt, and the largest
max ||x - x_bar|| / z_tilde and / z_s. A variant whose design is refused, or whose t=0 problem is infeasible,
says so.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import sys
import tempfile
from pathlib import Path

import numpy as np

from tubempc import sim
from tubempc.problem.scenario import load
from tubempc.problem.tube import DesignError, design


def cost(out: Path, scn, d) -> float:
    rows = list(csv.reader(open(out / "trajectory.csv")))[1:]
    n, m = scn.agents[0].n, scn.agents[0].m
    h = scn.delta / scn.feedback_rate
    total = 0.0
    for a in scn.agents:
        r = np.array([[float(v) for v in row[2:]] for row in rows if int(row[1]) == a.id])
        e, u = r[:-1, :n] - a.x_des, r[:-1, 2 * n + m:2 * n + 2 * m] - d.agents[a.id].u_ss
        total += h * float(np.einsum("ti,ij,tj->", e, a.Q, e) + np.einsum("ti,ij,tj->", u, a.R, u))
    return total


def row(name: str, scn, duration: float | None) -> str:
    try:
        d = design(scn)
    except DesignError as exc:
        return f"| {name} | refused: {exc} |"
    ag = d.agents.values()
    head = (f"| {name} | {max(a.z_tilde for a in ag):.4g} | {max(a.k * a.z_tilde for a in ag):.4g} | "
            f"{max(a.z_sampled for a in ag):.4g} | {'yes' if d.certified else 'NO'} |")
    if duration is not None:
        scn = dataclasses.replace(scn, duration=duration)
    with tempfile.TemporaryDirectory() as out:
        try:
            s = sim.run(scn, d, out)
        except Exception as exc:  # noqa: BLE001 - e.g. an infeasible t=0 problem, reported in the table
            return head + f" {type(exc).__name__}: {str(exc)[:80]} |"
        A = s["agents"].values()
        return head + (f" {max(a['final_error'] for a in A):.3g} | {cost(Path(out), scn, d):.4g} | "
                       f"{max(a['tube_ratio'] for a in A):.3f} | {max(a['tube_ratio_sampled'] for a in A):.3f} |")


def auto(scn):
    return dataclasses.replace(scn, agents=[dataclasses.replace(a, rho="auto", k_under="auto") for a in scn.agents])


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("scenarios", nargs="*")
    p.add_argument("--duration", type=float, default=None)
    p.add_argument("--generated", type=int, nargs="*", default=[], help="seeds of 4-agent generated scenarios")
    args = p.parse_args()
    print("| scenario | max z_tilde | max k z_tilde | max z_s | certified | max final error | cost | "
          "max dev / z_tilde | max dev / z_s |")
    print("|---|---|---|---|---|---|---|---|---|")
    cases = [(Path(s).stem, load(s)) for s in args.scenarios]
    if args.generated:
        from tubempc.generate import generate
        cases += [(f"generated-s{seed}", generate(seed, 4)[1]) for seed in args.generated]
    for name, scn in cases:
        for label, variant in (("fixed", scn), ("auto", auto(scn))):
            print(row(f"{name} ({label})", variant, args.duration), flush=True)
    sys.stdout.flush()


if __name__ == "__main__":
    main()
