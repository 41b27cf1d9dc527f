"""Collision avoidance's geometry: the safety distance, the reach radii and the grid cells of the spatial keys.

Pure functions of numbers (no Zenoh, no CasADi): used by the controller, the sessions and `design`.

Notation (docs/collision.md): p_i^k = the position part of x_bar_i(t_k) (stage 0 of plan k,
stage 1 of plan k-1); v_i bounds the speed of agent i's nominal position over D x U; S and V are the
largest safety distance and speed of the scenario; T the horizon, delta the sampling time.
"""
from __future__ import annotations

import math

import numpy as np

POSITION = (0, 1)  # the (x, y) state components, unless the model declares `position = (i, j)`
MARGIN_STEPS = 2  # a cell is subscribed this many sampling steps before a plan in it can be needed
LAG = 2  # E: whom to wait for at step k is decided from plans of step k-E-1 (docs/collision.md: why)


def position_of(fn) -> tuple[int, int]:
    """The state components of a model's position: its `position` attribute, else the first two."""
    return tuple(getattr(fn, "position", POSITION))


def safety_distance(r_i: float, r_j: float, z_i: float, z_j: float, v_i: float, v_j: float, delta: float) -> float:
    """r_i + r_j + z_i + z_j (both bodies, both tubes, Lemma 2) + (v_i + v_j) delta / 2: the constraint holds at
    the sampling instants, and between two of them each nominal position moves at most v delta / 2 from the
    nearer instant."""
    return r_i + r_j + z_i + z_j + 0.5 * (v_i + v_j) * delta


def near_radius(s_ij: float, v_i: float, v_j: float, horizon: float) -> float:
    """Pair (i, j) is near at step k iff ||p_i^k - p_j^k|| < s_ij + (v_i + v_j) T: otherwise every pair of
    plans that start at p_i^k, p_j^k keeps ||x_i(s) - x_j(s)|| >= ||p_i^k - p_j^k|| - (v_i + v_j) s delta
    >= s_ij at each stage s, whatever either agent plans."""
    return s_ij + (v_i + v_j) * horizon


def watch_radius(s_ij: float, v_i: float, v_j: float, horizon: float, delta: float, lag: int = LAG) -> float:
    """Agent i waits at step k for plan k-1 of j iff ||p_i^{k-E} - p_j^{k-E}|| < this, E = `lag` (positions from
    plans k-E-1, which left their senders E sampling periods ago): otherwise the pair is not near at step k
    (each position moves at most v delta per step)."""
    return near_radius(s_ij, v_i, v_j, horizon) + lag * (v_i + v_j) * delta


def reach(S: float, V: float, horizon: float, delta: float, lag: int = LAG, margin_steps: int = MARGIN_STEPS) -> float:
    """The subscription radius R around p_i^m: agent i must hold j's plan m (published in the cell of p_j^m)
    whenever ||p_i^m - p_j^m|| < W + 2 max(1, E - 1) V delta (W = S + 2V(T + E delta), the largest watch
    radius: plan m is the entry data of step m + E + 1 and the awaited plan of steps up to m + E); plus
    V delta per margin step, so that the cell was subscribed that many steps before the plan came."""
    W = S + 2 * V * (horizon + lag * delta)
    return W + 2 * max(1, lag - 1) * V * delta + margin_steps * V * delta


def cell_of(p, size: float) -> tuple[int, int]:
    """The grid cell (floor(x / c), floor(y / c)) of a position."""
    return int(math.floor(float(p[0]) / size)), int(math.floor(float(p[1]) / size))


def cells_touching(centres, radius: float, size: float) -> frozenset[tuple[int, int]]:
    """Every cell whose closed square meets one of the closed discs B(centre, radius): a position within
    `radius` of a centre lies in one of them (its own cell's square contains it)."""
    out = set()
    for q in centres:
        qx, qy = float(q[0]), float(q[1])
        # one cell more on each side: a closed square touching the disc at its edge (floor rounds the edge away)
        for cx in range(math.floor((qx - radius) / size) - 1, math.floor((qx + radius) / size) + 2):
            dx = max(cx * size - qx, 0.0, qx - (cx + 1) * size)
            for cy in range(math.floor((qy - radius) / size) - 1, math.floor((qy + radius) / size) + 2):
                dy = max(cy * size - qy, 0.0, qy - (cy + 1) * size)
                if dx * dx + dy * dy <= radius * radius:
                    out.add((cx, cy))
    return frozenset(out)


def distance(p, q) -> float:
    return float(np.hypot(float(p[0]) - float(q[0]), float(p[1]) - float(q[1])))


class Reach:
    """The collision constants of one run, from every agent's (radius r, tube z, speed v):
    s_ij, the near and tracking radii of a pair, and the subscription radius R = the cell size."""

    def __init__(self, bodies: dict[int, tuple[float, float, float]], horizon: float, delta: float):
        self.bodies, self.horizon, self.delta = dict(bodies), horizon, delta
        ids = sorted(self.bodies)
        self.V = max(v for _, _, v in self.bodies.values())
        self.S = max((self.safety(i, j) for i in ids for j in ids if i < j), default=0.0)
        self.R = reach(self.S, self.V, horizon, delta)
        self.cell = self.R  # a disc of radius R meets at most 4 x 4 cells (3 x 3 unless it touches their edges)

    def safety(self, i: int, j: int) -> float:
        (ri, zi, vi), (rj, zj, vj) = self.bodies[i], self.bodies[j]
        return safety_distance(ri, rj, zi, zj, vi, vj, self.delta)

    def near(self, i: int, j: int) -> float:
        return near_radius(self.safety(i, j), self.bodies[i][2], self.bodies[j][2], self.horizon)

    def watch(self, i: int, j: int) -> float:
        return watch_radius(self.safety(i, j), self.bodies[i][2], self.bodies[j][2], self.horizon, self.delta)

    def first_consumer(self, i: int, j: int) -> float:
        """i may need j's first plan (plan 0) if ||x0_i - x0_j|| < this: the watch radius (steps 1..E decide
        from x0) + 2V delta (step E + 1 decides from plan 0's stage 1)."""
        return self.watch(i, j) + 2 * self.V * self.delta

    def cells(self, centres) -> frozenset[tuple[int, int]]:
        """The cells to subscribe to around these positions."""
        return cells_touching(centres, self.R, self.cell)
