"""A disk cache for results that are pure functions of their inputs (designs, built solvers).

Entries live in $TUBEMPC_CACHE (default ~/.cache/tubempc) under the SHA-256 of everything they
depend on, and are written atomically (a temporary file renamed), so concurrent processes that
build the same entry agree.  Set TUBEMPC_CACHE=off to disable it.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path


def directory() -> Path | None:
    d = os.environ.get("TUBEMPC_CACHE")
    if d == "off":
        return None
    return Path(d) if d else Path.home() / ".cache" / "tubempc"


def key(*parts: bytes | str) -> str:
    h = hashlib.sha256()
    for p in parts:
        b = p.encode() if isinstance(p, str) else p
        h.update(len(b).to_bytes(8, "little"))
        h.update(b)
    return h.hexdigest()[:32]


def path(name: str) -> Path | None:
    d = directory()
    return None if d is None else d / name


def load(name: str) -> bytes | None:
    p = path(name)
    try:
        return p.read_bytes() if p is not None else None
    except OSError:
        return None


def store(name: str, data: bytes) -> None:
    """Best effort: a cache that cannot be written is just not used."""
    p = path(name)
    if p is None:
        return
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        part = p.with_name(f"{p.name}.{os.getpid()}.part")
        part.write_bytes(data)
        part.replace(p)
    except OSError:
        pass
