"""Validation helpers shared by the scenario, model and disturbance parsers, and the bounds they enforce.

Every check raises `ScenarioError(where, what)`: `where` names the field, `what` says what is wrong in
one line.  The bounds (docs/scenarios.md) keep every run finite in memory and time.
"""
from __future__ import annotations

import difflib
import math

import numpy as np

MAX_ABS = 1e6  # |any number|: workspace, states, boxes, weights, disturbance parameters, times
MAX_N = 500  # prediction intervals N = T / delta
MAX_TICKS = 1_000_000  # feedback ticks of a run, steps x feedback_rate
MAX_FEEDBACK_RATE = 1000  # ticks per sampling period
MAX_SUBSTEPS = 100  # RK4 substeps per tick in the world
MAX_WORLD_WORK = 100_000_000  # RK4 substeps the world integrates: ticks x world_substeps x agents
MAX_RECORD = 50_000_000  # numbers the run records: (ticks + 1) x agents x (3n + 2m), 400 MB of float64
MAX_AGENTS = 1000  # the neighbour graph is built over all pairs; the design takes ~0.2 s per agent
MAX_DIM = 6  # state and input dimension: the design samples a 3^(n+m) grid


class ScenarioError(ValueError):
    def __init__(self, where: str, what: str):
        super().__init__(f"{where}: {what}")
        self.where, self.what = where, what


def near(key, known) -> str | None:
    """The closest of `known` to `key` if it is a near miss: the same but for case, else difflib's ratio >= 0.65
    (which takes 'gian' for 'gain' and 'bb' for 'b', not 'plant' for 'agent')."""
    known = sorted(map(str, known))
    same = [k for k in known if k.lower() == str(key).lower()]
    close = same or difflib.get_close_matches(str(key), known, n=1, cutoff=0.65)
    return close[0] if close else None


def unknown_key(key, known, kind: str = "key") -> str:
    """'unknown key; did you mean 'x'?' for a near miss, else the list of known keys."""
    guess = near(key, known)
    if guess:
        return f"unknown {kind}; did you mean '{guess}'?"
    return f"unknown {kind} (known: {', '.join(sorted(known)) or 'none'})"


def check_keys(raw: dict, known, where: str, kind: str = "key") -> None:
    """Every key of `raw` is in `known`; the first unknown one (sorted) is the error."""
    unknown = sorted(set(raw) - set(known), key=str)
    if unknown:
        raise ScenarioError(f"{where}.{unknown[0]}" if where else str(unknown[0]), unknown_key(unknown[0], known, kind))


def _shown(v) -> str:
    s = repr(v)
    return s if len(s) < 40 else s[:37] + "..."


def num(v, where: str, *, positive=False, nonneg=False) -> float:
    """A finite number with |v| <= MAX_ABS."""
    try:
        ok = not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(float(v))
    except OverflowError:
        ok = False
    if not ok:
        raise ScenarioError(where, f"expected a finite number, got {_shown(v)}")
    if abs(v) > MAX_ABS:
        raise ScenarioError(where, f"|{float(v):.4g}| exceeds the bound {MAX_ABS:g} on magnitudes")
    if positive and not v > 0:
        raise ScenarioError(where, f"must be positive, got {v!r}")
    if nonneg and v < 0:
        raise ScenarioError(where, f"must be non-negative, got {v!r}")
    return float(v)


def integer(v, where: str, *, minimum: int = 1, maximum: int | None = None) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
        raise ScenarioError(where, f"expected an integer >= {minimum}, got {_shown(v)}")
    if maximum is not None and v > maximum:
        raise ScenarioError(where, f"{v} exceeds the bound {maximum}")
    return v


def vec(v, where: str, n: int | None = None) -> np.ndarray:
    if not isinstance(v, list) or not v:
        raise ScenarioError(where, f"expected a list of numbers, got {_shown(v)}")
    if n is not None and len(v) != n:
        raise ScenarioError(where, f"expected {n} numbers, got {len(v)}")
    return np.array([num(x, f"{where}[{k}]") for k, x in enumerate(v)])


def mat(v, where: str, n: int) -> np.ndarray:
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return num(v, where) * np.eye(n)  # a scalar means s * I
    if not isinstance(v, list) or len(v) != n:
        raise ScenarioError(where, f"expected a {n}x{n} matrix (list of {n} rows) or a scalar, got {_shown(v)}")
    return np.array([vec(row, f"{where}[{k}]", n) for k, row in enumerate(v)])


def positive_definite(M: np.ndarray, where: str) -> np.ndarray:
    if not np.allclose(M, M.T, atol=1e-12):
        raise ScenarioError(where, "must be symmetric")
    lam = float(np.linalg.eigvalsh(M).min())
    if lam <= 0:
        raise ScenarioError(where, f"must be positive definite (smallest eigenvalue {lam:.4g})")
    return M


def box(v, where: str, n: int | None = None) -> np.ndarray:
    if not isinstance(v, list) or not v or (n is not None and len(v) != n):
        want = f"{n} " if n else ""
        raise ScenarioError(where, f"expected a list of {want}[lo, hi] pairs, got {_shown(v)}")
    if len(v) > MAX_DIM:
        raise ScenarioError(where, f"{len(v)} dimensions exceed the bound {MAX_DIM}")
    rows = []
    for k, pair in enumerate(v):
        p = vec(pair, f"{where}[{k}]", 2)
        if not p[0] < p[1]:
            raise ScenarioError(f"{where}[{k}]", f"lower bound {p[0]} must be below upper bound {p[1]}")
        rows.append(p)
    return np.array(rows)


def choice(v, where: str, options) -> str:
    if v not in options:
        raise ScenarioError(where, f"expected one of {', '.join(map(repr, options))}, got {_shown(v)}")
    return v


def capped(value: float, cap: float, where: str, what: str) -> float:
    """`value` (a figure derived from several fields, described by `what`) must not exceed `cap`."""
    if not value <= cap:
        raise ScenarioError(where, f"{what} = {value:.4g} exceeds the bound {cap:.4g}")
    return value
