"""Scenario files: one TOML file describes the whole multi-agent problem.

Every malformed file is reported as a `ScenarioError` naming the field, so the
CLI can print one line and exit with code 2.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from tubempc.problem import models
from tubempc.problem import disturbances
from tubempc.problem.graph import neighbours, pair_limit

CONSTANTS = ("declared", "computed", "one_sided")
SOLVERS = ("sqpmethod", "sqpmethod-osqp", "ipopt", "sqpmethod-c")  # built by agents/ocp.py
COSTS = ("tracking", "paper")


class ScenarioError(ValueError):
    def __init__(self, where: str, what: str):
        super().__init__(f"{where}: {what}")
        self.where, self.what = where, what


@dataclass(frozen=True)
class AgentSpec:
    id: int
    x0: np.ndarray
    x_des: np.ndarray
    radius: float
    sensing_range: float
    model: str
    model_params: dict
    input_box: np.ndarray  # (m, 2)
    disturbance: disturbances.Disturbance
    Q: np.ndarray
    R: np.ndarray
    P: np.ndarray | None  # None = "auto" (LQR of the linearisation)
    rho: float
    k_under: float
    L: float | None = None
    J_lower: float | None = None
    w_bound: float | None = None

    @property
    def n(self) -> int:
        return self.x0.size

    @property
    def m(self) -> int:
        return self.input_box.shape[0]


@dataclass(frozen=True)
class Scenario:
    name: str
    path: str
    workspace: np.ndarray  # (n, 2)
    delta: float
    horizon: float
    duration: float
    epsilon: float
    constants: str
    cost: str
    feedback_rate: int
    world_substeps: int
    solver: str
    plan_deadline: float
    agents: tuple[AgentSpec, ...] = field(default_factory=tuple)

    @property
    def N(self) -> int:
        """Prediction intervals N = T / delta."""
        return int(round(self.horizon / self.delta))

    @property
    def steps(self) -> int:
        return int(round(self.duration / self.delta))

    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(a.id for a in self.agents)

    @cached_property
    def graph(self) -> dict[int, tuple[int, ...]]:
        """N_i of every agent, from the initial positions (Section 3.2)."""
        positions = {a.id: a.x0 for a in self.agents}
        return {a.id: neighbours(a.id, positions, a.sensing_range) for a in self.agents}

    def pair_limit(self, i: int, j: int) -> float:
        """The real distance limit of the pair (i, j): d - eps of whoever enforces it."""
        return pair_limit({a.id: a.sensing_range for a in self.agents}, self.graph, self.epsilon, i, j)

    def agent(self, i: int) -> AgentSpec:
        for a in self.agents:
            if a.id == i:
                return a
        raise KeyError(i)


# ---------------------------------------------------------------- parsing helpers

def _num(v, where: str, *, positive=False, nonneg=False) -> float:
    try:
        ok = not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(float(v))
    except OverflowError:
        ok = False
    if not ok:
        shown = repr(v) if len(repr(v)) < 40 else repr(v)[:37] + "..."
        raise ScenarioError(where, f"expected a finite number, got {shown}")
    if positive and not v > 0:
        raise ScenarioError(where, f"must be positive, got {v!r}")
    if nonneg and v < 0:
        raise ScenarioError(where, f"must be non-negative, got {v!r}")
    return float(v)


def _int(v, where: str, *, minimum: int = 1) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
        raise ScenarioError(where, f"expected an integer >= {minimum}, got {v!r}")
    return v


def _vec(v, where: str, n: int | None = None) -> np.ndarray:
    if not isinstance(v, list) or not v:
        raise ScenarioError(where, f"expected a list of numbers, got {v!r}")
    out = np.array([_num(x, f"{where}[{k}]") for k, x in enumerate(v)])
    if n is not None and out.size != n:
        raise ScenarioError(where, f"expected {n} numbers, got {out.size}")
    return out


def _mat(v, where: str, n: int) -> np.ndarray:
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return _num(v, where) * np.eye(n)  # a scalar means s * I
    if not isinstance(v, list) or len(v) != n:
        raise ScenarioError(where, f"expected a {n}x{n} matrix (list of {n} rows) or a scalar, got {v!r}")
    return np.array([_vec(row, f"{where}[{k}]", n) for k, row in enumerate(v)])


def _pd(M: np.ndarray, where: str) -> np.ndarray:
    if not np.allclose(M, M.T, atol=1e-12):
        raise ScenarioError(where, "must be symmetric")
    lam = float(np.linalg.eigvalsh(M).min())
    if lam <= 0:
        raise ScenarioError(where, f"must be positive definite (smallest eigenvalue {lam:.4g})")
    return M


def _box(v, where: str, n: int | None = None) -> np.ndarray:
    if not isinstance(v, list) or not v or (n is not None and len(v) != n):
        want = f"{n} " if n else ""
        raise ScenarioError(where, f"expected a list of {want}[lo, hi] pairs, got {v!r}")
    rows = []
    for k, pair in enumerate(v):
        p = _vec(pair, f"{where}[{k}]", 2)
        if not p[0] < p[1]:
            raise ScenarioError(f"{where}[{k}]", f"lower bound {p[0]} must be below upper bound {p[1]}")
        rows.append(p)
    return np.array(rows)


def _choice(v, where: str, options) -> str:
    if v not in options:
        raise ScenarioError(where, f"expected one of {', '.join(map(repr, options))}, got {v!r}")
    return v


AGENT_KEYS = {"id", "x0", "x_des", "radius", "sensing_range", "model", "input_box", "disturbance",
              "Q", "R", "P", "rho", "k_under", "L", "J_lower", "w_bound"}
PROBLEM_KEYS = {"workspace", "delta", "horizon", "duration", "epsilon", "constants", "cost",
                "feedback_rate", "world_substeps", "solver", "plan_deadline"}


def _agent(raw: dict, k: int, n_ws: int) -> AgentSpec:
    w = f"agent[{k}]"
    unknown = set(raw) - AGENT_KEYS
    if unknown:
        raise ScenarioError(f"{w}.{sorted(unknown)[0]}", f"unknown key (known: {', '.join(sorted(AGENT_KEYS))})")
    for key in ("id", "x0", "x_des", "radius", "sensing_range", "model", "input_box", "disturbance", "Q", "R"):
        if key not in raw:
            raise ScenarioError(f"{w}.{key}", "missing")
    i = _int(raw["id"], f"{w}.id")
    w = f"agent[id={i}]"
    x0 = _vec(raw["x0"], f"{w}.x0", n_ws)
    x_des = _vec(raw["x_des"], f"{w}.x_des", n_ws)
    n = x0.size
    U = _box(raw["input_box"], f"{w}.input_box")
    m = U.shape[0]
    mspec = raw["model"]
    if isinstance(mspec, str):
        mspec = {"name": mspec}
    if not isinstance(mspec, dict) or not isinstance(mspec.get("name"), str):
        raise ScenarioError(f"{w}.model", "expected a model name or a table with a string 'name'")
    mparams = {kk: vv for kk, vv in mspec.items() if kk != "name"}
    try:
        models.casadi_function(models.resolve(mspec["name"]), mparams, n, m)
    except models.ModelError as exc:
        raise ScenarioError(f"{w}.model", str(exc)) from None
    try:
        dist = disturbances.make(raw["disturbance"], n, f"{w}.disturbance")
    except disturbances.DisturbanceError as exc:
        where, _, what = str(exc).partition(": ")
        raise ScenarioError(where, what) from None
    Q = _pd(_mat(raw["Q"], f"{w}.Q", n), f"{w}.Q")
    R = _pd(_mat(raw["R"], f"{w}.R", m), f"{w}.R")
    P = raw.get("P", "auto")
    P = None if P == "auto" else _pd(_mat(P, f"{w}.P", n), f"{w}.P")
    opt = {key: (_num(raw[key], f"{w}.{key}", positive=True) if key in raw else None)
           for key in ("L", "J_lower", "w_bound")}
    return AgentSpec(
        id=i, x0=x0, x_des=x_des,
        radius=_num(raw["radius"], f"{w}.radius", positive=True),
        sensing_range=_num(raw["sensing_range"], f"{w}.sensing_range", positive=True),
        model=mspec["name"], model_params=mparams, input_box=U, disturbance=dist, Q=Q, R=R, P=P,
        rho=_num(raw.get("rho", 1.0), f"{w}.rho", positive=True),
        k_under=_num(raw.get("k_under", 1.0), f"{w}.k_under", positive=True),
        **opt,
    )


def parse(doc: dict, path: str = "<scenario>") -> Scenario:
    prob = doc.get("problem")
    if not isinstance(prob, dict):
        raise ScenarioError("problem", "missing [problem] table")
    unknown = set(prob) - PROBLEM_KEYS
    if unknown:
        raise ScenarioError(f"problem.{sorted(unknown)[0]}", f"unknown key (known: {', '.join(sorted(PROBLEM_KEYS))})")
    for key in ("workspace", "delta", "horizon", "duration", "epsilon"):
        if key not in prob:
            raise ScenarioError(f"problem.{key}", "missing")
    D = _box(prob["workspace"], "problem.workspace")
    delta = _num(prob["delta"], "problem.delta", positive=True)
    horizon = _num(prob["horizon"], "problem.horizon", positive=True)
    if horizon <= delta or abs(horizon / delta - round(horizon / delta)) > 1e-9:
        raise ScenarioError("problem.horizon", f"must be an integer multiple (> 1) of delta = {delta}, got {horizon}")
    duration = _num(prob["duration"], "problem.duration", positive=True)
    if abs(duration / delta - round(duration / delta)) > 1e-9:
        raise ScenarioError("problem.duration", f"must be an integer multiple of delta = {delta}, got {duration}")
    defaults = doc.get("defaults", {})
    if not isinstance(defaults, dict):
        raise ScenarioError("defaults", "expected a table")
    raw_agents = doc.get("agent")
    if not isinstance(raw_agents, list) or not raw_agents or not all(isinstance(a, dict) for a in raw_agents):
        raise ScenarioError("agent", "expected at least one [[agent]] table")
    if len(raw_agents) < 2:
        raise ScenarioError("agent", "a multi-agent scenario needs at least two agents")
    agents = [_agent({**defaults, **a}, k, D.shape[0]) for k, a in enumerate(raw_agents)]
    seen: set[int] = set()
    for a in agents:
        if a.id in seen:
            raise ScenarioError(f"agent[id={a.id}].id", "duplicate id")
        seen.add(a.id)
    agents.sort(key=lambda a: a.id)
    for a in agents:
        w = f"agent[id={a.id}]"
        for key in ("x0", "x_des"):
            v = getattr(a, key)
            out = (v < D[:, 0]) | (v > D[:, 1])
            if out.any():
                c = int(np.argmax(out))
                raise ScenarioError(f"{w}.{key}", f"component {c} = {v[c]} lies outside the workspace [{D[c, 0]}, {D[c, 1]}]")
    rmax = max(a.radius + b.radius for a in agents for b in agents if a.id != b.id)
    positions = {a.id: a.x0 for a in agents}
    des = {a.id: a.x_des for a in agents}
    for a in agents:
        w = f"agent[id={a.id}]"
        if not a.sensing_range > rmax:  # eq. (6)
            raise ScenarioError(f"{w}.sensing_range", f"d_i = {a.sensing_range} must exceed max(r_i + r_j) = {rmax} (eq. 6)")
        nb = neighbours(a.id, positions, a.sensing_range)
        if not nb:
            raise ScenarioError(f"{w}.x0", f"no agent lies within sensing range d_i = {a.sensing_range} at t=0: every agent needs a neighbour (Section 3.2)")
        for j in nb:  # Definition 6
            dist = float(np.linalg.norm(a.x_des - des[j]))
            if not dist < a.sensing_range:
                raise ScenarioError(f"{w}.x_des", f"infeasible desired configuration: ||x_des - x_des of agent {j}|| = {dist:.4g} is not below d_i = {a.sensing_range} (Definition 6)")
    return Scenario(
        name=str(doc.get("name", Path(path).stem)), path=path, workspace=D, delta=delta, horizon=horizon,
        duration=duration, epsilon=_num(prob["epsilon"], "problem.epsilon", positive=True),
        constants=_choice(prob.get("constants", "computed"), "problem.constants", CONSTANTS),
        cost=_choice(prob.get("cost", "tracking"), "problem.cost", COSTS),
        feedback_rate=_int(prob.get("feedback_rate", 10), "problem.feedback_rate"),
        world_substeps=_int(prob.get("world_substeps", 4), "problem.world_substeps"),
        solver=_choice(prob.get("solver", "sqpmethod"), "problem.solver", SOLVERS),
        plan_deadline=_num(prob.get("plan_deadline", 0.05), "problem.plan_deadline", positive=True),
        agents=tuple(agents),
    )


def load(path: str | Path) -> Scenario:
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ScenarioError(str(p), f"cannot read file ({exc.strerror})") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(str(p), f"not valid TOML: {exc}") from None
    try:
        return parse(doc, str(p))
    except ScenarioError as exc:
        raise ScenarioError(f"{p}: {exc.where}", exc.what) from None
