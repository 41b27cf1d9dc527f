"""Disturbance models w_i(t), bounded as in eq. (2) of the paper.

Each model gives a CasADi expression w(t, p) so that the world's integrator
evaluates it at every RK4 stage time; ``p`` is a per-tick parameter vector
(a fresh random sample for the random model, unused otherwise).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from tubempc.problem.checks import ScenarioError, check_keys, integer, num, vec


@dataclass(frozen=True)
class Disturbance:
    name: str
    n: int
    params: dict

    def expr(self, t, p):
        """w(t, p) as a CasADi expression."""
        if self.name == "paper_sinusoid":  # Section 5: w = [0.3 cos t, 0.2 sin 2t]
            return ca.vertcat(0.3 * ca.cos(t), 0.2 * ca.sin(2 * t))
        if self.name == "sinusoid":  # w_k = a_k cos(omega_k t + phi_k)
            a, om, ph = self._sinusoid()
            return ca.vertcat(*[a[k] * ca.cos(om[k] * t + ph[k]) for k in range(self.n)])
        if self.name == "constant":
            return ca.DM(self._vec("value"))
        if self.name in ("uniform_ball", "worst_case"):  # worst_case: p = outward(x - x_bar), set by the world
            return p
        if self.name == "zero":
            return ca.DM.zeros(self.n)
        raise ValueError(f"unknown disturbance '{self.name}'")

    def tick_params(self, agent_id: int, tick: int) -> np.ndarray:
        """Per-tick parameter: a uniform sample in the ball of radius `bound` (seeded, see `ball_draws`)."""
        if self.name != "uniform_ball":
            return np.zeros(self.n)
        return ball_draws(np.array([int(self.params.get("seed", 0))]), np.array([agent_id]),
                          np.array([float(self.params["bound"])]), self.n, tick)[0]

    def outward(self, z: np.ndarray) -> np.ndarray:
        """worst_case: w at the bound along z = x - x_bar, pushing the tube error outward (held over a tick;
        its sign switches with z's); along the first axis while z is 0 or unknown."""
        b = float(self.params["bound"])
        nz = float(np.linalg.norm(z)) if np.isfinite(z).all() else 0.0
        if nz > 0:
            return b * np.asarray(z, dtype=float) / nz
        return b * np.eye(self.n)[0]

    def sup_norm(self) -> tuple[float, float | None]:
        """(sup_t ||w(t)||, a time where it is attained or None)."""
        if self.name in ("constant", "zero"):
            return float(np.linalg.norm(self._vec("value") if self.name == "constant" else 0.0)), 0.0
        if self.name in ("uniform_ball", "worst_case"):
            return float(self.params["bound"]), None
        t = ca.SX.sym("t")
        f = ca.Function("w", [t], [ca.norm_2(self.expr(t, None))])
        period = self._period()
        ts = np.linspace(0.0, period, 20001)
        vals = np.asarray(f.map(ts.size)(ts.reshape(1, -1))).ravel()
        k = int(np.argmax(vals))
        lo, hi = ts[max(k - 1, 0)], ts[min(k + 1, ts.size - 1)]
        for _ in range(80):  # golden-section refinement of the best sample
            a = hi - (hi - lo) / 1.618033988749895
            b = lo + (hi - lo) / 1.618033988749895
            if float(f(a)) > float(f(b)):
                hi = b
            else:
                lo = a
        tm = 0.5 * (lo + hi)
        return max(float(f(tm)), float(vals[k])), float(tm)

    def _sinusoid(self):
        return (self._vec("amplitude"), self._vec("frequency"),
                self._vec("phase") if "phase" in self.params else np.zeros(self.n))

    def _period(self) -> float:
        if self.name == "paper_sinusoid":
            return 2 * math.pi
        _, om, _ = self._sinusoid()
        om = [abs(w) for w in om if w != 0]
        if not om:
            return 1.0
        # common period of commensurate frequencies (to 1e-6), else a long window
        base = min(om)
        ratios = [w / base for w in om]
        for q in range(1, 65):
            if all(abs(r * q - round(r * q)) < 1e-6 for r in ratios):
                return 2 * math.pi * q / base
        return 200.0 * 2 * math.pi / base

    def _vec(self, key: str) -> np.ndarray:
        return np.asarray(self.params[key], dtype=float)


_GOLDEN, _M1, _M2 = np.uint64(0x9E3779B97F4A7C15), np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)


