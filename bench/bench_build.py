"""The build of the compiled SQP libraries: what each choice costs to compile, and per solve.

    .venv/bin/python bench/bench_build.py [SCENARIO] [--variants "lamp:-O3;-O3,-O1;-O1,-O1"] [--rounds 2]

A variant is [lamp:]DRIVER[,EXPR]: the optimisation level of the SQP loop's unit and of casadi's expression
functions' units (agents/codegen.py, OPT; one level alone: one unit, not split, as before issue 20's item 2);
`lamp:` builds the solver with casadi's default calc_lam_p (the parameters' multipliers, evaluated by nlp_grad
after every solve; the project's solvers do not ask for them).

1. One closed loop of SCENARIO with the uncompiled sqpmethod (tubempc sim's loop) records every solve: its
   arguments and its results.
2. Per round (the variants' order alternating), per variant, for every distinct OCP of the scenario:
   - build: its C generated (codegen._code) and compiled (codegen._compile: the units in parallel, then linked)
     into a private folder, wall time and the compilers' CPU time; and once per round the whole background
     compiler, `python -m tubempc.agents.codegen` (python, casadi, the deserialization, the C, gcc), wall time;
3. --replays times (the variants' order alternating), per variant: the recorded solves replayed on its last
   libraries (CompiledSolver.solve, CPU time of each: time.thread_time), every result compared bit for bit with
   the uncompiled method's.
Prints one line per variant: the build of the first OCP (with casadi's runtime, see codegen._units) and of
the next ones (the runtime's object reused; medians), the compilers' CPU per OCP (median), the process, per-solve median / p95, the solves'
sum per closed-loop step, and the bits.
"""
from __future__ import annotations

import argparse
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ["TUBEMPC_COMPILE"] = "off"  # the recording run starts no compiler of its own

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402

from tubempc.agents import codegen  # noqa: E402


def record(path: str):
    """The closed loop with sqpmethod: per distinct OCP (by library name), (its nlp, unpack, [(args, result)])."""
    from tubempc import sim
    from tubempc.agents.controller import in_process
    from tubempc.plant.recorder import Recorder
    from tubempc.plant.world import World
    from tubempc.problem import scenario
    from tubempc.problem.tube import design
    scn = scenario.load(path)
    d = design(scn)
    ctrls = in_process(scn, d, "sqpmethod")
    ocps: dict[str, tuple] = {}
    for c in ctrls.values():
        ocp = c.ocp
        key = codegen.nlp_key(ocp._nlp, *ocp.solver_opts)
        calls = ocps.setdefault(key, (ocp._nlp, ocp._xu_idx, ocp.solver_opts, []))[3]
        real = ocp.solver

        class Recording:
            def solve(self, args, _real=real, _calls=calls):
                out = _real.solve(args)
                _calls.append(([a.copy() for a in args], out[0].copy(), out[3], out[4]))
                return out

            def status(self, _real=real):
                return _real.status()

            def violation(self, args, w, g, _real=real):
                return _real.violation(args, w, g)
        ocp.solver = Recording()
    sim.closed_loop(scn, d, ctrls, World(scn), Recorder(scn, d))
    return scn, ocps


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def build(variant: str, nlp: dict, solver_opts: tuple, folder: Path, name: str) -> tuple[float, float, ca.Function,
                                                                                         Path]:
    """(wall s, compilers' CPU s, the solver, the library) of one OCP's library under `variant`."""
    lamp, _, opt = variant.rpartition(":")
    plugin, opts = solver_opts
    opts = {**opts, "calc_lam_p": True} if lamp else opts
    fn = ca.nlpsol("ocp_sqpmethod", plugin, nlp, opts)
    codegen.OPT = tuple(opt.split(","))
    lib = folder / f"{name}.so"
    t0, c0 = time.perf_counter(), _children_cpu()
    codegen._compile(codegen._code(fn, True), lib)
    return time.perf_counter() - t0, _children_cpu() - c0, fn, lib


def process(variant: str, fn: ca.Function, folder: Path) -> float:
    """Wall time of the background compiler process (`python -m tubempc.agents.codegen`) on fn."""
    src, lib = folder / "proc.casadi", folder / "proc.so"
    src.write_bytes(zlib.compress(fn.serialize().encode(), 1))
    env = {**os.environ, "TUBEMPC_CC_OPT": variant.rpartition(":")[2]}
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "tubempc.agents.codegen", str(src), str(lib), "1", str(folder / "lk"),
                    "z"], check=True, env=env)
    dt = time.perf_counter() - t0
    lib.unlink()
    return dt


