"""Scenario files: one TOML file describes the whole multi-agent problem.

Every malformed file is reported as a `ScenarioError` naming the field, so the
CLI can print one line and exit with code 2.
"""
from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from tubempc.problem import models
from tubempc.problem import disturbances
from tubempc.problem import spatial
from tubempc.problem.checks import (MAX_AGENTS, MAX_FEEDBACK_RATE, MAX_N, MAX_RECORD, MAX_SUBSTEPS, MAX_TICKS,
                                    MAX_WORLD_WORK, ScenarioError, box, capped, check_keys, choice, integer, mat,
                                    near, num, positive_definite, vec)
from tubempc.problem.graph import PRIORITIES, neighbour_graph, neighbours, pair_limit, priority_rank

__all__ = ["AgentSpec", "Scenario", "ScenarioError", "load", "neighbours", "parse"]

CONSTANTS = ("declared", "computed", "one_sided")
SOLVERS = ("sqpmethod", "sqpmethod-osqp", "ipopt", "sqpmethod-c", "sqpmethod-auto")  # built by agents/ocp.py
COSTS = ("tracking", "paper")
EXCHANGES = ("always", "triggered")  # plan exchange: every plan, or only plans that leave the trigger band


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
    rho: float | str  # a number, or "auto": chosen by the design (docs/tube.md)
    k_under: float | str
    L: float | None = None
    J_lower: float | None = None
    w_bound: float | None = None
    trigger: float = 0.0  # delta_j of the event-triggered exchange: the band around the last sent plan

    @property
    def n(self) -> int:
        return self.x0.size

    @property
    def m(self) -> int:
        return self.input_box.shape[0]


@dataclass(frozen=True)
class Scenario:
    """A checked multi-agent problem: the workspace D, sampling time delta, horizon T and the agents
    (`load` reads a TOML file, `Scenario.from_dict` takes the same data built in Python)."""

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
    priority: str = "id"
    on_agent_loss: str = "continue"  # "continue": the others go on; "stop": the run fails
    agent_timeout: float = 10.0  # s without a command from a live agent: it is lost
    exchange: str = "always"  # "always": every plan is sent; "triggered": a notice when within delta_j
    agents: tuple[AgentSpec, ...] = field(default_factory=tuple)
    collision_avoidance: bool = False  # ||x_i - y_j|| >= s_ij against every agent near (docs/collision.md)
    collision_slots: int = 0  # M, the OCP's collision slots (0: none, the option is off)
    source: dict | None = field(default=None, compare=False, repr=False)  # the document of from_dict, as TOML data

    @classmethod
    def from_dict(cls, doc: dict, name: str = "<dict>") -> "Scenario":
        """A scenario from the data of a scenario file (a model may be a Python callable, an array a NumPy
        array), checked like a file: a `ScenarioError` names the field."""
        plain = _plain(doc, "")
        scn = parse(plain, name)
        object.__setattr__(scn, "source", plain)
        return scn

    @cached_property
    def N(self) -> int:
        """Prediction intervals N = T / delta."""
        return int(round(self.horizon / self.delta))

    @property
    def steps(self) -> int:
        return int(round(self.duration / self.delta))

    @cached_property
    def ids(self) -> tuple[int, ...]:
        return tuple(a.id for a in self.agents)

    @cached_property
    def _by_id(self) -> dict[int, AgentSpec]:
        return {a.id: a for a in self.agents}

    @cached_property
    def graph(self) -> dict[int, tuple[int, ...]]:
        """N_i of every agent, from the initial positions (Section 3.2)."""
        positions = {a.id: a.x0 for a in self.agents}
        return neighbour_graph(positions, {a.id: a.sensing_range for a in self.agents})

    @cached_property
    def rank(self) -> dict[int, int]:
        """Algorithm 1's priority order (0 solves first)."""
        return priority_rank(self.graph, self.priority)

    def pair_limit(self, i: int, j: int) -> float:
        """The real distance limit of the pair (i, j): d - eps of whoever enforces it."""
        return pair_limit({a.id: a.sensing_range for a in self.agents}, self.graph, self.epsilon, i, j)

    @cached_property
    def plan_shapes(self) -> dict[int, tuple[tuple[int, int], tuple[int, int]]]:
        """Agent i's plan shapes: x_bar (N+1, n), u_bar (N, m) (checked for every plan received)."""
        return {a.id: ((self.N + 1, a.n), (self.N, a.m)) for a in self.agents}

    def agent(self, i: int) -> AgentSpec:
        """Agent i's specification."""
        return self._by_id[i]  # KeyError for an unknown id


# ---------------------------------------------------------------- parsing

