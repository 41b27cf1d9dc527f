"""Accuracy of the design's CARE solve on badly-scaled systems: relative residuals of three solvers.

    .venv/bin/python bench/care_residuals.py [--trials 2000] [--seed 0]

Random stabilisable systems A = T A0 T^-1, B = T B0 with T = diag(10^U(-4, 4)), n = 2..6, and
diagonal Q, R with entries 10^U(-4, 4). Solvers: the Hamiltonian-eigenvector method alone, the same
followed by Newton-Kleinman refinement (agents.tube._care, what the design uses), and
scipy.linalg.solve_continuous_are (Schur method with balancing) when scipy is installed; then one
system with a known solution.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from tubempc.problem.tube import _care, _care_eig, care_residual  # noqa: E402


def solvers() -> dict:
    out = {"eigenvectors": _care_eig, "eigenvectors + Newton (design)": _care}
    try:
        import scipy.linalg
        out["scipy solve_continuous_are"] = scipy.linalg.solve_continuous_are
    except ImportError:
        pass
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    res: dict[str, list[float]] = {k: [] for k in solvers()}
    for _ in range(args.trials):
        n = int(rng.integers(2, 7))
        T = np.diag(10.0 ** rng.uniform(-4, 4, n))
        A = T @ rng.standard_normal((n, n)) @ np.linalg.inv(T)
        B = T @ rng.standard_normal((n, n))
        Q, R = np.diag(10.0 ** rng.uniform(-4, 4, n)), np.diag(10.0 ** rng.uniform(-4, 4, n))
        for name, solve in solvers().items():
            try:
                P = solve(A, B, Q, R)
                res[name].append(care_residual(A, B, Q, R, P) if np.isfinite(P).all() else np.inf)
            except Exception:  # noqa: BLE001 - a failure is a figure here
                res[name].append(np.inf)
    print(f"{args.trials} systems; relative residual ||A'P + PA - PBR^-1B'P + Q|| / (2||A'P|| + ||PBR^-1B'P|| + ||Q||)")
    print(f"{'solver':32s} {'median':>8s} {'p99':>8s} {'max':>8s} {'> 1e-8':>7s} {'failed':>7s}")
    for name, v in res.items():
        v = np.array(v)
        f = v[np.isfinite(v)]
        print(f"{name:32s} {np.median(f):8.1e} {np.percentile(f, 99):8.1e} {f.max():8.1e} "
              f"{int((v > 1e-8).sum()):7d} {int((~np.isfinite(v)).sum()):7d}")
    # a single integrator with Q = 1e-8 I, R = 1e8 I: P = sqrt(q r) I = I exactly
    I2 = np.eye(2)
    print("\nA = 0, B = I, Q = 1e-8 I, R = 1e8 I (exact P = I): max |P - I|")
    for name, solve in solvers().items():
        print(f"{name:32s} {np.abs(solve(np.zeros((2, 2)), I2, 1e-8 * I2, 1e8 * I2) - I2).max():8.1e}")


if __name__ == "__main__":
    main()
