"""CPU of one step of a lockstep `tubempc run`, start-up taken out: what the run's own work costs, per role.

    .venv/bin/python bench/bench_step_cpu.py SCENARIO [--agents-per-process K] [--steps 10,100] [--rounds 3]
                                            [--compare DIR]

A lockstep run does the same work whatever the machine's speed, but it also designs, builds and joins before its
first step (grid100 at 25 per process: about 10 s of its 20-30 s of CPU). So each tree runs the scenario twice, at
the two durations of `--steps` (sampling periods), and a step costs (CPU_long - CPU_short) / (steps_long -
steps_short). CPU is every process of the run, exactly (the launcher's RUSAGE_CHILDREN, which holds the plant, the
agent processes and their solver processes); the split by role (plant, agent processes, solver processes) is from
/proc polled every 0.1 s, so it misses a process's last tenth of a second.
--compare DIR: DIR's checkout (with its own .venv) measured in the same rounds, alternating with this one; the
ratio of the two in each round is what compares (these machines change speed by 2x from one hour to the next,
and within a round both see about the same machine).
"""
from __future__ import annotations

import argparse
import collections
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _role(cmdline: list[str], parent: list[str]) -> str:
    text = " ".join(cmdline)
    if "tubempc.agents.codegen" in text:
        return "compiler"
    if "cli plant" in text:
        return "plant"
    if "cli agent" in text:
        return "solver" if "cli agent" in " ".join(parent) else "agent"
    return "launcher"


def run_once(python: Path, repo: Path, scenario: Path, per_process: int) -> tuple[float, dict[str, float]]:
    """(CPU s of the whole run, CPU s by role) of one lockstep run."""
    import psutil
    with tempfile.TemporaryDirectory() as out:
        cmd = [str(python), "-m", "tubempc.cli", "run", str(scenario), "--out", out, "--rerun", "off",
               "--agents-per-process", str(per_process)]
        before = os.times()
        p = subprocess.Popen(cmd, cwd=repo, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        last: dict[int, tuple[str, float]] = {}
        root = psutil.Process(p.pid)
        while p.poll() is None:
            try:
                kids = root.children(recursive=True)
            except psutil.Error:
                kids = []
            for c in kids:
                try:
                    t = c.cpu_times()
                    role = last[c.pid][0] if c.pid in last else _role(c.cmdline(), psutil.Process(c.ppid()).cmdline())
                    last[c.pid] = (role, t.user + t.system)
                except psutil.Error:
                    continue
            time.sleep(0.1)
        err = p.stderr.read()
        after = os.times()
        if p.returncode:
            tail = (err.strip().splitlines() or ["no message"])[-1]
            raise SystemExit(f"{' '.join(cmd)} failed: {tail}")
    total = (after.children_user - before.children_user) + (after.children_system - before.children_system)
    roles: dict[str, float] = collections.defaultdict(float)
    for role, cpu in last.values():
        roles[role] += cpu
    if roles.get("compiler"):
        raise SystemExit("a background compiler ran during the run: warm the cache first (tubempc build)")
    return total, dict(roles)


def with_steps(scenario: Path, steps: int, where: Path) -> Path:
    """The scenario with duration = steps * delta (a copy in `where`; its path is not part of the cache key)."""
    text = scenario.read_text()
    delta = float(re.search(r"^delta\s*=\s*([0-9.eE+-]+)", text, re.M).group(1))
    out = where / f"{scenario.stem}-{steps}.toml"
    out.write_text(re.sub(r"^duration\s*=.*$", f"duration = {steps * delta!r}", text, count=1, flags=re.M))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenario", type=Path)
    ap.add_argument("--agents-per-process", type=int, default=1)
    ap.add_argument("--steps", default="10,100", help="the two durations, in sampling periods")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--compare", type=Path, default=None, metavar="DIR")
    args = ap.parse_args()
    short, long = sorted(int(s) for s in args.steps.split(","))
    trees = [("this", ROOT, Path(sys.executable))]
    if args.compare:
        d = args.compare.resolve()
        trees.append((d.name, d, d / ".venv" / "bin" / "python"))
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from warm import build
    with tempfile.TemporaryDirectory() as tmp:
        files = {n: with_steps(args.scenario.resolve(), n, Path(tmp)) for n in (short, long)}
        for name, repo, python in trees:
            for f in files.values():
                build(str(f), repo, python)
        print(f"{args.scenario}: lockstep, {args.agents_per_process} agent(s) per process, {short} and {long} "
              f"steps, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}")
        print("round  tree      CPU short s  CPU long s  ms per step  (plant / agent processes / solvers)")
        per: dict[str, list[float]] = collections.defaultdict(list)
        for r in range(args.rounds):
            for name, repo, python in trees if r % 2 == 0 else trees[::-1]:  # each tree first in every other round
                (ts, rs), (tl, rl) = (run_once(python, repo, files[n], args.agents_per_process) for n in (short, long))
                ms = 1e3 * (tl - ts) / (long - short)
                per[name].append(ms)
                split = " / ".join(f"{1e3 * (rl.get(k, 0) - rs.get(k, 0)) / (long - short):.1f}"
                                   for k in ("plant", "agent", "solver"))
                print(f"{r:>5}  {name:<8}  {ts:>11.2f}  {tl:>10.2f}  {ms:>11.1f}  ({split})", flush=True)
        for name, _, _ in trees:
            print(f"{name}: median {statistics.median(per[name]):.1f} ms per step")
        if args.compare:
            other = trees[1][0]
            ratios = [a / b for a, b in zip(per["this"], per[other])]
            print(f"this / {other}, per round: " + ", ".join(f"{x:.3f}" for x in ratios)
                  + f"; median {statistics.median(ratios):.3f}")


if __name__ == "__main__":
    main()
