"""The neighbour graph and its distance limits (Section 3.2): one source for both."""
from __future__ import annotations

import numpy as np


def neighbours(i: int, positions: dict[int, np.ndarray], d_i: float) -> tuple[int, ...]:
    """N_i = {j != i : ||x_i(0) - x_j(0)|| < d_i} (Section 3.2), sorted by id."""
    xi = positions[i]
    return tuple(sorted(j for j, xj in positions.items() if j != i and float(np.linalg.norm(xi - xj)) < d_i))


def neighbour_graph(positions: dict[int, np.ndarray], ranges: dict[int, float]) -> dict[int, tuple[int, ...]]:
    """N_i of every agent from the positions and sensing ranges (Section 3.2)."""
    return {i: neighbours(i, positions, ranges[i]) for i in positions}


def consumers(i: int, positions: dict[int, np.ndarray], ranges: dict[int, float]) -> tuple[int, ...]:
    """{j : i in N_j}: the agents that need i's plans."""
    return tuple(j for j in sorted(positions) if j != i and i in neighbours(j, positions, ranges[j]))


def coupling_limit(d_i: float, epsilon: float, z_i: float = 0.0, z_j: float = 0.0, delta_j: float = 0.0) -> float:
    """d_i - eps - z_i - z_j - delta_j: the nominal limit of (19), tightened by both tubes so that the real
    positions keep ||x_i - x_j|| <= d_i - eps (z = 0 gives that real limit), and by j's trigger delta_j when
    i holds only j's last sent plan y_j, within delta_j of j's nominal x_bar_j (event-triggered exchange)."""
    return d_i - epsilon - z_i - z_j - delta_j


def pair_limit(d: dict[int, float], nb: dict[int, tuple[int, ...]], epsilon: float, i: int, j: int) -> float:
    """The real distance limit of a pair: the tighter of d_i - eps and d_j - eps among those who enforce it."""
    lims = [coupling_limit(d[a], epsilon) for a, b in ((i, j), (j, i)) if b in nb[a]]
    return min(lims) if lims else np.inf


def pairs(nb: dict[int, tuple[int, ...]]) -> list[tuple[int, int]]:
    """Unordered neighbour pairs (i < j) of a graph."""
    return sorted({(min(i, j), max(i, j)) for i, js in nb.items() for j in js})


def colouring(nb: dict[int, tuple[int, ...]]) -> dict[int, int]:
    """A proper colouring of the neighbour graph by DSatur (ties: higher degree, then smaller id).

    The coupling is symmetrised: i and j conflict if either senses the other."""
    adj = {i: set(js) for i, js in nb.items()}
    for i, js in nb.items():
        for j in js:
            adj.setdefault(j, set()).add(i)
    colour: dict[int, int] = {}
    while len(colour) < len(adj):
        def key(i):
            return (-len({colour[j] for j in adj[i] if j in colour}), -len(adj[i]), i)
        i = min((v for v in adj if v not in colour), key=key)
        used = {colour[j] for j in adj[i] if j in colour}
        colour[i] = next(c for c in range(len(adj) + 1) if c not in used)
    return colour


PRIORITIES = ("id", "colour")


def priority_rank(nb: dict[int, tuple[int, ...]], priority: str = "id") -> dict[int, int]:
    """Algorithm 1's fixed priority order as a rank (0 solves first): by id (the paper), or by
    (colour, id), so that agents of one colour, never neighbours, solve in parallel."""
    if priority == "id":
        order = sorted(nb)
    elif priority == "colour":
        c = colouring(nb)
        order = sorted(nb, key=lambda i: (c[i], i))
    else:
        raise ValueError(f"unknown priority {priority!r} (known: {', '.join(PRIORITIES)})")
    return {i: r for r, i in enumerate(order)}


def chain_length(nb: dict[int, tuple[int, ...]], rank: dict[int, int]) -> int:
    """Rounds of Algorithm 1 per sampling step: the longest path of the coupling DAG oriented by rank
    (Scheffe, Kahle & Alrifaee), in agents."""
    longest: dict[int, int] = {}
    for i in sorted(nb, key=rank.__getitem__):
        before = [longest[j] for j in set(nb[i]) | {j for j in nb if i in nb[j]} if rank[j] < rank[i]]
        longest[i] = 1 + max(before, default=0)
    return max(longest.values(), default=0)
