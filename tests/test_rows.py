"""trajectory.csv's rows in C (plant/rows.c): the text Python's repr writes, for every kind of float."""
from __future__ import annotations

import numpy as np
import pytest

from tubempc.plant.recorder import Recorder
from tubempc.plant.rows import Rows
from tubempc.problem import cache, scenario
from tubempc.problem.tube import design

from harness.cli import PAPER


@pytest.fixture(scope="module")
def rows() -> Rows:
    if cache.compiler() is None:
        pytest.skip("no C compiler here: trajectory.csv is formatted in Python")
    r = Rows()
    assert r.lib is not None, "a compiler is here, and plant/rows.c did not build"
    return r


@pytest.fixture(scope="module")
def paper():
    scn = scenario.load(PAPER)
    return scn, design(scn)


def _values(rng) -> np.ndarray:
    k = 200_000
    bits = rng.integers(0, 2**64, k, dtype=np.uint64, endpoint=False)  # every exponent and sign
    scaled = (rng.random(k) - 0.5) * 10.0 ** rng.integers(-17, 19, k)  # across the exact range's edges
    rounded = np.array([round(float(a), int(d)) for a, d in zip(rng.random(k // 4) * 100, rng.integers(0, 9, k // 4))])
    two = np.ldexp(1.0, rng.integers(-75, 60, k // 4)) * (1 + rng.integers(-3, 4, k // 4) * 2.0**-52)  # gaps halve
    ten = 10.0 ** rng.integers(-7, 18, k // 4)
    ten = np.nextafter(ten, ten * rng.choice([-1.0, 1.0], k // 4) * 2)  # next to powers of ten
    ties = rng.integers(10**15, 10**16, k // 4) * 10 + 5  # decimals one digit longer than 16, ending in 5
    ties = ties / 10.0 ** rng.integers(1, 22, k // 4)
    special = np.array([0.0, -0.0, np.nan, -np.nan, np.inf, -np.inf, 5e-324, -5e-324, 2.2250738585072014e-308,
                        1.7976931348623157e308, 1e-5, np.nextafter(1e-5, 0), 1e-15, np.nextafter(1e-15, 0), 2.0**55,
                        np.nextafter(2.0**55, 0), 1e15, 1e16, 1e17, 9999999999999998.0, 0.1, 0.3, 1 / 3, 2 / 3, 0.5,
                        2.5, 1e-4, 4.35, 100.0])
    return np.concatenate([bits.view(np.float64), scaled, rounded, two, ten, ties, special])


def test_rows_c_writes_each_float_as_repr_does(rows):
    v = _values(np.random.default_rng(20261218))
    got = rows.floats(v)
    want = ",".join(map(repr, v.tolist()))
    if got != want:
        bad = next((g, w) for g, w in zip(got.split(","), want.split(",")) if g != w)
        pytest.fail(f"rows.c wrote {bad[0]!r} for {bad[1]!r}")


def test_the_recorders_c_rows_are_its_python_rows(rows, paper, tmp_path):
    """The recorder's CSV, flushed in blocks, byte for byte with and without rows.c."""
    scn, d = paper
    out = {}
    for path in ("c", "python"):
        rng, rec = np.random.default_rng(7), Recorder(scn, d)
        if path == "python":
            rec.rows_c.lib = None
        rec.stream(tmp_path / path)
        for tick in range(25):
            A, scale = len(scn.ids), rng.choice([1e-12, 1e-3, 1.0, 1e6, 1e300])
            x, x_bar, w = ((rng.random(rec.n * A) - 0.5) * scale for _ in range(3))
            u_bar = np.full(rec.m * A, np.nan if tick % 3 == 0 else -0.0)
            rec.record_arrays(tick, tick * 0.01, x, x_bar, u_bar, rng.random(rec.m * A) - 0.5, w)
            if tick % 7 == 0:
                rec.flush()
        rec.flush()
        rec._files[0].close()
        rec._files[2].close()
        out[path] = (tmp_path / path / "trajectory.csv").read_bytes()
    assert out["c"] == out["python"] and out["c"].count(b"\r\n") == 1 + 25 * len(scn.ids)