TOP_KEYS = {"name", "problem", "defaults", "agent"}
AGENT_KEYS = {"id", "x0", "x_des", "radius", "sensing_range", "model", "input_box", "disturbance",
              "Q", "R", "P", "rho", "k_under", "L", "J_lower", "w_bound", "trigger"}
PROBLEM_KEYS = {"workspace", "delta", "horizon", "duration", "epsilon", "constants", "cost",
                "feedback_rate", "world_substeps", "solver", "priority",
                "on_agent_loss", "agent_timeout", "exchange", "collision_avoidance", "collision_slots"}
MAX_SLOTS = 8  # default M = min(agents - 1, MAX_SLOTS): 2 rows per slot and stage in the OCP


def _plain(v, where: str):
    """`v` as TOML data: arrays as lists, NumPy scalars as numbers, a callable model as its name."""
    if isinstance(v, dict):
        out = {}
        for k, x in v.items():
            if not isinstance(k, str):
                raise ScenarioError(f"{where}{k!r}", "keys must be strings")
            w = f"{where}.{k}" if where else k
            if (k == "model" or (k == "name" and where.endswith(".model"))) and callable(x) and not isinstance(x, type):
                try:
                    x = models.name_of(x)
                except models.ModelError as exc:
                    raise ScenarioError(w, str(exc)) from None
            out[k] = _plain(x, w)
        return out
    if isinstance(v, (list, tuple)):
        return [_plain(x, f"{where}[{k}]") for k, x in enumerate(v)]
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return v


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _model(spec, w: str, n: int, m: int) -> tuple[str, dict]:
    """The model's name and parameters; a model that declares its parameters accepts no others."""
    if isinstance(spec, str):
        spec = {"name": spec}
    if not isinstance(spec, dict) or not isinstance(spec.get("name"), str):
        raise ScenarioError(f"{w}.model", "expected a model name or a table with a string 'name'")
    params = {k: v for k, v in spec.items() if k != "name"}
    try:
        fn = models.resolve(spec["name"])
        declared = models.declared_params(fn)
    except models.ModelError as exc:
        raise ScenarioError(f"{w}.model", str(exc)) from None
    if declared is not None:
        check_keys(params, declared, f"{w}.model", f"parameter of model '{spec['name']}'")
    for k, v in params.items():  # numbers are bounded like every other; a declared number must be one
        if _is_number(v) or _is_number((declared or {}).get(k)):
            num(v, f"{w}.model.{k}")
    try:
        models.casadi_function(fn, params, n, m)
    except models.ModelError as exc:
        raise ScenarioError(f"{w}.model", str(exc)) from None
    return spec["name"], params


def _agent(raw: dict, k: int, n_ws: int) -> AgentSpec:
    w = f"agent[{k}]"
    for key in ("id", "x0", "x_des", "radius", "sensing_range", "model", "input_box", "disturbance", "Q", "R"):
        if key not in raw:
            raise ScenarioError(f"{w}.{key}", "missing")
    i = integer(raw["id"], f"{w}.id")
    w = f"agent[id={i}]"
    x0 = vec(raw["x0"], f"{w}.x0", n_ws)
    x_des = vec(raw["x_des"], f"{w}.x_des", n_ws)
    n = x0.size
    U = box(raw["input_box"], f"{w}.input_box")
    m = U.shape[0]
    name, mparams = _model(raw["model"], w, n, m)
    dist = disturbances.make(raw["disturbance"], n, f"{w}.disturbance")
    Q = positive_definite(mat(raw["Q"], f"{w}.Q", n), f"{w}.Q")
    R = positive_definite(mat(raw["R"], f"{w}.R", m), f"{w}.R")
    P = raw.get("P", "auto")
    P = None if P == "auto" else positive_definite(mat(P, f"{w}.P", n), f"{w}.P")
    opt = {key: (num(raw[key], f"{w}.{key}", positive=True) if key in raw else None)
           for key in ("L", "J_lower", "w_bound")}
    return AgentSpec(
        id=i, x0=x0, x_des=x_des,
        radius=num(raw["radius"], f"{w}.radius", positive=True),
        sensing_range=num(raw["sensing_range"], f"{w}.sensing_range", positive=True),
        model=name, model_params=mparams, input_box=U, disturbance=dist, Q=Q, R=R, P=P,
        rho=_auto_or_num(raw.get("rho", 1.0), f"{w}.rho"),
        k_under=_auto_or_num(raw.get("k_under", 1.0), f"{w}.k_under"),
        trigger=num(raw.get("trigger", 0.0), f"{w}.trigger", nonneg=True),
        **opt,
    )


