"""Paths and the CLI runner shared by the tests."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "scenarios" / "paper.toml"
CERTIFIED = ROOT / "scenarios" / "paper-certified.toml"
EXE = [sys.executable, "-m", "tubempc.cli"]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def run_cli(*args: str, env: dict | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    """`tubempc ARGS` in a fresh process, from the repository root."""
    return subprocess.run([*EXE, *map(str, args)], cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                          env={**ENV, **(env or {})})


def run_main(*args: str) -> tuple[int, str, str]:
    """`tubempc ARGS` in this process (cli.main): (exit code, stdout, stderr)."""
    import contextlib
    import io
    from tubempc.cli import main
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main([str(a) for a in args])
        except SystemExit as exc:  # argparse
            code = exc.code
    return code, out.getvalue(), err.getvalue()


def start(cmd: list, err: Path, env: dict | None = None, **kw) -> subprocess.Popen:
    """`cmd` (argv) from the repository root with the tests' environment, stdout discarded unless `kw` says
    otherwise, stderr into the file `err` (stderr_of reads it): never a pipe read only at the end, which blocks a
    child that fills it (64 KiB)."""
    kw.setdefault("stdout", subprocess.DEVNULL)
    with open(err, "w") as fh:
        p = subprocess.Popen([*map(str, cmd)], cwd=ROOT, env=env or ENV, stderr=fh, text=True, **kw)
    p.err_path = err
    return p


def stderr_of(p: subprocess.Popen) -> str:
    """What a process of start() wrote to stderr so far (or, for one with a pipe, all of it: it must have exited)."""
    if getattr(p, "err_path", None):
        return Path(p.err_path).read_text(errors="replace")
    return p.stderr.read() if p.stderr else ""


def wait_all(procs: list[subprocess.Popen], timeout: float = 120) -> None:
    """Wait for every process; each must exit 0 (its stderr is the failure message)."""
    import time
    deadline = time.monotonic() + timeout
    for p in procs:
        p.wait(timeout=max(deadline - time.monotonic(), 1))
        assert p.returncode == 0, f"{named(p.args)} exited {p.returncode}: {stderr_of(p)}"


def named(cmd) -> str:
    """A command line as the failure messages name it: `tubempc ARGS` for the CLI (what follows EXE), else all."""
    cmd = [str(c) for c in cmd]
    return "tubempc " + " ".join(cmd[cmd.index(EXE[-1]) + 1:]) if EXE[-1] in cmd else " ".join(cmd)


def reap(procs: list[subprocess.Popen]) -> None:
    """Leave no process behind: kill what still runs, close the pipes."""
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.wait()
        for stream in (p.stdout, p.stderr):
            if stream:
                stream.close()
