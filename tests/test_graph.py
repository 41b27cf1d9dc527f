"""The neighbour graph: colouring, priority orders and the chain of Algorithm 1."""
from __future__ import annotations

import numpy as np
from hypothesis import given, settings, strategies as st

from tubempc.problem.graph import chain_length, colouring, neighbours, priority_rank


@st.composite
def graphs(draw):
    n = draw(st.integers(2, 30))
    pts = np.array(draw(st.lists(st.tuples(st.floats(0, 20), st.floats(0, 20)), min_size=n, max_size=n)))
    d = {i + 1: draw(st.floats(1.0, 6.0)) for i in range(n)}
    pos = {i + 1: pts[i] for i in range(n)}
    return {i: neighbours(i, pos, d[i]) for i in pos}


@settings(max_examples=200, deadline=None)
@given(graphs())
def test_colouring_is_proper_and_the_colour_chain_is_at_most_max_degree_plus_one(g):
    c = colouring(g)
    sym = {i: set(g[i]) | {j for j in g if i in g[j]} for i in g}
    assert all(c[i] != c[j] for i in g for j in sym[i])
    delta = max(len(v) for v in sym.values())
    assert len(set(c.values())) <= delta + 1
    # the colour order's chain is at most the number of colours; by Gallai-Roy no order beats the
    # chromatic number, so the id order's chain is at least that of an optimal colouring
    assert chain_length(g, priority_rank(g, "colour")) <= len(set(c.values())) <= delta + 1


def test_chain_lengths_of_a_path_and_a_grid():
    path = {i: tuple(j for j in (i - 1, i + 1) if 1 <= j <= 12) for i in range(1, 13)}
    assert chain_length(path, priority_rank(path, "id")) == 12
    assert chain_length(path, priority_rank(path, "colour")) == 2
    pos = {r * 6 + c + 1: np.array([3.0 * c, 3.0 * r]) for r in range(5) for c in range(6)}
    grid = {i: neighbours(i, pos, 5.0) for i in pos}
    assert max(len(v) for v in grid.values()) == 8
    assert chain_length(grid, priority_rank(grid, "colour")) == 4
