"""The SQP's convexification of the Lagrangian's Hessian, compared: QPs over the run, the longest solve, fallbacks
and the worst final error of each strategy on crossing (collision avoidance) and hetero4, uncompiled sqpmethod.

    .venv/bin/python bench/convexify.py
"""
import sys, copy, numpy as np, time
import tubempc
from tubempc.agents import ocp
base = copy.deepcopy(ocp.SOLVERS["sqpmethod"][1])
for name, ch in [("eigen-clip", {}), ("none", {"convexify_strategy": None}), ("eigen-reflect", {"convexify_strategy": "eigen-reflect"}), ("regularize", {"convexify_strategy": "regularize"})]:
    o = copy.deepcopy(base); o.update(ch); o = {k: v for k, v in o.items() if v is not None}
    ocp.SOLVERS["sqpmethod"] = ("sqpmethod", o)
    for scn in ("scenarios/crossing.toml", "scenarios/hetero4.toml"):
        try:
            r = tubempc.simulate(scn, solver="sqpmethod")
        except Exception as e:
            print(name, scn, "FAILED", str(e)[:100]); continue
        it = sum(int(s["iterations"].sum()) for s in r.solves.values())
        mx = max(float(s["solve_time_s"].max()) for s in r.solves.values())
        fb = sum(int(s["fallback"].sum()) for s in r.solves.values())
        fe = max(a["final_error"] for a in r.summary["agents"].values())
        print(f"{name:14s} {scn.split('/')[-1]:14s} QPs {it:5d} max solve {mx*1e3:7.1f} ms fallbacks {fb} worst final {fe:.6f}", flush=True)
