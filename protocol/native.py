"""Payloads scanned by their template in C: protocol/scan.c, compiled once per cache (`cache.build_c`), called
through ctypes by the agents' feedback tick (agents/tick.py) and the plant's common Commands.

`Template.scan` in C: the same checks (the fixed bytes equal, canonical ints, finite floats and values), the same
values (ints, and floats copied from the payload), None where the Python path decides. Without a compiler, with
TUBEMPC_TICK=python, or on a big-endian host, `library()` is None and the callers scan in Python.
"""
from __future__ import annotations

import ctypes
import functools
import logging
import struct
from pathlib import Path

import numpy as np

from tubempc.problem import cache

log = logging.getLogger("tubempc")
SOURCE = Path(__file__).with_name("scan.c")
FLAGS = ["-O2", "-shared", "-fPIC", "-fno-fast-math"]
KINDS = {"i": 0, "f": 1, "a": 2, "g": 3}
_P, _I = ctypes.c_void_p, ctypes.c_int64


@functools.cache
def library() -> ctypes.CDLL | None:
    """scan.c built and loaded; None, with the reason in the log, where that cannot be."""
    dll = cache.load_c(SOURCE, FLAGS, "scan", "TUBEMPC_TICK", "payloads are scanned in Python", log)
    if dll is None:
        return None
    dll.tk_scan.restype = _I
    dll.tk_scan.argtypes = [ctypes.c_char_p, ctypes.c_char_p, _I, _P, _P, _I]
    return dll


def program(template, sources: dict | None = None) -> bytes | None:
    """A template as scan.c reads it; sources: each varying field's source for agents/tick.c's tk_answer (None:
    scan only). None for a template that has a field it does not take (tk_answer: a float >= 0, or an array of
    more than one dimension)."""
    out = [struct.pack("<I", len(template.parts))]
    for before, name, kind, extra in template.parts:
        src = 0 if sources is None else sources.get(name)
        if src is None or kind not in KINDS or (sources is not None and (kind == "g" or kind == "a" and
                                                                          len(extra[0]) != 1)):
            return None
        out += [struct.pack("<I", len(before)), before, struct.pack("<BBI", KINDS[kind], src,
                                                                    extra[1] if kind == "a" else 0)]
    out += [struct.pack("<I", len(template.tail)), template.tail]
    return b"".join(out)


def layout(template) -> tuple[dict, int, int]:
    """Where scan.c puts each varying field of a template: name -> ("i", index) among the ints or ("f", start,
    count) among the floats; and how many ints and floats it reads."""
    at, ni, nf = {}, 0, 0
    for _, name, kind, extra in template.parts:
        if kind == "i":
            at[name], ni = ("i", ni), ni + 1
        else:
            count = 1 if kind in ("f", "g") else extra[1]
            at[name], nf = ("f", nf, count), nf + count
    return at, ni, nf


class Scanner:
    """One template's program and the buffers of its scans (one caller at a time): `scan(data)` is
    (ints, floats), views of the buffers valid until the next scan, or None where the Python path decides."""

    def __init__(self, lib: ctypes.CDLL, template, prog: bytes):
        self.prog = prog
        self.at, nints, self.nfloats = layout(template)  # each varying field where scan puts it
        self.ints = np.zeros(max(nints, 1), dtype=np.int64)
        self.floats = np.zeros(max(self.nfloats, 1))
        self._scan, self._ia, self._fa = lib.tk_scan, self.ints.ctypes.data, self.floats.ctypes.data

    @classmethod
    def of(cls, template) -> "Scanner | None":
        lib = library()
        prog = None if lib is None or template is None else program(template)
        return None if prog is None else cls(lib, template, prog)

    def scan(self, data: bytes) -> tuple[np.ndarray, np.ndarray] | None:
        if self._scan(self.prog, data, len(data), self._ia, self._fa, self.nfloats) < 0:
            return None
        return self.ints, self.floats