def replay(fn: ca.Function, lib: Path, unpack: np.ndarray, calls: list) -> tuple[list[float], int]:
    """Each recorded solve's CPU time on the library, and how many results differ from the VM's in any bit."""
    solver = codegen.CompiledSolver(codegen.Library(lib, fn, True, start=False), fn, unpack)
    times, differ = [], 0
    for args, r, status, iters in calls:
        t0 = time.thread_time()  # CPU time of this thread: the machine is shared
        out = solver.solve(args)
        times.append(time.thread_time() - t0)
        differ += out[0].tobytes() != r.tobytes() or out[3] != status or out[4] != iters
    return times, differ


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenario", nargs="?", default=str(ROOT / "scenarios" / "paper.toml"))
    ap.add_argument("--variants", default="lamp:-O3;-O3;-O3,-O1;-O2,-O1;-O1,-O1;-O3,-O0")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--replays", type=int, default=4, help="replays of every variant's libraries after the builds")
    args = ap.parse_args()
    scn, ocps = record(args.scenario)
    steps = round(scn.duration / scn.delta)
    variants = args.variants.split(";")
    res = {v: {"first": [], "build": [], "cpu": [], "proc": [], "solve": [], "step": [], "differ": 0, "n": 0} for v in variants}
    folder = Path(tempfile.mkdtemp(prefix="tubempc-bench-build-"))
    built: dict = {}
    try:
        for rnd in range(args.rounds):
            for v in variants if rnd % 2 == 0 else variants[::-1]:
                r = res[v]
                per_step = np.zeros(steps + 1)
                for o in folder.glob("rt-*.o"):  # the first OCP of a variant compiles casadi's runtime
                    o.unlink()
                for k, (key, (nlp, unpack, solver_opts, calls)) in enumerate(ocps.items()):
                    wall, cpu, fn, lib = build(v, nlp, solver_opts, folder, f"v{variants.index(v)}-ocp{k}")
                    built[v, k] = (fn, lib)
                    r["first" if k == 0 else "build"].append(wall)
                    r["cpu"].append(cpu)
                    if k == 0:
                        r["proc"].append(process(v, fn, folder))
                print(f"round {rnd} {v}: build {r['first'][-1]:.2f} s, then {r['build'][-1]:.2f} s", flush=True)
        for rnd in range(args.replays):  # the solves, alternating variant by variant
            for v in variants if rnd % 2 == 0 else variants[::-1]:
                r = res[v]
                per_step = np.zeros(steps + 1)
                for k, (key, (nlp, unpack, solver_opts, calls)) in enumerate(ocps.items()):
                    times, differ = replay(*built[v, k], unpack, calls)
                    r["solve"] += times
                    r["differ"] += differ
                    r["n"] += len(times)
                    per_step[:len(times)] += times  # one solve per agent and step (no ladder rescue recorded)
                r["step"] += per_step[per_step > 0].tolist()
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    print(f"\n{args.scenario}: {len(ocps)} OCPs, {sum(len(o[3]) for o in ocps.values())} solves, {args.rounds} rounds, "
          f"{args.replays} replays, "
          f"load {os.getloadavg()[0]:.1f}")
    print(f"{'variant':14s} {'1st OCP s':>9s} {'next OCP s':>10s} {'gcc CPU s':>9s} {'process s':>9s} {'solve ms':>8s} {'p95':>6s} "
          f"{'ms/step':>7s} {'bits':>10s}")
    for v, r in res.items():
        s = sorted(r["solve"])
        print(f"{v:14s} {statistics.median(r['first']):9.2f} {statistics.median(r['build']):10.2f} "
              f"{statistics.median(r['cpu']):9.2f} "
              f"{statistics.median(r['proc']):9.2f} {1e3 * statistics.median(s):8.3f} "
              f"{1e3 * s[int(0.95 * (len(s) - 1))]:6.3f} {1e3 * statistics.median(r['step']):7.3f} "
              f"{'same' if not r['differ'] else str(r['differ']) + ' differ':>10s}", flush=True)


if __name__ == "__main__":
    main()
