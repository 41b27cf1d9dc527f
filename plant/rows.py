"""trajectory.csv's rows in C: plant/rows.c, compiled once per cache, called through ctypes by the recorder.

A float's repr is most of the cost of writing the trajectory (~750 ns of CPython each; 0.88 ms of the plant's CPU a
tick at 100 agents, bench/bench_rows.py). rows.c writes the same text, Python's shortest round-trip repr, in ~95 ns
(tests/test_rows.py holds it to repr on ~600,000 values of every kind). Without a compiler, or with TUBEMPC_ROWS=python,
`Rows.render` returns None and the recorder formats in Python.
"""
from __future__ import annotations

import ctypes
import functools
import logging
from pathlib import Path

import numpy as np

from tubempc.problem import cache

log = logging.getLogger("tubempc.plant")
SOURCE = Path(__file__).with_name("rows.c")
FLAGS = ["-O2", "-shared", "-fPIC", "-fno-fast-math"]
FLOAT = 33  # bytes a float's text takes at most, with its comma
_P, _I = ctypes.c_void_p, ctypes.c_int64


@functools.cache
def _library() -> ctypes.PyDLL | None:
    dll = cache.load_c(SOURCE, FLAGS, "rows", "TUBEMPC_ROWS", "trajectory.csv is formatted in Python", log,
                       ctypes.PyDLL)  # the GIL held: rows.c calls CPython's repr for the values it does not write
    if dll is None:
        return None
    dll.tr_rows.restype = dll.tr_floats.restype = _I
    dll.tr_rows.argtypes = [_P, _P, _P, _I, _I, _I, _P]
    dll.tr_floats.argtypes = [_P, _I, _P]
    return dll


class Rows:
    """One writer's rows.c, with the buffer its calls share (one recorder's)."""

    def __init__(self):
        self.lib, self.buf = _library(), np.zeros(0, dtype=np.uint8)

    def _out(self, size: int) -> np.ndarray:
        if self.buf.size < size:
            self.buf = np.empty(max(size, 2 * self.buf.size), dtype=np.uint8)
        return self.buf

    def render(self, t: np.ndarray, data: np.ndarray, ids: np.ndarray) -> str | None:
        """The rows "%r,%d," + width "%r" + "\\r\\n" of ticks t (ticks,), data (ticks, agents, width) and ids
        (agents,) int64; None where rows.c is not there."""
        if self.lib is None:
            return None
        t, data = np.ascontiguousarray(t, dtype=np.float64), np.ascontiguousarray(data, dtype=np.float64)
        ids = np.ascontiguousarray(ids, dtype=np.int64)
        ticks, agents, width = data.shape
        if t.shape != (ticks,) or ids.shape != (agents,):
            raise ValueError(f"rows of {t.shape} ticks and {ids.shape} ids for data of shape {data.shape}")
        out = self._out(ticks * agents * (FLOAT * (width + 1) + 24))
        n = self.lib.tr_rows(t.ctypes.data, data.ctypes.data, ids.ctypes.data, ticks, agents, width,
                             out.ctypes.data)
        return None if n < 0 else out[:n].tobytes().decode("ascii")

    def floats(self, v: np.ndarray) -> str | None:
        """The floats of v as ",".join(map(repr, v)) writes them; None where rows.c is not there."""
        if self.lib is None:
            return None
        v = np.ascontiguousarray(v, dtype=np.float64).ravel()
        out = self._out(FLOAT * v.size + 1)
        n = self.lib.tr_floats(v.ctypes.data, v.size, out.ctypes.data)
        return None if n < 0 else out[:n].tobytes().decode("ascii")
