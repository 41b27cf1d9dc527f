"""Random scenarios of the shipped model families, kept only when `tubempc design` certifies them.

    tubempc generate --seed 7 --agents 4 --out scenarios/random.toml [--family paper_family] [--graph cycle]

A candidate draws, for every agent, a model of one family with its own coefficients, a
disturbance, an input box, weights, a radius and a sensing range; the agents start on a random
connected neighbour graph (or on a cycle) and their targets are a rotated, shifted copy of the
start formation with some noise, so that agents cross each other and the coupling constraints
work in the transient.  A candidate the design does not certify, or the scenario parser rejects,
is dropped and the next one drawn: the same seed gives the same scenario.
"""
from __future__ import annotations

import math

import numpy as np

FAMILIES = ("paper_family", "damped_integrator", "single_integrator")
GRAPHS = ("random", "cycle")


class GenerateError(RuntimeError):
    pass


def _r(x: float) -> float:
    return float(round(float(x), 4))


def _model(family: str, rng: np.random.Generator) -> dict:
    if family == "paper_family":
        return {"name": family, "a": _r(rng.uniform(0.5, 1.5)), "b": _r(rng.uniform(1.0, 3.0)),
                "c": _r(rng.uniform(0.05, 0.3)), "g": _r(rng.uniform(0.0, 0.2))}
    if family == "damped_integrator":
        return {"name": family, "a": _r(rng.uniform(0.1, 1.0)), "b": _r(rng.uniform(0.5, 2.0))}
    if family == "single_integrator":
        return {"name": family, "gain": _r(rng.uniform(0.5, 2.0))}
    raise GenerateError(f"unknown family '{family}' (known: {', '.join(FAMILIES)})")


def _disturbance(rng: np.random.Generator, n: int, scale: float) -> dict:
    kind = rng.choice(["sinusoid", "sinusoid", "uniform_ball", "constant"])
    if kind == "sinusoid":
        return {"name": "sinusoid", "amplitude": [_r(rng.uniform(0.2, 1.0) * scale) for _ in range(n)],
                "frequency": [_r(rng.choice([0.5, 1.0, 2.0, 3.0])) for _ in range(n)],
                "phase": [_r(rng.uniform(0, 2 * math.pi)) for _ in range(n)]}
    if kind == "uniform_ball":
        return {"name": "uniform_ball", "bound": _r(rng.uniform(0.3, 1.0) * scale), "seed": int(rng.integers(1000))}
    return {"name": "constant", "value": [_r(rng.uniform(-0.7, 0.7) * scale) for _ in range(n)]}


def _positions(rng: np.random.Generator, n_agents: int, graph: str, half: float) -> tuple[np.ndarray, float]:
    """Initial positions and a sensing range whose neighbour graph is connected, with every pair
    either well inside (< 0.8 d) or outside (>= d) the range so that the tubes leave room."""
    for _ in range(1000):
        if graph == "cycle":
            side = rng.uniform(0.25, 0.45) * 2 * half
            R = side / (2 * math.sin(math.pi / n_agents))
            if R > 0.75 * half:
                continue
            th = rng.uniform(0, 2 * math.pi) + 2 * math.pi * np.arange(n_agents) / n_agents
            c = rng.uniform(-0.15, 0.15, 2) * half
            x0 = c + R * np.stack([np.cos(th), np.sin(th)], axis=1) + rng.uniform(-0.03, 0.03, (n_agents, 2)) * half
            D = np.linalg.norm(x0[:, None] - x0[None], axis=2)
            adj = np.array([[D[i, (i + 1) % n_agents] for i in range(n_agents)]]).max()
            nxt = min(D[i, (i + 2) % n_agents] for i in range(n_agents)) if n_agents > 3 else np.inf
            d = adj / rng.uniform(0.6, 0.8)
            if n_agents > 3 and not d < nxt:
                continue
            return x0, d
        x0 = rng.uniform(-0.7 * half, 0.7 * half, (n_agents, 2))
        d = rng.uniform(0.35, 0.6) * 2 * half
        D = np.linalg.norm(x0[:, None] - x0[None], axis=2)
        off = D[~np.eye(n_agents, dtype=bool)]
        if np.any((off >= 0.8 * d) & (off < d)) or off.min() < 0.15 * d:
            continue
        A = D < d
        seen, todo = {0}, [0]
        while todo:
            i = todo.pop()
            for j in np.flatnonzero(A[i]):
                if j not in seen:
                    seen.add(int(j))
                    todo.append(int(j))
        if len(seen) == n_agents:
            return x0, d
    raise GenerateError("no connected placement found")


