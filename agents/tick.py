"""The common feedback tick in C: agents/tick.c, compiled once per cache by the system compiler, called through
ctypes from `agents.session.quick_commands`.

In a realtime run the feedback tick wakes an agent process whose caches the other processes have emptied; there
each line of Python costs several times what it costs warm (BENCHMARKS.md, "The tick in C"). So the whole tick is
one C call (`tk_tick`): it scans the States (protocol/scan.c, `protocol.native`), makes every hosted session's
checks of `AgentSession.quick` on the session's row (`AgentSession._row`: what those checks read, kept by the
session where it changes, armed again in Python after a change), computes eq. (15) and renders the Commands: the
same bytes and the same bookkeeping as the Python path (tests/test_sessions.py). Without a compiler, with
TUBEMPC_TICK=python, or for a template it does not take, the Python path answers.
"""
from __future__ import annotations

import ctypes
import functools
import logging
from pathlib import Path

import numpy as np

from tubempc.problem import cache
from tubempc.protocol import native
from tubempc.protocol.native import layout, program

log = logging.getLogger("tubempc.agent")
SOURCE = Path(__file__).with_name("tick.c")
FLAGS = ["-O2", "-shared", "-fPIC", "-ffp-contract=off", "-fno-fast-math"]  # no fused multiply-add: eq. (15)'s bits
SOURCES = {"tick": 0, "u": 1, "x_bar": 2, "u_bar": 3}  # tk_answer's fields of a Commands
_P = ctypes.c_void_p
_I = ctypes.c_int64


@functools.cache
def _library() -> ctypes.CDLL | None:
    """tick.c compiled (beside the solver libraries, `cache.build_c`) and loaded; None, with the reason in the log,
    where that cannot be (no compiler, a failed build, TUBEMPC_TICK=python, a big-endian host)."""
    lib = cache.load_c(SOURCE, FLAGS, "tick", "TUBEMPC_TICK", "the feedback tick runs in Python", log)
    return None if lib is None else _bind(lib)


def _bind(lib: ctypes.CDLL) -> ctypes.CDLL:
    lib.tk_tick.restype = _I
    lib.tk_tick.argtypes = [_P, ctypes.c_char_p, _I]
    return lib


# tk_tick's context (tick.c's C_* indices)
(C_SCAN, C_SPROG, C_CPROG, C_INTS, C_FLOATS, C_FCAP, C_NS, C_META, C_ROWS, C_PLANS, C_K, C_OUT, C_CAP, C_TICK_AT,
 C_RUN, C_STARTS, C_SIZE) = range(17)
INT64 = (-2 ** 63, 2 ** 63)  # what a row or the context holds (a run id outside: the full path)


class Tick:
    """One agent process's C tick: the programs of the current States and Commands templates, the hosted
    sessions' rows, the buffers, and `ctx`, the context `tk_tick` reads them through (`quick_commands` uses it;
    one feedback handler at a time, under the host's lock)."""

    def __init__(self, lib: ctypes.CDLL, scan: ctypes.CDLL, cap: int = 65536 + 64):
        self.tick = lib.tk_tick
        self._scan_at = ctypes.cast(scan.tk_scan, ctypes.c_void_p).value  # tk_tick calls protocol/scan.c's tk_scan
        self.st = self.ct = self.sprog = self.cprog = None
        self.ids: tuple = ()
        self.fcap = 4096
        self.floats = np.zeros(self.fcap)
        self.ints = np.zeros(64, dtype=np.int64)
        self.out = np.zeros(cap // 8 + 1)
        self.cap = cap
        self.addr = (self.floats.ctypes.data, self.ints.ctypes.data, self.out.ctypes.data)
        self.meta = self.plans = self.k = self.addr3 = self.rows = None
        self.ctx = np.zeros(C_SIZE, dtype=np.int64)
        self.ctx_at = self.ctx.ctypes.data
        self.tick_at = self.x_at = 0
        self._refused: tuple = (None, None, 0)  # the templates and host size bind last refused

    def bind(self, st, ct, sessions) -> bool:
        """Programs and tables for this States template, Commands template and hosted sessions; False where the
        C path does not apply."""
        if self._refused[0] is st and self._refused[1] is ct and self._refused[2] == len(sessions):
            return False  # asked already: not tried again each tick
        self.st = self.ct = None
        self._refused = (st, ct, len(sessions))
        sprog, cprog = program(st), program(ct, SOURCES)
        at, ints, floats = layout(st)
        if sprog is None or cprog is None or at.get("tick", ("f",))[0] != "i" or at.get("x", ("i",))[0] != "f" \
                or ints > len(self.ints) or floats > self.fcap:
            return False
        self.tick_at, self.x_at = at["tick"][1], at["x"][1]
        ids, run_id = tuple(s.id for s in sessions), st.fixed["run_id"]
        if set(ids) & set(st.fixed["lost"]) or ct.fixed["run_id"] != run_id or ct.fixed["ids"] != ids \
                or not INT64[0] <= run_id < INT64[1]:
            return False  # AgentSession.quick's checks that hold for the whole template: the full path decides
        meta = []
        for s in sessions:
            a, b = s._offset
            n, m = b - a, s.ctrl.m
            if m > n:
                return False
            meta += [self.x_at + a, n, m, s.ctrl.rate]
        self.meta = np.array(meta, dtype=np.int64)
        self.plans = (ctypes.c_void_p * len(sessions))()
        self.k = np.array([float(s.ctrl.k) for s in sessions])
        self.addr3 = (self.meta.ctypes.data, ctypes.addressof(self.plans), self.k.ctypes.data)
        self.rows = (ctypes.c_void_p * len(sessions))(*[s._row.ctypes.data for s in sessions])
        self._rows_of = [s._row for s in sessions]  # kept alive while the context points at them
        c = self.ctx
        c[:] = 0
        c[C_SCAN], c[C_SPROG], c[C_CPROG] = self._scan_at, _address(sprog), _address(cprog)
        c[C_INTS], c[C_FLOATS], c[C_FCAP] = self.addr[1], self.addr[0], self.fcap
        c[C_NS], c[C_META], c[C_ROWS], c[C_PLANS] = len(sessions), self.addr3[0], ctypes.addressof(self.rows), \
            self.addr3[1]
        c[C_K], c[C_OUT], c[C_CAP], c[C_TICK_AT], c[C_RUN] = self.addr3[2], self.addr[2], self.cap, self.tick_at, run_id
        self.sprog, self.cprog, self.st, self.ct = sprog, cprog, st, ct
        self.ids = ids
        self._refused = (None, None, 0)
        return True


def _address(prog) -> int:
    """The address of a program's bytes (protocol.native.program: kept by its template, so alive while bound)."""
    return ctypes.cast(ctypes.c_char_p(prog), ctypes.c_void_p).value


def make() -> Tick | None:
    lib, scan = _library(), native.library()
    return Tick(lib, scan) if lib is not None and scan is not None else None