def _auto_or_num(v, where: str) -> float | str:
    """rho / k_under of Lemma 2: a positive number, or "auto" (the design chooses it, docs/tube.md)."""
    if isinstance(v, str):
        if v != "auto":
            raise ScenarioError(where, f"expected a positive number or \"auto\", got {v!r}")
        return v
    return num(v, where, positive=True)


def _top(doc: dict) -> dict:
    """The [problem] table, after the top-level keys are checked."""
    prob = doc.get("problem")
    if not isinstance(prob, dict):
        guess = near("problem", set(doc) - TOP_KEYS)
        hint = f" (found [{guess}]: did you mean [problem]?)" if guess else ""
        raise ScenarioError("problem", f"missing [problem] table{hint}")
    check_keys(doc, TOP_KEYS, "")
    if "name" in doc and not isinstance(doc["name"], str):
        raise ScenarioError("name", f"expected a string, got {doc['name']!r}")
    check_keys(prob, PROBLEM_KEYS, "problem")
    for key in ("workspace", "delta", "horizon", "duration", "epsilon"):
        if key not in prob:
            raise ScenarioError(f"problem.{key}", "missing")
    return prob


def parse(doc: dict, path: str = "<scenario>") -> Scenario:
    prob = _top(doc)
    D = box(prob["workspace"], "problem.workspace")
    delta = num(prob["delta"], "problem.delta", positive=True)
    horizon = num(prob["horizon"], "problem.horizon", positive=True)
    N = capped(horizon / delta, MAX_N, "problem.horizon", f"N = horizon / delta = {horizon} / {delta}")
    if horizon <= delta or abs(N - round(N)) > 1e-9:
        raise ScenarioError("problem.horizon", f"must be an integer multiple (> 1) of delta = {delta}, got {horizon}")
    duration = num(prob["duration"], "problem.duration", positive=True)
    feedback_rate = integer(prob.get("feedback_rate", 10), "problem.feedback_rate", maximum=MAX_FEEDBACK_RATE)
    world_substeps = integer(prob.get("world_substeps", 4), "problem.world_substeps", maximum=MAX_SUBSTEPS)
    steps = capped(duration / delta, MAX_TICKS, "problem.duration", f"steps = duration / delta = {duration} / {delta}")
    if abs(steps - round(steps)) > 1e-9:
        raise ScenarioError("problem.duration", f"must be an integer multiple of delta = {delta}, got {duration}")
    ticks = capped(round(steps) * feedback_rate, MAX_TICKS, "problem.duration",
                   f"ticks = steps x feedback_rate = {round(steps)} x {feedback_rate}")
    epsilon = num(prob["epsilon"], "problem.epsilon", positive=True)
    defaults = doc.get("defaults", {})
    if not isinstance(defaults, dict):
        raise ScenarioError("defaults", "expected a table")
    if "id" in defaults:
        raise ScenarioError("defaults.id", "not a default: every [[agent]] needs its own id")
    check_keys(defaults, AGENT_KEYS - {"id"}, "defaults")
    raw_agents = doc.get("agent")
    if not isinstance(raw_agents, list) or not raw_agents or not all(isinstance(a, dict) for a in raw_agents):
        raise ScenarioError("agent", "expected at least one [[agent]] table")
    if len(raw_agents) < 2:
        raise ScenarioError("agent", "a multi-agent scenario needs at least two agents")
    capped(len(raw_agents), MAX_AGENTS, "agent", "the number of [[agent]] tables")
    for k, a in enumerate(raw_agents):  # before the defaults fill them in, so a typo names its table
        check_keys(a, AGENT_KEYS, f"agent[{k}]")
    agents = [_agent({**defaults, **a}, k, D.shape[0]) for k, a in enumerate(raw_agents)]
    n, m = D.shape[0], max(a.m for a in agents)
    capped(ticks * world_substeps * len(agents), MAX_WORLD_WORK, "problem.world_substeps",
           f"world work = ticks x world_substeps x agents = {ticks:.0f} x {world_substeps} x {len(agents)}")
    capped((ticks + 1) * len(agents) * (3 * n + 2 * m), MAX_RECORD, "problem.duration",
           f"recorded numbers = (ticks + 1) x agents x (3n + 2m) = {ticks + 1:.0f} x {len(agents)} x {3 * n + 2 * m}")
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
        if not epsilon < a.sensing_range:  # the limit d_i - eps of eq. (7) must stay positive
            raise ScenarioError("problem.epsilon", f"epsilon = {epsilon} must be below every sensing range, but "
                                f"agent {a.id} has d_i = {a.sensing_range} (eq. 7 needs d_i - eps > 0)")
        nb = neighbours(a.id, positions, a.sensing_range)
        if not nb:
            raise ScenarioError(f"{w}.x0", f"no agent lies within sensing range d_i = {a.sensing_range} at t=0: every agent needs a neighbour (Section 3.2)")
        for j in nb:  # Definition 6
            dist = float(np.linalg.norm(a.x_des - des[j]))
            if not dist < a.sensing_range:
                raise ScenarioError(f"{w}.x_des", f"infeasible desired configuration: ||x_des - x_des of agent {j}|| = {dist:.4g} is not below d_i = {a.sensing_range} (Definition 6)")
    collide, slots = _collision(prob, agents, D.shape[0])
    if collide and prob.get("exchange", "always") == "triggered":  # notices travel on plan keys, not near keys
        raise ScenarioError("problem.exchange", "'triggered' cannot be combined with collision_avoidance = true "
                                                "(the agents near need every plan)")
    return Scenario(
        collision_avoidance=collide, collision_slots=slots,
        name=doc.get("name", Path(path).stem), path=path, workspace=D, delta=delta, horizon=horizon,
        duration=duration, epsilon=epsilon,
        constants=choice(prob.get("constants", "computed"), "problem.constants", CONSTANTS),
        cost=choice(prob.get("cost", "tracking"), "problem.cost", COSTS),
        feedback_rate=feedback_rate, world_substeps=world_substeps,
        solver=choice(prob.get("solver", "sqpmethod-auto"), "problem.solver", SOLVERS),
        priority=choice(prob.get("priority", "id"), "problem.priority", PRIORITIES),
        on_agent_loss=choice(prob.get("on_agent_loss", "continue"), "problem.on_agent_loss", ("continue", "stop")),
        agent_timeout=num(prob.get("agent_timeout", 10.0), "problem.agent_timeout", positive=True),
        exchange=choice(prob.get("exchange", "always"), "problem.exchange", EXCHANGES),
        agents=tuple(agents),
    )


