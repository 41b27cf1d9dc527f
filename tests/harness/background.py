"""Work a test needs that is independent of every other test (CPU-bound: solves, gcc), started at collection on
the idle CPU time of the tests in front (SCHED_IDLE: it runs only when no other process wants the core, so it
does not slow them); the test that needs it raises it to normal priority and waits for it.

A test asks for a Job with `@pytest.mark.background(job)`; tests/conftest.py starts each job once, after the
collection, and runs the tests that wait on one last in the session (their job has had the whole suite's idle
time). Every process of a job writes its stderr to a file beside its results, read on failure.
"""
from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path
from typing import Callable

import psutil

from harness.cli import ENV, ROOT, named


def _policy(pid: int, policy: int) -> None:
    """Every thread of the process `pid` and of its descendants on `policy` (a process asks for SCHED_IDLE for
    itself only; a Linux thread has a policy of its own, inherited by what it starts)."""
    try:
        procs = [psutil.Process(pid)]
        procs += procs[0].children(recursive=True)
    except psutil.NoSuchProcess:
        return
    for p in procs:
        try:
            tids = [t.id for t in p.threads()]
        except psutil.NoSuchProcess:
            continue
        for tid in tids:
            try:
                os.sched_setscheduler(tid, policy, os.sched_param(0))
            except (ProcessLookupError, PermissionError):
                pass  # gone; or (unprivileged, RLIMIT_NICE) not allowed back from SCHED_IDLE: it only runs slower


class Job:
    """`commands(folder)` lists the commands (argv) of the job; each is started with the tests' environment
    (plus `env`) from the repository root (or from the job's folder, `in_folder`), its stdout into
    folder/<k>.stdout and its stderr into folder/<k>.stderr."""

    def __init__(self, name: str, commands: Callable[[Path], list[list[str]]], env: dict | None = None,
                 in_folder: bool = False):
        self.name, self.commands, self.env, self.in_folder = name, commands, env or {}, in_folder
        self.folder: Path | None = None
        self.procs: list[subprocess.Popen] = []

    def start(self, under: Path, idle: bool = True) -> None:
        if self.folder is not None:
            return
        self.folder = under / self.name
        self.folder.mkdir(parents=True)
        for k, cmd in enumerate(self.commands(self.folder)):
            with open(self.folder / f"{k}.stdout", "w") as out, open(self.folder / f"{k}.stderr", "w") as err:
                p = subprocess.Popen(cmd, cwd=self.folder if self.in_folder else ROOT, env={**ENV, **self.env},
                                     stdout=out, stderr=err, start_new_session=True)
            if idle:
                _policy(p.pid, os.SCHED_IDLE)  # before it starts a thread or a child of its own, as a rule
            self.procs.append(p)

    def wait(self, under: Path, timeout: float) -> Path:
        """The job's folder once every process has exited 0 (started here if the collection did not)."""
        self.start(under, idle=False)
        for p in self.procs:
            _policy(p.pid, os.SCHED_OTHER)  # the test waits on it: it runs at the priority of the tests again
        deadline = time.monotonic() + timeout
        for k, p in enumerate(self.procs):
            try:
                p.wait(timeout=max(deadline - time.monotonic(), 1))
            except subprocess.TimeoutExpired:
                self.kill()
            assert p.returncode == 0, \
                f"{self.name}: {named(p.args)} exited {p.returncode}: {(self.folder / f'{k}.stderr').read_text()[-3000:]}"
        return self.folder

    def kill(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                os.killpg(p.pid, 9)
                p.wait()


def _compiled_paper(folder: Path) -> list[list[str]]:
    from harness.cli import EXE, PAPER
    short = folder / "short.toml"  # 2 s of the paper scenario (the libraries do not depend on the duration)
    short.write_text(PAPER.read_text().replace("duration = 10.0", "duration = 2.0"))
    return [EXE + ["sim", str(short), "--out", str(folder / "vm"), "--rerun", "off"]] + \
        [EXE + ["build", str(short), "--id", str(i), "--solver", "sqpmethod-c"] for i in (1, 2, 3)]


# the paper scenario's compiled libraries (sqpmethod-c) in the session's cache, one `tubempc build` per agent (gcc
# is most of it), and sqpmethod's sim of short.toml in vm/: for test_closed_loop's and test_compile's tests of
# the compiled solver, who would each compile them otherwise
COMPILED_PAPER = Job("compiled-paper", _compiled_paper)