def _mix(z: np.ndarray) -> np.ndarray:
    """SplitMix64's finaliser, elementwise on a uint64 array (arithmetic modulo 2^64)."""
    z = (z ^ (z >> np.uint64(30))) * _M1
    z = (z ^ (z >> np.uint64(27))) * _M2
    return z ^ (z >> np.uint64(31))


def ball_draws(seeds: np.ndarray, ids: np.ndarray, bounds: np.ndarray, n: int, tick: int) -> np.ndarray:
    """One uniform sample in the n-ball of radius bounds[a] for every agent a at `tick`, as rows (A, n).

    Counter-based: a sample depends on (seed, agent id, tick) only, through a SplitMix64 hash, so all agents
    of a tick are drawn in a few array operations and a run is reproducible whatever its layout.  Direction:
    a normalised Gaussian vector (Box-Muller); radius: bound * U^(1/n)."""
    A = len(ids)
    with np.errstate(over="ignore"):
        z = _mix(seeds.astype(np.uint64) * _GOLDEN + ids.astype(np.uint64))
        z = _mix(z ^ (np.full(A, tick, dtype=np.uint64) * _M2 + _GOLDEN))
        z = _mix(z[:, None] + np.arange(1, 2 * n + 2, dtype=np.uint64)[None, :] * _GOLDEN)
    u = ((z >> np.uint64(11)).astype(float) + 0.5) * 2.0 ** -53  # in (0, 1)
    g = np.sqrt(-2.0 * np.log(u[:, :n])) * np.cos(2.0 * math.pi * u[:, n:2 * n])  # Box-Muller
    g /= np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-300)
    return g * (bounds * u[:, 2 * n] ** (1.0 / n))[:, None]


# name -> (required parameters, optional parameters); any other parameter is an error
KNOWN = {
    "paper_sinusoid": ((), ()),
    "sinusoid": (("amplitude", "frequency"), ("phase",)),
    "constant": (("value",), ()),
    "uniform_ball": (("bound",), ("seed",)),
    "worst_case": (("bound",), ()),  # for tests: ||w|| = bound along x - x_bar (docs/tube.md)
    "zero": ((), ()),
}


def make(spec: dict, n: int, where: str) -> Disturbance:
    """Build and validate a disturbance from its scenario table."""
    if not isinstance(spec, dict) or not isinstance(spec.get("name"), str):
        raise ScenarioError(where, "expected a table with a string 'name'")
    name = spec["name"]
    if name not in KNOWN:
        raise ScenarioError(f"{where}.name", f"unknown disturbance '{name}' (known: {', '.join(sorted(KNOWN))})")
    if name == "paper_sinusoid" and n != 2:
        raise ScenarioError(where, f"'{name}' is two-dimensional but the state has dimension {n}")
    required, optional = KNOWN[name]
    params = {k: v for k, v in spec.items() if k != "name"}
    for key in params:
        if key in required or key in optional:
            continue
        if any(key in r + o for r, o in KNOWN.values()):
            takes = ", ".join(required + optional) or "no parameters"
            raise ScenarioError(f"{where}.{key}", f"'{name}' ignores this parameter ('{name}' takes {takes})")
        check_keys({key: None}, {"name", *required, *optional}, where, "parameter")
    for key in required:
        if key not in params:
            raise ScenarioError(f"{where}.{key}", f"missing (required by '{name}')")
    for key, v in params.items():
        if key == "bound":
            num(v, f"{where}.bound", positive=True)
        elif key == "seed":
            integer(v, f"{where}.seed", minimum=0)
        else:
            vec(v, f"{where}.{key}", n)
    return Disturbance(name, n, params)
