"""The cache warmed before a realtime bench: `tubempc build SCENARIO` with the tree's own python.

A realtime run started on a cold cache starts one background compiler per distinct OCP (docs/solver.md); a run
shorter than a compile leaves no library, so every run of a bench would share the machine with those compilers
and measure them. Measured on chain12, one process per agent, cold against warm: 928–1187 against 2–17 missed
commands, 65–89 against 0 agents dropped (BENCHMARKS.md, "A cold cache").
"""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path


def build(scenario: str, repo: Path, python: Path | None = None, solver: str | None = None) -> None:
    """Every library the scenario's agents need, compiled into the cache (seconds when it is warm); one line."""
    t0 = time.perf_counter()
    cmd = [str(python or sys.executable), "-m", "tubempc.cli", "build", str(Path(scenario).resolve())]
    r = subprocess.run(cmd + (["--solver", solver] if solver else []), cwd=repo, capture_output=True, text=True)
    if r.returncode:
        tail = (r.stderr.strip().splitlines() or ["no message"])[-1]
        raise SystemExit(f"tubempc build {scenario} in {repo} failed: {tail}")
    print(f"cache warmed for {Path(scenario).name} in {repo.name} ({time.perf_counter() - t0:.1f} s)", flush=True)