def candidate(rng: np.random.Generator, n_agents: int, family: str | None = None, graph: str = "random",
              duration: float = 5.0) -> dict:
    """One scenario document (the TOML tables as a dict), not yet checked."""
    half = 5.0
    fam = family or str(rng.choice(FAMILIES))
    x0, d = _positions(rng, n_agents, graph, half)
    th = rng.uniform(-math.pi, math.pi)
    Rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    c0 = x0.mean(axis=0)
    shift = rng.uniform(-0.3, 0.3, 2) * half
    x_des = (x0 - c0) @ Rot.T + c0 * rng.uniform(-0.5, 0.5) + shift + rng.uniform(-0.05, 0.05, x0.shape) * d
    x_des = np.clip(x_des, -0.6 * half, 0.6 * half)
    radius = _r(rng.uniform(0.1, 0.3) * d)
    agents = []
    for i in range(n_agents):
        umax = rng.uniform(1.5, 3.5)
        agents.append({
            "id": i + 1, "x0": [_r(v) for v in x0[i]], "x_des": [_r(v) for v in x_des[i]],
            "radius": radius, "sensing_range": _r(d * rng.uniform(1.0, 1.05)),
            "model": _model(fam if family != "mixed" else str(rng.choice(FAMILIES)), rng),
            "input_box": [[-_r(umax), _r(umax)], [-_r(umax * rng.uniform(0.7, 1.0)), _r(umax)]],
            "disturbance": _disturbance(rng, 2, rng.uniform(0.03, 0.15)),
            "Q": [[_r(rng.uniform(0.2, 2.0)), 0.0], [0.0, _r(rng.uniform(0.2, 2.0))]],
            "R": [[_r(rng.uniform(0.2, 2.0)), 0.0], [0.0, _r(rng.uniform(0.2, 2.0))]],
            "P": "auto",
        })
    return {"name": "generated", "problem": {
        "workspace": [[-half, half], [-half, half]], "delta": 0.1, "horizon": 2.0, "duration": duration,
        "epsilon": 0.01, "constants": "computed", "cost": "tracking", "feedback_rate": 10, "world_substeps": 4},
        "agent": agents}


def generate(seed: int, n_agents: int, family: str | None = None, graph: str = "random", duration: float = 5.0,
             max_tries: int = 500):
    """(document, Scenario, Design) of the first certified candidate drawn from `seed`."""
    from tubempc.problem.tube import DesignError, design
    from tubempc.problem.scenario import ScenarioError, parse
    if family is not None and family != "mixed" and family not in FAMILIES:
        raise GenerateError(f"unknown family '{family}' (known: {', '.join(FAMILIES)}, mixed)")
    if graph not in GRAPHS:
        raise GenerateError(f"unknown graph '{graph}' (known: {', '.join(GRAPHS)})")
    if n_agents < 2:
        raise GenerateError("a scenario needs at least two agents")
    rng = np.random.default_rng(seed)
    for k in range(max_tries):
        doc = candidate(rng, n_agents, family, graph, duration)
        doc["name"] = f"generated-s{seed}-n{n_agents}"
        try:
            scn = parse(doc, doc["name"])
            d = design(scn)
        except (ScenarioError, DesignError):
            continue
        if d.certified and all(a.terminal.eta > 0 for a in d.agents.values()):
            return doc, scn, d
    raise GenerateError(f"no certified scenario in {max_tries} candidates of seed {seed}")


# ------------------------------------------------------------------ TOML

def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def to_toml(doc: dict, header: str = "") -> str:
    lines = [f"# {line}" if line else "#" for line in header.splitlines()]
    lines += [f"{k} = {_toml_value(v)}" for k, v in doc.items() if k not in ("problem", "defaults", "agent")]
    for table in ("problem", "defaults"):
        if table in doc:
            lines += ["", f"[{table}]"] + [f"{k} = {_toml_value(v)}" for k, v in doc[table].items()]
    for a in doc.get("agent", []):
        lines += ["", "[[agent]]"] + [f"{k} = {_toml_value(v)}" for k, v in a.items()]
    return "\n".join(lines) + "\n"
