"""The compiled path: casadi's generated C code of a solver or function, compiled by the system
compiler into a cached shared library and called through ctypes on preallocated buffers.

The C generation, the compiler runs (in the background, atomically moved into place), the edits
to the generated SQP loop, and the ctypes bindings; agents/ocp.py holds the OCP formulation.
"""
from __future__ import annotations

import os
import subprocess
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

from tubempc.problem import cache

CC_FLAGS = ["-O3", "-shared", "-fPIC", "-DCASADI_MAX_NUM_THREADS=256"]  # one memory per OCP of a process


def nlp_key(nlp: dict, plugin: str, opts: dict) -> str:
    """The cache key of a solver of `nlp`: its serialized expression graph, the method, the flags, casadi."""
    fn = ca.Function("nlp", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]])
    return cache.key(fn.serialize(), repr((plugin, opts, CC_FLAGS, ca.__version__)))


def _lib_dir() -> Path:
    return cache.directory() or Path(tempfile.gettempdir()) / f"tubempc-{os.getuid()}"


def _compile(code: str, lib: Path):
    """Start the system compiler on `code` in the background; returns the function that waits for
    it and moves the library into place (atomically: concurrent builds of the same problem agree).
    The compilers of several OCPs built one after the other thus run in parallel."""
    if lib in _COMPILING:  # the same function of another OCP of this process: one compiler run
        return _COMPILING[lib]
    cc = os.environ.get("CC", "gcc")
    tag = f"{os.getpid()}-{len(_COMPILING)}"
    src = lib.with_name(f"{lib.stem}.{tag}.c")
    part = lib.with_name(f"{lib.stem}.{tag}.so")
    src.write_text(code)
    try:
        proc = subprocess.Popen([cc, *CC_FLAGS, str(src), "-o", str(part), "-lm"], stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE)
    except OSError as exc:
        src.unlink(missing_ok=True)
        raise RuntimeError(f"cannot run the C compiler '{cc}': {exc}") from None

    def finish() -> None:
        if proc.returncode is not None and lib.exists():
            return
        _, err = proc.communicate()
        src.unlink(missing_ok=True)
        if proc.returncode:
            raise RuntimeError(f"'{cc}' failed on {src.name}: {err.decode(errors='replace')[:500]}")
        part.replace(lib)
    _COMPILING[lib] = finish
    return finish


_COMPILING: dict[Path, object] = {}  # library -> its compiler's finish(), this process

# The generated SQP loop keeps its iteration counter and exit reason in locals; these edits copy
# them into two exported globals (the only change to casadi's code).  Each pattern must match.
_SQP_PATCHES = (
    (r"(casadi_int iter_count=0, ls_iter=0;)", r"\1 tubempc_iter_count = 0; tubempc_status = 0;"),
    (r"(iter_count\+\+;)", r"\1 tubempc_iter_count = iter_count;"),
    (r"if \((iter_count >= 0 && pr_inf < [^)]*)\) break;", r"if (\1) { tubempc_status = 1; break; }"),
    (r"if \((iter_count >= \d+)\) break;", r"if (\1) { tubempc_status = 2; break; }"),
    (r"if \((iter_count >= 1 && [^)]*dx_norminf <= [^)]*)\) break;", r"if (\1) { tubempc_status = 3; break; }"),
)
_SQP_STATUS = {0: "Unknown", 1: "Solve_Succeeded", 2: "Maximum_Iterations_Exceeded",
               3: "Search_Direction_Becomes_Too_Small"}


def _instrument(code: str) -> str:
    import re
    for pat, rep in _SQP_PATCHES:
        code, k = re.subn(pat, rep, code)
        if not k:
            raise RuntimeError(f"casadi {ca.__version__} generated an SQP loop this project cannot "
                               f"instrument (no match for {pat!r}); use solver 'sqpmethod'")
    return "long long int tubempc_iter_count = 0;\nint tubempc_status = 0;\n" + code


def _generate(lib_path: Path, make, edit=None):
    """None if the library is cached, else start compiling casadi's code of make() (see _compile)."""
    if lib_path.exists():
        return None
    lib_path.parent.mkdir(parents=True, exist_ok=True)
    fn = make()
    cg = ca.CodeGenerator(f"{fn.name()}.c", {"with_header": False})
    cg.add(fn)
    code = cg.dump()
    return _compile(edit(code) if edit else code, lib_path)


