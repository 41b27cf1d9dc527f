"""The Python around the compiled solve, in CPU time (time.thread_time: the machine is shared).

    .venv/bin/python bench/bench_wrapper.py [--scenario scenarios/paper.toml] [--solver sqpmethod-c] [--repeat 3]
        [--before TREE] [--rounds 3]

Per plan of every agent of in-process closed loops (tubempc sim's loop), these figures:
- in process: the CPU of AgentController.make_plan (prepare the job, NominalOCP.solve_job, adopt the plan)
  minus the CPU of the solver call itself (`solver.solve`, its Python included), and minus the CPU of the
  compiled library's call alone (`CompiledSolver._solve_c`: the wrapper's whole Python);
- with the solver process (agents/worker.py, as an agent host runs it): the host's CPU (process_time: the
  main thread and the reader thread) of prepare + SolverWorker.submit + receiving the solution + complete,
  and of prepare + submit alone (thread_time: what AgentHost._submit spends on a job).
The libraries come from the cache (run `tubempc build` first).

--before TREE: the same measurement of another tree, alternating round by round with this one (each round a
child process of each), printed side by side.  TREE is a directory holding a `tubempc` package as the
installed one is laid out (tubempc/ with agents, problem, protocol, plant inside), e.g. made from a commit:
    git archive main | tar -x -C /tmp/src && mkdir -p /tmp/before/tubempc && cd /tmp/before/tubempc &&
    ln -s /tmp/src/tubempc/* . && for d in problem protocol agents plant; do ln -s /tmp/src/$d; done
"""
from __future__ import annotations

import argparse
import json
import os
import queue
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def _timed_solver(ocp, inside: list[float], in_c: list[float]) -> None:
    """ocp's solver, its call's CPU time appended to `inside`, the compiled library's call's to `in_c`."""
    real = ocp.solver

    def time_c() -> None:  # the compiled solver's one ctypes call (tubempc_solve), once it is active
        act = getattr(real, "active", None)
        raw = getattr(act, "_solve_c", None)
        if raw is None or getattr(raw, "timed", False):
            return

        def timed_c():
            t0 = time.thread_time()
            ret = raw()
            in_c.append(time.thread_time() - t0)
            return ret
        timed_c.timed = True
        act._solve_c = timed_c

    class Timed:
        def call(self, args):
            t0 = time.thread_time()
            out = real.call(args)
            inside.append(time.thread_time() - t0)
            return out

        def solve(self, args):  # this tree's one call per solve (an older tree's: call, status, violation)
            time_c()
            t0 = time.thread_time()
            out = real.solve(args)
            inside.append(time.thread_time() - t0)
            return out

        def status(self):
            return real.status()

        def violation(self, args, w, g):
            return real.violation(args, w, g)
    ocp.solver = Timed()


def in_process(scn, d, solver: str) -> list[float]:
    from tubempc import sim
    from tubempc.agents.controller import in_process as controllers
    from tubempc.plant.recorder import Recorder
    from tubempc.plant.world import World
    ctrls = controllers(scn, d, solver)
    wrap, wrap_c = [], []
    for c in ctrls.values():
        inside: list[float] = []
        in_c: list[float] = []
        _timed_solver(c.ocp, inside, in_c)

        def timed(step, x0=None, _make=c.make_plan, _inside=inside, _in_c=in_c):
            n0, c0 = len(_inside), len(_in_c)
            t0 = time.thread_time()
            out = _make(step, x0)
            total = time.thread_time() - t0
            wrap.append(total - sum(_inside[n0:]))
            if len(_in_c) > c0:
                wrap_c.append(total - sum(_in_c[c0:]))
            return out
        c.make_plan = timed
    sim.closed_loop(scn, d, ctrls, World(scn), Recorder(scn, d))
    return wrap, wrap_c


def with_worker(scn, d, solver: str) -> list[float]:
    from tubempc import sim
    from tubempc.agents.controller import in_process as controllers
    from tubempc.agents.worker import SolverWorker
    from tubempc.plant.recorder import Recorder
    from tubempc.plant.world import World
    ctrls = controllers(scn, d, solver)
    worker = SolverWorker({i: c.ocp for i, c in ctrls.items()})
    inbox: queue.Queue = queue.Queue()
    worker.attach(inbox.put)
    host, submit = [], []
    try:
        for c in ctrls.values():
            def timed(step, x0=None, _c=c):
                t0, s0 = time.process_time(), time.thread_time()
                job = _c.prepare(step, x0)
                worker.submit(_c.id, job)
                submit.append(time.thread_time() - s0)
                kind, _, sol = inbox.get()
                assert kind == "solved", sol
                out = _c.complete(job, sol)
                host.append(time.process_time() - t0)
                return out
            c.make_plan = timed
        sim.closed_loop(scn, d, ctrls, World(scn), Recorder(scn, d))
    finally:
        worker.close()
    return host, submit


def child(a) -> None:
    from tubempc.problem import scenario
    from tubempc.problem.tube import design
    scn = scenario.load(a.scenario)
    d = design(scn)
    in_process(scn, d, a.solver)  # warm-up: libraries bound, caches filled
    out = {"in_process": [], "in_process_c": [], "worker": [], "submit": []}
    for _ in range(a.repeat):
        wrap, wrap_c = in_process(scn, d, a.solver)
        out["in_process"] += wrap
        out["in_process_c"] += wrap_c
        host, submit = with_worker(scn, d, a.solver)
        out["worker"] += host
        out["submit"] += submit
    print(json.dumps(out))


def _run_child(a, tree: str | None) -> dict:
    env = dict(os.environ)
    if tree:
        env["PYTHONPATH"] = tree  # ahead of the editable install's finder
    else:
        env.pop("PYTHONPATH", None)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", "--scenario", str(Path(a.scenario).resolve()),
           "--solver", a.solver, "--repeat", str(a.repeat)]
    r = subprocess.run(cmd, env=env, cwd="/", capture_output=True, text=True, check=True)
    return json.loads(r.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "paper.toml"))
    ap.add_argument("--solver", default="sqpmethod-c")
    ap.add_argument("--repeat", type=int, default=2, help="closed loops per child process")
    ap.add_argument("--rounds", type=int, default=3, help="child processes per side, alternating")
    ap.add_argument("--before", help="another tree to compare with (see the docstring)")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        return child(a)
    sides = {"before": a.before, "after": None} if a.before else {"this tree": None}
    got = {s: {"in_process": [], "in_process_c": [], "worker": [], "submit": []} for s in sides}
    for _ in range(a.rounds):
        for s, tree in sides.items():
            for k, v in _run_child(a, tree).items():
                got[s][k] += v
    print(f"{a.scenario}, solver {a.solver}, {a.rounds} rounds x {a.repeat} closed loops per side, "
          f"load average {os.getloadavg()[0]:.2f}; CPU us per plan")
    for k, what in (("in_process", "in process: make_plan minus the solver call (thread CPU)"),
                    ("in_process_c", "in process: make_plan minus the compiled library's call (thread CPU)"),
                    ("worker", "solver process: the host's prepare+submit+receive+complete (process CPU)"),
                    ("submit", "solver process: prepare+SolverWorker.submit (thread CPU)")):
        print(f"  {what}:")
        for s in sides:
            if not got[s][k]:
                print(f"    {s:10s} (none: no compiled solve)")
                continue
            v = np.array(got[s][k]) * 1e6
            print(f"    {s:10s} median {np.median(v):7.1f}   p95 {np.percentile(v, 95):7.1f}   ({len(v)} plans)")


if __name__ == "__main__":
    main()
