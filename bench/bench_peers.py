"""The project's controller against do-mpc on the same single-agent OCP, side by side in one process.

    .venv/bin/pip install -e '.[bench]'          # do-mpc
    .venv/bin/python bench/bench_peers.py [--repeat 5] [--solvers sqpmethod,sqpmethod-c]

The OCP: agent 2 of scenarios/paper.toml alone (no neighbours), N = 20, RK4 multiple shooting of
the nominal dynamics, state box x_des + E_bar, input box U_bar, terminal set V(e_N) <= eta, the
tracking cost.  do-mpc gets the same problem: a discrete-time model whose rhs is the same RK4
step, the same stage and terminal cost, the same boxes, and the terminal set as a constraint
added through its low-level API (prepare_nlp / create_nlp); IPOPT as do-mpc sets it up.
The closed loop: the nominal plant x+ = RK4(x, u_bar_0), 100 steps from x0.  Every step the
project's controller (AgentController.on_tick at the sampling instant, everything included) and
do-mpc's make_step are called alternately, each on its own closed loop, and timed; the final
states of the two loops are compared.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402

from tubempc.agents.controller import AgentController  # noqa: E402
from tubempc.problem.tube import design  # noqa: E402
from tubempc.problem import scenario  # noqa: E402
from tubempc.problem.dynamics import agent_dynamics, rk4_fixed_u  # noqa: E402


def do_mpc_controller(scn, d, i: int):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import do_mpc
    ca.GlobalOptions.setNumpyMode(-1)  # do-mpc calls numpy on casadi values: keep casadi's legacy behaviour, quietly
    a, dd = scn.agent(i), d.agents[i]
    f = agent_dynamics(a)
    model = do_mpc.model.Model("discrete", "SX")
    x = model.set_variable("_x", "x", (a.n, 1))
    u = model.set_variable("_u", "u", (a.m, 1))
    model.set_rhs("x", rk4_fixed_u(f, x, u, scn.delta))
    e, du = x - ca.DM(a.x_des), u - ca.DM(dd.u_ss)
    model.set_expression("lterm", scn.delta * (ca.bilin(ca.DM(a.Q), e, e) + ca.bilin(ca.DM(a.R), du, du)))
    model.set_expression("mterm", ca.bilin(ca.DM(dd.terminal.P), e, e))
    model.setup()
    mpc = do_mpc.controller.MPC(model)
    mpc.settings.n_horizon = scn.N
    mpc.settings.t_step = scn.delta
    mpc.settings.store_full_solution = False
    mpc.settings.nlpsol_opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0, "ipopt.tol": 1e-8}
    mpc.set_objective(lterm=model.aux["lterm"], mterm=model.aux["mterm"])
    mpc.set_rterm(u=0.0)
    box = scn.workspace + np.array([dd.z_tilde, -dd.z_tilde])
    mpc.bounds["lower", "_x", "x"] = box[:, 0]
    mpc.bounds["upper", "_x", "x"] = box[:, 1]
    mpc.bounds["lower", "_u", "u"] = dd.input_box_tightened[:, 0]
    mpc.bounds["upper", "_u", "u"] = dd.input_box_tightened[:, 1]
    mpc.prepare_nlp()
    xN = mpc.opt_x_unscaled["_x", scn.N, 0, -1]
    eN = xN - ca.DM(a.x_des)
    mpc.nlp_cons.append(ca.bilin(ca.DM(dd.terminal.P), eN, eN))  # terminal set (19d)
    mpc.nlp_cons_lb.append(np.array([-np.inf]))
    mpc.nlp_cons_ub.append(np.array([dd.terminal.eta]))
    mpc.create_nlp()
    mpc.x0 = a.x0
    mpc.set_initial_guess()
    return mpc


def run(scn, d, i: int, solvers: list[str], steps: int, repeat: int) -> dict:
    a = scn.agent(i)
    f = agent_dynamics(a)
    xs, us = ca.SX.sym("x", a.n), ca.SX.sym("u", a.m)
    plant = ca.Function("plant", [xs, us], [rk4_fixed_u(f, xs, us, scn.delta)])
    times = {k: [] for k in ["do-mpc", *solvers]}
    iters = {k: [] for k in solvers}
    finals, fails, build = {}, {k: 0 for k in times}, {k: [] for k in times}
    for s in solvers:  # warm-up, untimed: a compiled solver's first build waits for its compiler
        AgentController(scn, d.agents[i], {}, s).on_tick(0, a.x0)
    for _ in range(repeat):
        ctrl = {}
        for s in solvers:
            t0 = time.perf_counter()
            ctrl[s] = AgentController(scn, d.agents[i], {}, s)
            build[s].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        mpc = do_mpc_controller(scn, d, i)
        build["do-mpc"].append(time.perf_counter() - t0)
        x = {k: a.x0.copy() for k in times}
        for step in range(steps):
            for k in times:  # alternate: one step of each, in turn
                if k == "do-mpc":
                    t0 = time.perf_counter()
                    u = np.asarray(mpc.make_step(x[k].reshape(-1, 1))).ravel()
                    times[k].append(time.perf_counter() - t0)
                    if not mpc.solver_stats["success"]:
                        fails[k] += 1
                else:
                    t0 = time.perf_counter()
                    out = ctrl[k].on_tick(step * scn.feedback_rate, x[k])
                    times[k].append(time.perf_counter() - t0)
                    u = out.u_bar
                    iters[k].append(out.solve.iterations)
                    fails[k] += int(out.solve.fallback)
                x[k] = np.asarray(plant(x[k], u)).ravel()
        finals = x
    res = {}
    for k, t in times.items():
        t = sorted(t)
        res[k] = {"median_ms": 1e3 * statistics.median(t), "p95_ms": 1e3 * t[int(0.95 * (len(t) - 1))],
                  "max_ms": 1e3 * t[-1], "failures": fails[k], "build_s": statistics.median(build[k]),
                  "final_error": float(np.linalg.norm(finals[k] - a.x_des)),
                  "final_vs_do_mpc": float(np.abs(finals[k] - finals["do-mpc"]).max())}
        if k in iters:
            res[k]["iterations_median"] = statistics.median(iters[k])
    ref = res["do-mpc"]["median_ms"]
    for k in solvers:
        res[k]["speedup_vs_do_mpc"] = ref / res[k]["median_ms"]
    return res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "paper.toml"))
    ap.add_argument("--agent", type=int, default=2)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--solvers", default="sqpmethod")
    args = ap.parse_args()
    scn = scenario.load(args.scenario)
    d = design(scn)
    print(json.dumps({"machine": {"nproc": os.cpu_count(), "python": platform.python_version(),
                                  "casadi": ca.__version__}}))
    res = run(scn, d, args.agent, args.solvers.split(","), args.steps, args.repeat)
    for k, v in res.items():
        print(json.dumps({"controller": k, **{kk: (float(f"{vv:.4g}") if isinstance(vv, float) else vv)
                                              for kk, vv in v.items()}}))


if __name__ == "__main__":
    main()
