"""Paths and the CLI runner shared by the tests."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"
CERTIFIED = ROOT / "scenarios" / "paper-certified.toml"
EXE = [sys.executable, "-m", "tubempc.cli"]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def run_cli(*args: str, env: dict | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    """`tubempc ARGS` in a fresh process, from the repository root."""
    return subprocess.run([*EXE, *map(str, args)], cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                          env={**ENV, **(env or {})})
