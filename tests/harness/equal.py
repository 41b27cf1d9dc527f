"""The one comparison behind every "equals `sim` bit for bit" claim: same columns, same shape, every value equal to
the last bit (compared as the float's 64 bits, so -0.0 differs from 0.0 and NaN equals only the same NaN)."""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np


def trajectory(out: str | Path) -> tuple[list[str], np.ndarray]:
    """trajectory.csv of the run directory `out`: its header and its rows as float64 (the recorder writes each float
    as its repr, so parsing is exact)."""
    with open(Path(out) / "trajectory.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows, f"{out}/trajectory.csv is empty (no header)"
    return rows[0], np.array(rows[1:], dtype=np.float64).reshape(len(rows) - 1, len(rows[0]))


def assert_bits_equal(got: np.ndarray, want: np.ndarray, columns: list[str], what: str) -> None:
    """got and want have the same shape and the same 64 bits in every entry; else name the first entry that differs."""
    got, want = np.ascontiguousarray(got, dtype=np.float64), np.ascontiguousarray(want, dtype=np.float64)
    assert got.shape == want.shape, f"{what}: shape {got.shape} != {want.shape} (sim)"
    differ = got.view(np.uint64) != want.view(np.uint64)
    if differ.any():
        r, c = np.argwhere(differ)[0]
        name = columns[c] if c < len(columns) else f"column {c}"
        raise AssertionError(f"{what}: {int(differ.sum())} entries differ from sim; the first, row {r} {name}: "
                             f"{got[r, c]!r} != {want[r, c]!r} (sim)")


def assert_equals_sim(got, sim) -> None:
    """`got` equals `sim` to the last bit. Either both are run directories (trajectory.csv: the header, the shape and
    every column of every row, then the file byte for byte) or both are Recorders of the same scenario (every
    agent's rows, the unwritten rows included, and the tick count)."""
    if isinstance(got, (str, Path)):
        (head, a), (head_sim, b) = trajectory(got), trajectory(sim)
        assert head == head_sim, f"columns {head} != {head_sim} (sim)"
        assert len(b) > 0, f"{sim}: sim recorded no row"
        assert_bits_equal(a, b, head, str(got))
        assert (Path(got) / "trajectory.csv").read_bytes() == (Path(sim) / "trajectory.csv").read_bytes()
        return
    assert got.ids == sim.ids and got.count == sim.count, (got.ids, got.count, sim.ids, sim.count)
    assert sim.count > 0, "sim recorded no tick"
    columns = got.header()[2:]  # trajectory.csv's columns after t and agent
    for i in sim.ids:
        assert_bits_equal(got.rows[i], sim.rows[i], columns, f"agent {i}")
    assert_bits_equal(got.t[None, :], sim.t[None, :], ["t"], "t")
