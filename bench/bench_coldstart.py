"""Cold starts of the t=0 problem, measured on generated scenarios.

    .venv/bin/python bench/bench_coldstart.py [--seeds 200] [--agents 2-5] [--family F] [--graph G]

For every seed: one certified scenario from tubempc.generate, its controllers built
once; then for each cold start (hold: x0 repeated with u_ss, the old one; rollout: the terminal
controller; line: straight line with inverse dynamics) the t=0 problems of all agents in
priority order, each agent receiving the plans of the ones before it (Algorithm 1).  Counts
per cold start: how often the fast solver alone converged to an accepted point, its
iterations and time, how often IPOPT from the same start succeeded, and how often the agent
would be declared infeasible with / without the ladder.  Lists the seeds where the fast solver
failed and IPOPT did not (the cases the ladder rescues).
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from tubempc.agents import controller as C  # noqa: E402
from tubempc.agents.ocp import COLD_STARTS, RESCUE  # noqa: E402
from tubempc.generate import GenerateError, generate  # noqa: E402


def t0_chain(ctrls: dict, scn, kind: str) -> list[dict]:
    """The t=0 solves of every agent in priority order, with the plans of the agents before it."""
    C.COLD_START = kind
    out = []
    for c in ctrls.values():
        c._sol, c.plan = None, None
        c.plans.clear()
        for box in c.inbox.values():
            box.clear()
    for i in sorted(ctrls):
        c = ctrls[i]
        a = scn.agent(i)
        x_init = a.x0.copy()
        Y, active, _ = c._neighbour_trajectories(0)
        w0 = c.ocp.cold_start(x_init, kind)
        sol = c.ocp.solve(x_init, Y, active, w0)  # the ladder: fast solver, then IPOPT
        first = sol.attempts[0]
        if first.accepted:  # IPOPT from the same start, for the comparison
            c.ocp.ladder = True
            r = c.ocp._attempt(c.ocp.rescue(), RESCUE, _args(c, x_init, Y, active, w0), *_bounds(c, x_init, active))
            ipopt_ok = r.accepted
        else:
            ipopt_ok = len(sol.attempts) > 1 and sol.attempts[1].accepted
        out.append({"agent": i, "fast_ok": first.accepted, "fast_status": first.status, "iters": first.iterations,
                    "fast_time": first.time_s, "ipopt_ok": ipopt_ok, "ladder_ok": sol.accepted,
                    "cost": float(np.sum((sol.x_bar - a.x_des) ** 2)) if sol.accepted else None})
        if sol.accepted:
            c._sol = sol
            from tubempc.protocol.messages import Plan
            plan = Plan(agent_id=i, step=0, t=0.0, z_tilde=c.z_tilde, x_bar=sol.x_bar, u_bar=sol.u_bar)
            for j in ctrls:
                ctrls[j].receive_plan(plan)
    return out


def _bounds(c, x_init, active):
    o = c.ocp
    lbw, ubw = o._lbw.copy(), o._ubw.copy()
    lbw[:o.n] = ubw[:o.n] = x_init
    ubg = o._ubg.copy()
    if o.n_nb:
        ubg[o._coupling_rows[:, ~active]] = np.inf
    return lbw, ubw, ubg


def _args(c, x_init, Y, active, w0):
    o = c.ocp
    lbw, ubw, ubg = _bounds(c, x_init, active)
    p = np.ascontiguousarray(Y.reshape(-1)) if o.n_nb else o._no_p
    return [w0, p, lbw, ubw, o._lbg, ubg, *o._zeros]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=200)
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("--agents", default="2-5")
    ap.add_argument("--family", default=None)
    ap.add_argument("--graph", default=None, help="random|cycle (default: alternate)")
    ap.add_argument("--kinds", default=",".join(COLD_STARTS))
    args = ap.parse_args()
    lo, _, hi = args.agents.partition("-")
    lo, hi = int(lo), int(hi or lo)
    kinds = args.kinds.split(",")
    rows = {k: [] for k in kinds}
    rescued = {k: [] for k in kinds}
    t_gen = 0.0
    for seed in range(args.first, args.first + args.seeds):
        n = lo + seed % (hi - lo + 1)
        graph = args.graph or ("cycle" if seed % 2 else "random")
        t0 = time.perf_counter()
        try:
            _, scn, d = generate(seed, n, args.family, graph)
        except GenerateError:
            continue
        t_gen += time.perf_counter() - t0
        ctrls = C.in_process(scn, d)
        for k in kinds:
            res = t0_chain(ctrls, scn, k)
            rows[k] += res
            for r in res:
                if not r["fast_ok"] and r["ipopt_ok"]:
                    rescued[k].append((seed, n, graph, r["agent"], r["fast_status"]))
    for k in kinds:
        r = rows[k]
        fast = [x for x in r if x["fast_ok"]]
        print(json.dumps({
            "cold_start": k, "t0_problems": len(r),
            "fast_solver_accepted": len(fast),
            "fast_failed_ipopt_ok": sum(1 for x in r if not x["fast_ok"] and x["ipopt_ok"]),
            "both_failed": sum(1 for x in r if not x["fast_ok"] and not x["ipopt_ok"]),
            "fast_ok_ipopt_failed": sum(1 for x in r if x["fast_ok"] and not x["ipopt_ok"]),
            "iterations_median": statistics.median(x["iters"] for x in fast) if fast else None,
            "iterations_max": max((x["iters"] for x in fast), default=None),
            "fast_time_median_ms": 1e3 * statistics.median(x["fast_time"] for x in fast) if fast else None,
            "fast_time_max_ms": 1e3 * max((x["fast_time"] for x in fast), default=0.0),
            "rescued_by_ipopt": rescued[k][:12],
        }), flush=True)
    print(json.dumps({"generation_s_per_scenario": t_gen / max(1, args.seeds)}))


if __name__ == "__main__":
    main()
