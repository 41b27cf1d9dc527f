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


class LaunchFailure(RuntimeError):
    pass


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


def launch(scenario_path: str, scn, out, *, clock: str = "lockstep", rerun: str = "auto", solver: str | None = None,
           run: str | None = None, verbose: bool = False, timeout: float | None = None,
           per_process: int = 1, secure: str | None = None, solve_in: str = "worker",
           rt_priority: int | None = None, pythonpath: list[str] = ()) -> dict:
    """Run every process to the end; `pythonpath`: folders the children need besides the project's (the
    modules of a scenario's models)."""
    run = run or f"run-{uuid.uuid4().hex[:12]}"
    out = Path(out)
    (out / "summary.json").unlink(missing_ok=True)
    cmds = commands(scenario_path, scn.ids, out, clock, rerun, run, solver, verbose, per_process, secure, solve_in,
                    rt_priority)
    env = dict(os.environ)
    env.setdefault("PYTHONUNBUFFERED", "1")
    root = str(Path(__file__).resolve().parent.parent)
    env["PYTHONPATH"] = os.pathsep.join([root, *pythonpath]) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    procs: dict[str, subprocess.Popen] = {}
    t0 = time.monotonic()
    try:
        for name, cmd in cmds.items():
            procs[name] = subprocess.Popen(cmd, env=env, start_new_session=True)
        reported: set[str] = set()
        while True:
            codes = {name: p.poll() for name, p in procs.items()}
            if codes["plant"] not in (None, 0):  # the plant decides whether a lost agent ends the run
                lost = sorted(n for n, c in codes.items() if c not in (None, 0) and n != "plant")
                raise LaunchFailure(f"{(lost or ['plant'])[0]} exited with code {codes[(lost or ['plant'])[0]]}; "
                                    "the run was stopped")
            for name in sorted(n for n, c in codes.items() if c not in (None, 0) and n not in reported):
                reported.add(name)
                print(f"tubempc run: {name} exited with code {codes[name]}; the plant goes on without it",
                      file=sys.stderr)
            if codes["plant"] == 0 and all(c is not None for c in codes.values()):
                break
            if timeout is not None and time.monotonic() - t0 > timeout:
                raise LaunchFailure(f"the run did not finish within {timeout:.0f} s")
            time.sleep(0.05)
    except KeyboardInterrupt:
        raise LaunchFailure("interrupted; every process was stopped") from None
    finally:
        stop_all(procs)
    try:
        return json.loads((out / "summary.json").read_text())
    except (OSError, ValueError) as exc:
        raise LaunchFailure(f"the plant finished but wrote no readable {out / 'summary.json'}: {exc}") from None
