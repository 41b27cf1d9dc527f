"""A disk cache for results that are pure functions of their inputs (designs, built solvers).

Entries live in $TUBEMPC_CACHE (default ~/.cache/tubempc) under the SHA-256 of everything they
depend on, and are written atomically (a temporary file renamed), so concurrent processes that
build the same entry agree.  Set TUBEMPC_CACHE=off to disable it.  When a write takes the folder
over $TUBEMPC_CACHE_MB (default 256) megabytes, the least recently modified entries go until it is
under three quarters of that.
"""
from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path


def directory() -> Path | None:
    d = os.environ.get("TUBEMPC_CACHE")
    if d == "off":
        return None
    return Path(d) if d else Path.home() / ".cache" / "tubempc"


def lib_dir() -> Path:
    """Where built libraries go: the cache, or a temporary folder of this user's when it is off."""
    return directory() or Path(tempfile.gettempdir()) / f"tubempc-{os.getuid()}"


def compiler() -> str | None:
    """The C compiler ($CC, default gcc) if it can be found."""
    cc = os.environ.get("CC", "gcc")
    return cc if shutil.which(cc) else None


def build_c(source: Path, flags: list[str], name: str) -> Path | str:
    """A small C source compiled once into lib_dir() as `name`-<key>.so (its path), keyed by its bytes, the compiler
    and the flags; else why not, in a line (no compiler, a failed build)."""
    cc = os.environ.get("CC", "gcc")
    try:
        lib = lib_dir() / f"{name}-{key(source.read_bytes(), cc, ' '.join(flags))}.so"
        if lib.exists():
            return lib
        if compiler() is None:
            return f"no C compiler '{cc}'"
        lib.parent.mkdir(parents=True, exist_ok=True)
        part = lib.with_name(f"{lib.name}.{os.getpid()}.part")
        r = subprocess.run([cc, *flags, str(source), "-o", str(part)], stdout=subprocess.DEVNULL,
                           stderr=subprocess.PIPE, timeout=60)
        if r.returncode:
            part.unlink(missing_ok=True)
            return f"'{cc}' failed: " + " ".join(r.stderr.decode(errors="replace").split())[:300]
        part.replace(lib)  # atomic: concurrent builds agree
        return lib
    except (OSError, subprocess.SubprocessError) as exc:
        return str(exc)


def load_c(source: Path, flags: list[str], name: str, off: str, fallback: str, log: logging.Logger,
           loader=ctypes.CDLL):
    """`build_c`'s library loaded (by ctypes.CDLL, or PyDLL to keep the GIL held); None where the environment
    variable `off` is "python", on a big-endian host, or where it cannot be built or loaded: then `fallback` (what
    runs instead) and the reason are one line of `log` at info level."""
    if os.environ.get(off) == "python" or sys.byteorder != "little":
        return None
    lib = build_c(source, flags, name)
    try:
        if isinstance(lib, str):
            raise OSError(lib)
        return loader(str(lib))
    except OSError as exc:
        log.info("%s: %s", fallback, exc)
        return None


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
        return
    trim(p.parent)


def trim(d: Path, limit_mb: float | None = None) -> None:
    """Evict the oldest entries (by modification time) once the folder exceeds the limit."""
    limit = float(os.environ.get("TUBEMPC_CACHE_MB", 256) if limit_mb is None else limit_mb) * 1e6
    try:
        entries = [(e.stat().st_mtime, e.stat().st_size, Path(e.path)) for e in os.scandir(d) if e.is_file()]
    except OSError:
        return
    total = sum(size for _, size, _ in entries)
    if total <= limit:
        return
    for _, size, path in sorted(entries):
        if total <= 0.75 * limit:
            break
        try:
            path.unlink()
            total -= size
        except OSError:
            pass
