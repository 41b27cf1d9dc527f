"""Dynamics models f_i(x, u, params) -> xdot, written with CasADi operations.

A model is a plain function of CasADi (SX/MX) or numeric vectors, so the OCP,
the tube design and the world all get exact Jacobians from one definition.
Register a built-in with ``@model("name", params={"gain": 1.0})`` (the parameters it accepts, with
their defaults) or point a scenario at a user's function with
``model = { name = "package.module:function", ... }``; a user's function may declare its parameters
the same way, as an attribute ``function.params = {...}``, and otherwise accepts any.
"""
from __future__ import annotations

import importlib
from typing import Callable

import casadi as ca
import numpy as np

ModelFn = Callable[..., object]
_REGISTRY: dict[str, ModelFn] = {}


class ModelError(ValueError):
    pass


def model(name: str, params: dict | None = None):
    """Register a built-in model and the parameters it accepts (name -> default)."""
    def deco(fn: ModelFn) -> ModelFn:
        fn.params = dict(params or {})
        _REGISTRY[name] = fn
        return fn
    return deco


def declared_params(fn: ModelFn) -> dict | None:
    """The parameters a model accepts with their defaults, or None when it does not say."""
    declared = getattr(fn, "params", None)
    if declared is None:
        return None
    if not isinstance(declared, dict):
        raise ModelError(f"the model's 'params' attribute must be a dict of name -> default, got {declared!r}")
    return declared


@model("paper_nonaffine")
def paper_nonaffine(x, u, params):
    """Section 5 of the paper: non-affine in u, Assumption 3 holds with J_lower = 1."""
    s = ca.exp(-x[1])
    return ca.vertcat(
        (0.1 - 0.1 * s) / (1 + s) + 0.25 * x[0] ** 2 + 2 * u[0],
        0.25 * x[0] ** 2 + u[1] + 0.1 * u[1] ** 3,
    )


PAPER_FAMILY = {"a": 1.0, "b": 2.0, "c": 0.25, "g": 0.1}


@model("paper_family", params=PAPER_FAMILY)
def paper_family(x, u, params):
    """The paper's model with per-agent coefficients (defaults: the paper's values, i.e. paper_nonaffine):
    f1 = a (0.1 - 0.1 e^-x2) / (1 + e^-x2) + c x1^2 + b u1,  f2 = c x1^2 + u2 + g u2^3.
    Assumption 3 holds with J_lower = min(b, 1) for b > 0, g >= 0."""
    a, b, c, g = (float(params.get(k, v)) for k, v in PAPER_FAMILY.items())
    s = ca.exp(-x[1])
    return ca.vertcat(
        a * (0.1 - 0.1 * s) / (1 + s) + c * x[0] ** 2 + b * u[0],
        c * x[0] ** 2 + u[1] + g * u[1] ** 3,
    )


@model("single_integrator", params={"gain": 1.0})
def single_integrator(x, u, params):
    """x' = gain * u."""
    return params["gain"] * u


@model("damped_integrator", params={"a": 0.5, "b": 1.0})
def damped_integrator(x, u, params):
    """x' = -a x + b u: a heterogeneous, well-conditioned second example."""
    return -params["a"] * x + params["b"] * u


def names() -> list[str]:
    return sorted(_REGISTRY)


def resolve(name: str) -> ModelFn:
    """A registered name, or ``module:function`` for a user's own model."""
    if name in _REGISTRY:
        return _REGISTRY[name]
    if ":" in name:
        mod_name, _, fn_name = name.partition(":")
        try:
            mod = importlib.import_module(mod_name)
        except Exception as exc:  # noqa: BLE001 - any import failure is the user's to see
            raise ModelError(f"cannot import module '{mod_name}': {exc}") from None
        fn = getattr(mod, fn_name, None)
        if not callable(fn):
            raise ModelError(f"module '{mod_name}' has no function '{fn_name}'")
        return fn
    raise ModelError(f"unknown model '{name}' (known: {', '.join(names())}; or use 'module:function')")


def _first_line(exc: Exception) -> str:
    """CasADi's messages run over many lines: the first that says something."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    return (lines[0] if lines else type(exc).__name__)[:200]


def casadi_function(fn: ModelFn, params: dict, n: int, m: int, name: str = "f") -> ca.Function:
    """Wrap f as a CasADi Function f(x, u) -> xdot (declared defaults filled in), checking its output shape."""
    x = ca.SX.sym("x", n)
    u = ca.SX.sym("u", m)
    try:
        out = fn(x, u, {**(declared_params(fn) or {}), **params})
    except Exception as exc:  # noqa: BLE001
        raise ModelError(f"model raised {type(exc).__name__}: {_first_line(exc)}") from None
    if not isinstance(out, (ca.SX, ca.MX, ca.DM, list, tuple, np.ndarray, int, float)) or isinstance(out, bool):
        raise ModelError(f"model returns {type(out).__name__}, not an expression of x and u (return e.g. "
                         "ca.vertcat(...) of its n derivatives)")
    try:
        xdot = ca.vertcat(out)
    except Exception as exc:  # noqa: BLE001
        raise ModelError(f"model returns {type(out).__name__} that is not an expression of x and u: "
                         f"{_first_line(exc)}") from None
    if xdot.shape != (n, 1):
        raise ModelError(f"model returns shape {xdot.shape}, expected ({n}, 1) for a state of dimension {n}")
    return ca.Function(name, [x, u], [xdot], ["x", "u"], ["xdot"])


def name_of(fn: ModelFn) -> str:
    """The scenario name of a model given as a Python callable: ``module:function`` when that imports back to
    `fn` (as the agent processes of `tubempc.run` must), else a name registered in this process only."""
    if not callable(fn):
        raise ModelError(f"a model must be a name or a callable, got {type(fn).__name__}")
    mod, qual = getattr(fn, "__module__", None) or "", getattr(fn, "__qualname__", "") or ""
    name = f"{mod}:{qual}"
    if "<" not in qual and "." not in qual and mod:
        try:
            if resolve(name) is fn:
                return name
        except ModelError:
            pass
    _REGISTRY[name] = fn  # a lambda, a nested function or an object: this process only (see importable)
    return name


def importable(name: str) -> bool:
    """Whether another process can resolve `name`: a built-in, or ``module:function`` outside ``__main__``."""
    if name in _REGISTRY and ":" not in name:
        return True
    mod, _, fn = name.partition(":")
    return mod not in ("", "__main__") and fn.isidentifier() and name not in _REGISTRY
