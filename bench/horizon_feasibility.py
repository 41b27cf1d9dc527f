"""Which horizons T make the t=0 problem feasible: the smallest terminal level each agent can reach.

    .venv/bin/python bench/horizon_feasibility.py scenarios/paper.toml [--horizons 1.0,1.5,1.8,2.0,2.5]

For each agent and T: min V(e(T)) subject to the nominal dynamics (RK4, as in the OCP), the
tightened boxes E_bar and U_bar, from x0 (coupling constraints left out, so this is a lower
bound), against the design's terminal level eta. T is feasible for an agent only if the
minimum is below eta.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402

from tubempc.problem.dynamics import agent_dynamics  # noqa: E402
from tubempc.problem.dynamics import rk4_fixed_u as rk4  # noqa: E402
from tubempc.problem.tube import design  # noqa: E402
from tubempc.problem import scenario  # noqa: E402


def min_terminal_level(scn, d, aid: int, T: float) -> float:
    a, dd = scn.agent(aid), d.agents[aid]
    f = agent_dynamics(a)
    N = int(round(T / scn.delta))
    opti = ca.Opti()
    X, U = opti.variable(a.n, N + 1), opti.variable(a.m, N)
    box = scn.workspace + np.array([dd.z_tilde, -dd.z_tilde])
    opti.subject_to(X[:, 0] == a.x0)
    for k in range(N):
        opti.subject_to(X[:, k + 1] == rk4(f, X[:, k], U[:, k], scn.delta))
        opti.subject_to(opti.bounded(dd.input_box_tightened[:, 0], U[:, k], dd.input_box_tightened[:, 1]))
        opti.subject_to(opti.bounded(box[:, 0], X[:, k + 1], box[:, 1]))
    e = X[:, N] - a.x_des
    opti.minimize(ca.bilin(ca.DM(dd.terminal.P), e, e))
    opti.set_initial(X, np.tile(a.x0, (N + 1, 1)).T)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes", "tol": 1e-12})
    return float(opti.solve().value(opti.f))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenario")
    ap.add_argument("--horizons", default="1.0,1.5,1.8,2.0,2.5")
    args = ap.parse_args()
    scn = scenario.load(args.scenario)
    d = design(scn)
    Ts = [float(t) for t in args.horizons.split(",")]
    print("agent  eta       " + "".join(f"{'T = ' + format(t, 'g') + ' s':>14}" for t in Ts))
    for a in scn.agents:
        eta = d.agents[a.id].terminal.eta
        levels = [min_terminal_level(scn, d, a.id, T) for T in Ts]
        print(f"{a.id:>5}  {eta:<8.4g}" + "".join(f"{v:>10.3g} {'ok' if v <= eta else '--'}" for v in levels))


if __name__ == "__main__":
    main()
