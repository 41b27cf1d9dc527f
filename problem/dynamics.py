"""An agent's dynamics as one CasADi function, and the one RK4 every integrator uses."""
from __future__ import annotations

import casadi as ca

from tubempc.problem import models

_CACHE: dict[tuple, ca.Function] = {}


def rk4(rhs, x, t, h: float, steps: int = 1):
    """`steps` classical RK4 steps of x' = rhs(x, t) over [t, t + h]."""
    dt = h / steps
    for s in range(steps):
        ts = t + s * dt
        k1 = rhs(x, ts)
        k2 = rhs(x + dt / 2 * k1, ts + dt / 2)
        k3 = rhs(x + dt / 2 * k2, ts + dt / 2)
        k4 = rhs(x + dt * k3, ts + dt)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def rk4_fixed_u(f: ca.Function, x, u, h: float, steps: int = 1):
    """RK4 of the nominal dynamics x' = f(x, u) with u held over [0, h] (eq. 19b)."""
    return rk4(lambda xx, _t: f(xx, u), x, 0.0, h, steps)


def agent_dynamics(spec) -> ca.Function:
    """f_i(x, u) of an AgentSpec, built once per model and parameters (shared by design, OCP and world)."""
    key = (spec.model, repr(sorted(spec.model_params.items())), spec.n, spec.m)
    f = _CACHE.get(key)
    if f is None:
        f = _CACHE[key] = models.casadi_function(models.resolve(spec.model), spec.model_params, spec.n, spec.m)
    return f
