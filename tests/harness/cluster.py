"""Plant and agents as real processes, started by hand with real Zenoh sessions on loopback and ports of their own,
and what the tests read of a run while it goes on."""
from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from tubempc.protocol.net import free_ports

from harness.cli import ENV, EXE, PAPER, ROOT


class Cluster:
    """Plant and agents started by hand as separate commands, each with its own port."""

    def __init__(self, tmp: Path, scenario: Path = PAPER, ids=(1, 2, 3), run: str | None = None, clock="lockstep"):
        self.ids, self.scenario, self.clock = ids, scenario, clock
        self.run = run or f"t{os.getpid()}-{time.monotonic_ns() % 10**9}"
        ports = free_ports(len(ids) + 1)
        self.eps = {name: f"tcp/127.0.0.1:{p}" for name, p in zip(["plant", *ids], ports)}
        self.out, self.logs = tmp / "out", tmp / "logs"
        self.procs: dict = {}  # who -> its process (the last one started under that name)
        self.starts: dict = {}  # who -> how many times it was started, less one
        self.files: dict = {}  # who -> the path of its stdout and stderr files, less the suffix

    def net(self, me) -> list[str]:
        args = ["--run", self.run, "--listen", self.eps[me]]
        for name, ep in self.eps.items():
            if name != me:
                args += ["--connect", ep]
        return args

    def start(self, who) -> None:
        if who == "plant":
            cmd = EXE + ["plant", "--scenario", str(self.scenario), "--out", str(self.out), "--clock", self.clock,
                         "--rerun", "off", "--join-timeout", "60"] + self.net("plant")
        else:
            cmd = EXE + ["agent", "--scenario", str(self.scenario), "--id", str(who), "--join-timeout", "60"] \
                + self.net(who)
        self.spawn(who, cmd)

    def spawn(self, who, cmd: list[str]) -> None:
        """Start `cmd` as process `who` (a session of its own), its stdout and stderr into files under the
        cluster's folder, never pipes: a pipe nobody reads until the end blocks a child that fills it (64 KiB)."""
        self.logs.mkdir(parents=True, exist_ok=True)
        self.starts[who] = self.starts.get(who, -1) + 1  # a restarted process writes files of its own
        base = self.logs / f"{who}.{self.starts[who]}"
        with open(f"{base}.stdout", "w") as out, open(f"{base}.stderr", "w") as err:
            self.procs[who] = subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=out, stderr=err,
                                               start_new_session=True, text=True)
        self.files[who] = base

    def stderr(self, who) -> str:
        """What process `who` (the last one started under that name) wrote to stderr so far."""
        return _read(f"{self.files[who]}.stderr")

    def stdout(self, who) -> str:
        return _read(f"{self.files[who]}.stdout")

    def wait(self, timeout=120) -> dict:
        deadline = time.monotonic() + timeout
        for who, p in self.procs.items():
            try:
                p.wait(timeout=max(deadline - time.monotonic(), 1))
            except subprocess.TimeoutExpired:
                pytest.fail(f"{who} did not finish: {tail(self.stderr(who))}; the others: {self._others(who)}")
            if p.returncode != 0:
                pytest.fail(f"{who} exited {p.returncode}: {tail(self.stderr(who))}; the others: {self._others(who)}")
        return json.loads((self.out / "summary.json").read_text())

    def _others(self, who) -> dict:
        return {w: ("" if q.poll() is not None else "(running) ") + tail(self.stderr(w), 3000)
                for w, q in self.procs.items() if w != who}

    def wait_for(self, who, timeout: float) -> None:
        """Wait for one process to exit; if it does not, fail with its threads' stacks (SIGUSR1: faulthandler,
        set up by every tubempc process) and what it wrote to stderr."""
        p = self.procs[who]
        try:
            p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            p.send_signal(signal.SIGUSR1)
            time.sleep(1.0)
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
            pytest.fail(f"{who} did not exit within {timeout:g} s; its stacks and stderr:\n{tail(self.stderr(who))}")

    def kill_9(self, who) -> None:
        """kill -9 of process `who` (its whole session: an agent and its solver process), waited for; it is no
        longer one of the processes wait() waits for (start(who) again starts a new one)."""
        p = self.procs.pop(who)
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass  # it had exited (and its session with it)
        p.wait()

    def kill(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()


def tail(text: str, n: int = 20000) -> str:
    """The last n characters of a process's output, as a failure message quotes it (the end says what went wrong)."""
    return text if len(text) <= n else f"[{len(text) - n} characters before] " + text[-n:]


def _read(path: str) -> str:
    try:
        with open(path, errors="replace") as fh:
            return fh.read()
    except FileNotFoundError:
        return ""


def rows(out: Path) -> np.ndarray:
    """trajectory.csv as written so far (the last line may be incomplete)."""
    try:
        with open(out / "trajectory.csv") as fh:
            lines = list(csv.reader(fh))[1:]
    except FileNotFoundError:
        return np.zeros((0, 2))
    return np.array([r for r in lines if len(r) == len(lines[0])], dtype=float) if lines else np.zeros((0, 2))


def stalled(s: dict) -> set[int]:
    """Agents the plant dropped for a sampling period of silence (a machine stall under load, say) and that
    had no time left to rejoin: lost at the end of a realtime run for a reason other than the test's."""
    return {e["agent"] for e in s["run"]["dropped"]}


def wait_for_t(out: Path, t: float, timeout: float = 90) -> None:
    """Wait until the run writing into `out` has recorded time t."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        r = rows(out)
        if r.size and r[:, 0].max() >= t:
            return
        time.sleep(0.05)
    pytest.fail(f"the run never reached t = {t}")


def scenario_file(tmp_path: Path, duration: float, extra: str = "") -> Path:
    """The paper scenario lasting `duration` s, with the lines `extra` added to [problem], as tmp_path/s.toml."""
    p = tmp_path / "s.toml"
    p.write_text(PAPER.read_text().replace("duration = 10.0", f"duration = {duration}")
                 .replace("[problem]", "[problem]\n" + extra))
    return p
