"""Collision avoidance on scenarios/crossing.toml: the minimum over time and pairs of ||p_i - p_j|| - (r_i + r_j),
computed from the raw trajectory.csv, with `collision_avoidance` on and off (a copy of the file with it off),
through `tubempc sim` and (with --run) through `tubempc run` (lockstep, real processes).

    .venv/bin/python bench/bench_collision.py [--scenario scenarios/crossing.toml] [--run] [--out out/bench_collision]
"""
from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tubempc.problem import scenario  # noqa: E402


def min_separation(out: Path, scn) -> tuple[float, str, float]:
    """(min gap, its pair, its time) over every recorded tick, from trajectory.csv."""
    rows: dict[int, list] = {}
    with open(out / "trajectory.csv") as fh:
        for r in csv.DictReader(fh):
            rows.setdefault(int(r["agent"]), []).append((float(r["t"]), float(r["x_0"]), float(r["x_1"])))
    radius = {a.id: a.radius for a in scn.agents}
    best = (np.inf, "", 0.0)
    for i in rows:
        for j in rows:
            if i < j:
                a, b = np.array(rows[i]), np.array(rows[j])
                gap = np.hypot(a[:, 1] - b[:, 1], a[:, 2] - b[:, 2]) - radius[i] - radius[j]
                k = int(np.argmin(gap))
                if gap[k] < best[0]:
                    best = (float(gap[k]), f"{i}-{j}", float(a[k, 0]))
    return best


def run(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, text=True)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="scenarios/crossing.toml")
    ap.add_argument("--out", default="out/bench_collision")
    ap.add_argument("--run", action="store_true", help="also tubempc run (lockstep) with the option on")
    args = ap.parse_args()
    out = ROOT / args.out
    out.mkdir(parents=True, exist_ok=True)
    src = (ROOT / args.scenario).read_text()
    off = out / "off.toml"
    off.write_text(src.replace("collision_avoidance = true", "collision_avoidance = false"))
    exe = [sys.executable, "-m", "tubempc.cli"]
    cases = [("sim, off", off, ["sim"]), ("sim, on", ROOT / args.scenario, ["sim"])]
    if args.run:
        cases.append(("run lockstep, on", ROOT / args.scenario, ["run", "--clock", "lockstep"]))
    print(f"{'case':<18} {'min gap':>9} {'pair':>5} {'at t':>6} {'collision':>9} {'wall s':>7}  summary.json")
    for name, path, cmd in cases:
        d = out / name.replace(", ", "-").replace(" ", "-")
        wall = run(exe + [cmd[0], str(path), "--out", str(d), "--rerun", "off", *cmd[1:]])
        scn = scenario.load(path)
        gap, pair, t = min_separation(d, scn)
        s = json.loads((d / "summary.json").read_text())["run"]
        extra = f"min_separation {s['min_separation']:.4f}, collision {s['collision']}" if "collision" in s else "-"
        print(f"{name:<18} {gap:>9.4f} {pair:>5} {t:>6.2f} {str(gap < 0):>9} {wall:>7.2f}  {extra}")


if __name__ == "__main__":
    main()