def _collision(prob: dict, agents: list[AgentSpec], n: int) -> tuple[bool, int]:
    """collision_avoidance (default false) and M = collision_slots (default min(agents - 1, MAX_SLOTS))."""
    on = prob.get("collision_avoidance", False)
    if not isinstance(on, bool):
        raise ScenarioError("problem.collision_avoidance", f"expected true or false, got {on!r}")
    if not on:
        if "collision_slots" in prob:
            raise ScenarioError("problem.collision_slots", "needs collision_avoidance = true")
        return False, 0
    slots = integer(prob.get("collision_slots", min(len(agents) - 1, MAX_SLOTS)), "problem.collision_slots",
                    maximum=len(agents) - 1)
    for a in agents:
        pos = spatial.position_of(models.resolve(a.model))
        if len(pos) != 2 or not all(isinstance(c, int) and 0 <= c < n for c in pos) or pos[0] == pos[1]:
            raise ScenarioError(f"agent[id={a.id}].model", f"collision avoidance needs two distinct position "
                                f"components among the {n} states (model '{a.model}' gives {pos!r})")
    return True, slots


MAX_FILE_BYTES = 4 * 2**20  # a scenario is a few KiB; a bigger file is refused before it is read
MAX_NESTING = 32  # arrays and inline tables: a scenario needs 3; tomllib recurses per level (B2)


def _nesting(text: str) -> int:
    """An upper bound of the nesting of arrays and inline tables, found without parsing (brackets in
    strings and comments count too, so it may overstate, never understate)."""
    depth = deepest = 0
    for ch in text:
        if ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth = max(depth - 1, 0)
    return deepest


def load(path: str | Path) -> Scenario:
    p = Path(path)
    try:
        if p.stat().st_size > MAX_FILE_BYTES:
            raise ScenarioError(str(p), f"larger than {MAX_FILE_BYTES // 2**20} MiB: not a scenario")
        text = p.read_bytes().decode("utf-8")
    except OSError as exc:
        raise ScenarioError(str(p), f"cannot read file ({exc.strerror})") from None
    except UnicodeDecodeError as exc:
        raise ScenarioError(str(p), f"not UTF-8 text (byte {exc.start}: {exc.reason})") from None
    depth = _nesting(text)
    if depth > MAX_NESTING:
        raise ScenarioError(str(p), f"arrays or tables nested {depth} deep (at most {MAX_NESTING})")
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(str(p), f"not valid TOML: {exc}") from None
    except RecursionError:
        raise ScenarioError(str(p), "nested too deep to parse") from None
    try:
        return parse(doc, str(p))
    except ScenarioError as exc:
        raise ScenarioError(f"{p}: {exc.where}", exc.what) from None
