"""`tubempc run`: the plant and one OS process per agent on this machine, as Zenoh peers on loopback.

Every process listens on its own free port and connects to the ones started before it
(explicit endpoints, multicast scouting off, one link per pair): no router and no configuration.
With `--secure DIR` the same mesh runs on tls/ endpoints, each process with its own config from DIR.
A child that fails stops the run, and the failing process is named.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

from tubempc.protocol.net import free_ports
from tubempc.protocol.rules import die_with_parent


class LaunchFailure(RuntimeError):
    pass


class Interrupted(KeyboardInterrupt):
    """SIGINT, SIGTERM or SIGHUP reached the launcher; every child was stopped (exit code 128 + signum)."""

    def __init__(self, signum: int = signal.SIGINT):
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class _Signals:
    """While a run lasts, SIGTERM and SIGHUP do what SIGINT does: raise once (the children are then stopped
    in `finally`); a second signal during the stop is ignored, so that the stop itself is never cut short."""

    def __enter__(self):
        self.fired = False
        self.old = {s: signal.getsignal(s) for s in STOP_SIGNALS}
        for s in STOP_SIGNALS:
            signal.signal(s, self._handler)
        return self

    def _handler(self, signum, frame):
        if not self.fired:
            self.fired = True
            raise Interrupted(signum)

    def __exit__(self, *exc):
        for s, h in self.old.items():
            signal.signal(s, h)
        return False


def groups(ids, per_process: int) -> list[list[int]]:
    """The agents of each agent process: consecutive runs of `per_process` ids."""
    ids = list(ids)
    return [ids[k:k + per_process] for k in range(0, len(ids), per_process)]


PROCESSES_PER_CORE = 2  # each agent process costs a fixed floor per tick (Zenoh's wake-ups, BENCHMARKS.md)


def auto_per_process(n_agents: int, cores: int | None) -> int:
    """`--agents-per-process auto`: about two agent processes per core, the agents split evenly among them."""
    processes = max(1, min(n_agents, PROCESSES_PER_CORE * (cores or 1)))
    return -(-n_agents // processes)


def commands(scenario_path: str, ids, out, clock: str, rerun: str, run: str, solver: str | None,
             verbose: bool = False, per_process: int = 1, secure: str | None = None,
             solve_in: str = "worker", rt_priority: int | None = None) -> dict[str, list[str]]:
    """The command line of every process, keyed by a readable name; `per_process` agents share one."""
    gs = groups(ids, per_process)
    ports = free_ports(len(gs) + 1)
    eps = [f"{'tls' if secure else 'tcp'}/127.0.0.1:{p}" for p in ports]
    exe = [sys.executable, "-m", "tubempc.cli"]

    def net(k: int) -> list[str]:
        # a full mesh with one link per pair: each process connects to those before it
        out_args = ["--run", run, "--listen", eps[k]]
        for ep in eps[:k]:
            out_args += ["--connect", ep]
        return out_args + (["--secure", str(secure)] if secure else []) + (["-v"] if verbose else []) + (
            ["--rt-priority", str(rt_priority)] if rt_priority is not None else [])
    cmds = {"plant": exe + ["plant", "--scenario", scenario_path, "--out", str(out), "--clock", clock,
                            "--rerun", rerun, "--quiet"] + net(0)}
    for k, g in enumerate(gs, start=1):
        name = f"agent {g[0]}" if len(g) == 1 else f"agents {g[0]}-{g[-1]}"
        cmds[name] = exe + ["agent", "--scenario", scenario_path, "--id", ",".join(map(str, g))] + net(k) + (
            ["--solver", solver] if solver else []) + (["--solve-in", solve_in] if solve_in != "worker" else [])
    return cmds


def stop_all(procs: dict[str, subprocess.Popen], grace: float = 5.0) -> None:
    """SIGTERM (each child closes its Zenoh session and exits), then SIGKILL after `grace` s."""
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + grace
    for name, p in procs.items():
        try:
            p.wait(timeout=max(deadline - time.monotonic(), 0.1))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
            print(f"tubempc run: {name} did not stop within {grace:.0f} s and was killed", file=sys.stderr)


BLAME_MARGIN = 1.0  # s: an agent that exited this long before a failing plant is blamed; closer, it followed the plant


def _watch(procs: dict[str, subprocess.Popen], t0: float, timeout: float | None) -> None:
    """Until the plant ends.  A failing plant is blamed on the first agent process that exited well before it
    (else the plant, whose own line names the cause); an agent's exit is reported once the plant outlived it."""
    exited: dict[str, float] = {}  # agent processes that exited with an error -> when
    reported: set[str] = set()
    while True:
        now = time.monotonic()
        codes = {name: p.poll() for name, p in procs.items()}
        for name in [n for n, c in codes.items() if c not in (None, 0) and n != "plant" and n not in exited]:
            exited[name] = now
        if codes["plant"] not in (None, 0):  # the plant decides whether a lost agent ends the run
            early = [n for n, t in sorted(exited.items(), key=lambda e: e[1]) if t < now - BLAME_MARGIN]
            who = (early or ["plant"])[0]
            raise LaunchFailure(f"{who} exited with code {codes[who]}; the run was stopped")
        for name in [n for n, t in exited.items() if n not in reported and t < now - 0.5]:
            reported.add(name)
            print(f"tubempc run: {name} exited with code {codes[name]}; the plant goes on without it",
                  file=sys.stderr)
        if codes["plant"] == 0 and all(c is not None for c in codes.values()):
            return
        if timeout is not None and now - t0 > timeout:
            raise LaunchFailure(f"the run did not finish within {timeout:.0f} s")
        time.sleep(0.05)


def launch(scenario_path: str, scn, out, *, clock: str = "lockstep", rerun: str = "auto", solver: str | None = None,
           run: str | None = None, verbose: bool = False, timeout: float | None = None,
           per_process: int = 1, secure: str | None = None, solve_in: str = "worker",
           rt_priority: int | None = None, pythonpath: list[str] = (), out_lock: int | None = None) -> dict:
    """Every process of the run, watched until the plant ends; stopped however the launcher ends.
    `pythonpath`: folders the children need besides the project's (the modules of a scenario's models);
    out_lock: the fd of the caller's lock of `out` (tubempc.cli), handed to the plant."""
    run = run or f"run-{uuid.uuid4().hex[:12]}"
    out = Path(out)
    (out / "summary.json").unlink(missing_ok=True)
    cmds = commands(scenario_path, scn.ids, out, clock, rerun, run, solver, verbose, per_process, secure, solve_in,
                    rt_priority)
    env = dict(os.environ)
    env.setdefault("PYTHONUNBUFFERED", "1")
    root = str(Path(__file__).resolve().parent.parent)
    env["PYTHONPATH"] = os.pathsep.join([root, *pythonpath]) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    pass_fds: tuple[int, ...] = ()
    if out_lock is not None:
        env["TUBEMPC_OUT_LOCK_FD"], pass_fds = str(out_lock), (out_lock,)
    procs: dict[str, subprocess.Popen] = {}
    t0 = time.monotonic()
    with _Signals():
        try:
            for name, cmd in cmds.items():
                procs[name] = subprocess.Popen(cmd, env=env, start_new_session=True, preexec_fn=die_with_parent,
                                               pass_fds=pass_fds)
            _watch(procs, t0, timeout)
        finally:
            stop_all(procs)
    try:
        return json.loads((out / "summary.json").read_text())
    except (OSError, ValueError) as exc:
        raise LaunchFailure(f"the plant finished but wrote no readable {out / 'summary.json'}: {exc}") from None