class _Compiled:
    """A library compiled from casadi's generated code, called through ctypes on preallocated buffers."""

    _pending = None

    def _prepare(self, lib_path: Path, name: str, outs: list[np.ndarray], finish=None) -> None:
        """Bind the library now, or, while its compiler still runs, at the first call."""
        if finish is None:
            self._bind(lib_path, name, outs)
        else:
            self._pending = (lib_path, name, outs, finish)

    def _after_bind(self, lib) -> None:
        pass

    def _bind(self, lib_path: Path, name: str, outs: list[np.ndarray]) -> None:
        import ctypes
        lib = ctypes.CDLL(str(lib_path))
        sizes = [ctypes.c_longlong() for _ in range(4)]
        getattr(lib, f"{name}_work")(*[ctypes.byref(v) for v in sizes])
        n_arg, n_res, n_iw, n_w = (v.value for v in sizes)
        getattr(lib, f"{name}_incref")()
        self._mem = getattr(lib, f"{name}_checkout")()
        if self._mem < 0:
            raise RuntimeError(f"{lib_path}: no free memory for '{name}' (more than 256 copies in one process)")
        self._lib, self._fn, self._out = lib, getattr(lib, name), outs
        self._iw, self._w = np.zeros(max(n_iw, 1), dtype=np.int64), np.zeros(max(n_w, 1))
        self._argv = (ctypes.c_void_p * max(n_arg, 8))()
        self._resv = (ctypes.c_void_p * max(n_res, len(outs)))()
        for i, o in enumerate(outs):
            self._resv[i] = o.ctypes.data
        self._iw_p, self._w_p = self._iw.ctypes.data_as(ctypes.c_void_p), self._w.ctypes.data_as(ctypes.c_void_p)
        self._after_bind(lib)

    def _run(self, args: list[np.ndarray]) -> int:
        if self._pending is not None:
            lib_path, name, outs, finish = self._pending
            finish()
            self._pending = None
            self._bind(lib_path, name, outs)
        argv = self._argv
        for i, a in enumerate(args):
            argv[i] = a.ctypes.data if a.size else None
        return self._fn(argv, self._resv, self._iw_p, self._w_p, self._mem)


class CompiledSolver(_Compiled):
    """The whole SQP method (sqpmethod + qrqp: the loop, the QP solver, every function) as C code
    generated by casadi, compiled once by the system compiler and cached on disk under the hash of
    the NLP (its serialized expression graph), the options, the flags and the casadi version; called
    through ctypes on preallocated buffers, so a solve crosses from Python into C once.  Same
    interface as _CasadiSolver."""

    def __init__(self, name: str, plugin: str, nlp: dict, opts: dict):
        lib_path = _lib_dir() / f"sqp-{nlp_key(nlp, plugin, opts)}.so"
        finish = _generate(lib_path, lambda: ca.nlpsol(name, plugin, nlp, opts), _instrument)
        nx, ng, npar = nlp["x"].numel(), nlp["g"].numel(), nlp["p"].numel()
        self._ret = 0
        self._prepare(lib_path, name, [np.zeros(nx), np.zeros(1), np.zeros(ng), np.zeros(nx), np.zeros(ng),
                                       np.zeros(max(npar, 1))], finish)

    def _after_bind(self, lib) -> None:
        import ctypes
        self._iter = ctypes.c_longlong.in_dll(lib, "tubempc_iter_count")
        self._status = ctypes.c_int.in_dll(lib, "tubempc_status")

    def call(self, args: list[np.ndarray]) -> list[np.ndarray]:
        """args: x0, p, lbx, ubx, lbg, ubg, lam_x0, lam_g0 as C-contiguous float64 arrays."""
        self._ret = self._run(args)
        o = self._out
        return [o[0].copy(), o[2].copy(), o[3].copy(), o[4].copy()]

    def status(self) -> tuple[str, int]:
        if self._ret:
            return "Function_Evaluation_Failed", int(self._iter.value)
        return _SQP_STATUS.get(self._status.value, "Unknown"), int(self._iter.value)


class CompiledFunction(_Compiled):
    """A small casadi Function (dense inputs and outputs) compiled like CompiledSolver and called
    through ctypes: a few microseconds instead of casadi's Python call overhead (~17 us on the
    benchmark machine).  Called with numpy arrays, returns numpy arrays shaped like np.asarray(DM)."""

    def __init__(self, fn: ca.Function):
        name = fn.name()
        lib_path = _lib_dir() / f"fn-{cache.key(fn.serialize(), repr((CC_FLAGS, ca.__version__)))}.so"
        finish = _generate(lib_path, lambda: fn)
        self._prepare(lib_path, name, [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())], finish)
        self._shapes = [(fn.size1_out(i), fn.size2_out(i)) for i in range(fn.n_out())]

    @staticmethod
    def dense(fn: ca.Function) -> bool:
        return all(fn.sparsity_in(i).is_dense() for i in range(fn.n_in())) and \
            all(fn.sparsity_out(i).is_dense() for i in range(fn.n_out()))

    def __call__(self, *args):
        if self._run([np.ascontiguousarray(a, dtype=float) for a in args]):
            raise RuntimeError("compiled function failed")
        out = [o.reshape(sh, order="F").copy() for o, sh in zip(self._out, self._shapes)]
        return out[0] if len(out) == 1 else out
