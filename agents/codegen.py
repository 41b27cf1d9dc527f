"""The compiled path: casadi's generated C code of a solver or function, compiled by the system
compiler into a cached shared library and called through ctypes on preallocated buffers.

The C generation, the compiler runs (in the background, atomically moved into place), the edits
to the generated SQP loop, and the ctypes bindings; agents/ocp.py holds the OCP formulation.
"""
from __future__ import annotations

import fcntl
import functools
import logging
import operator
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import casadi as ca
import numpy as np

from tubempc.problem import cache
from tubempc.problem.cache import compiler, lib_dir as _lib_dir  # noqa: F401 - codegen's names for them

log = logging.getLogger("tubempc.solver")
_reshape = np.ndarray.reshape
GENERATION = 4  # of the edits to the generated SQP code (in the library name): 2 = tubempc_violation, 4 = tubempc_solve
BACKGROUND = "TUBEMPC_COMPILE"  # "off": the default solver starts no compiler (libraries already cached are used)
NICE = 19  # the background compiler's niceness: it must not delay a solve or a feedback tick
STALE_S = 900.0  # a lock older than this is a compiler that died (where flock cannot tell): taken over
YOUNG_S = 2.0  # a lock this young is held: its compiler may not have locked it yet


def held(lock: Path) -> bool:
    """A compiler holds `lock`: its process holds an flock on it for its whole life, and the kernel drops that
    however the process ends (a SIGKILL, an OOM kill), so a lock file left behind is seen as stale at once."""
    try:
        fd = os.open(lock, os.O_RDONLY)
    except OSError:
        return False
    try:
        if time.time() - os.fstat(fd).st_mtime < YOUNG_S:
            return True
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        return False
    except BlockingIOError:
        return True
    except OSError:  # no flock here (some network file systems): by its age
        return time.time() - os.fstat(fd).st_mtime < STALE_S
    finally:
        os.close(fd)
CC_FLAGS = ["-shared", "-fPIC", "-DCASADI_MAX_NUM_THREADS=256"]  # one memory per OCP of a process
# The optimisation level of each translation unit (see _units): the SQP loop, qrqp and the convexification (loops
# over sparse matrices: they gain from -O3) and casadi's straight-line expression functions, 10-20k operations
# each, whose register allocation dominates gcc's time at -O2/-O3 (BENCHMARKS.md, "The build").  No -ffast-math,
# and x86-64's baseline has no FMA to contract into: every level computes the same IEEE operations in the same
# order, so the same bits (tests/test_compile.py).  TUBEMPC_CC_OPT="DRIVER,EXPR" overrides both (bench/bench_build.py).
OPT = tuple(os.environ.get("TUBEMPC_CC_OPT", "-O3,-O1").split(","))
UNIT_FLAGS = ["-fPIC", "-fno-semantic-interposition", "-pipe", "-DCASADI_MAX_NUM_THREADS=256"]


def _build_id() -> str:
    """What a library's bytes depend on beyond its casadi Function: the flags, the split, casadi's version."""
    return repr((CC_FLAGS, UNIT_FLAGS, OPT, SPLIT, ca.__version__))


def nlp_key(nlp: dict, plugin: str, opts: dict) -> str:
    """The cache key of a solver of `nlp`: its serialized expression graph, the method, the flags, casadi."""
    fn = ca.Function("nlp", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]])
    return cache.key(fn.serialize(), repr((plugin, opts)), _build_id())


SPLIT = 3  # the version of _units' split (in the library key)
_SIG = "(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem)"
_EXPR = re.compile(r"/\* nlp_\w+:\([^\n]*\*/\nstatic int (casadi_f\d+)" + re.escape(_SIG) + r" \{\n.*?\n\}\n",
                   re.S)
_DEF = re.compile(r"^[A-Za-z_][\w \*]*\bcasadi_\w+\([^;{}]*?\)\s*\{", re.M)  # a top-level function's start
_LEX = re.compile(r'"(?:\\.|[^"\\])*"|' + r"'(?:\\.|[^'\\])*'|/\*.*?\*/|//[^\n]*|[{}]", re.S)


def _functions(text: str) -> list[tuple[int, int, int]]:
    """(start, end of the signature, end) of each top-level function definition in text, by matching its braces
    (strings, characters and comments skipped)."""
    out, at = [], 0
    while (m := _DEF.search(text, at)) is not None:
        depth, end = 0, None
        for t in _LEX.finditer(text, m.end() - 1):
            tok = t.group(0)
            depth += {"{": 1, "}": -1}.get(tok, 0)
            if depth == 0:
                end = t.end()
                break
        if end is None:
            raise ValueError("unbalanced braces")
        out.append((m.start(), m.end() - 1, end))
        at = end
    return out


_HIDDEN = '__attribute__((visibility("hidden"))) '


def _units(code: str) -> list[tuple[str, str, str | None]]:
    """The generated file as translation units, (text, optimisation level, cache name of its object or None):
    - the runtime: casadi's helper functions (qrqp, the convexification, the BLAS-like loops), the same text for
      every OCP of a casadi version and solver options, so compiled once into a cached object, at OPT[0];
    - each of casadi's expression functions of the NLP (nlp_fg, nlp_jac_fg, nlp_hess_l: straight-line SX code)
      in a unit of its own, at OPT[1];
    - the rest (the SQP loop, the QP's sparsity, the memory, tubempc's glue), at OPT[0], with prototypes of the
      others.
    Every body moves as it is, text for text: the same operations (only casadi_sq, inlined, is copied into the
    expression units).  Anything unexpected in the layout: one unit, as casadi wrote it."""
    one = [(code, OPT[0], None)]
    if len(OPT) == 1:
        return one
    start = code.find("/* How to prefix internal symbols */")  # casadi's macros and includes, up to its first definition
    head_end = re.compile(r"^(?:void|int|casadi_real|casadi_int|struct) ", re.M).search(code, max(start, 0))
    rt_end = re.compile(r"^static ", re.M).search(code, head_end.start()) if head_end else None
    exprs = list(_EXPR.finditer(code))
    if start < 0 or rt_end is None or not exprs or rt_end.start() > exprs[0].start():
        return one
    head, helpers = code[start:head_end.start()], code[head_end.start():rt_end.start()]
    try:
        fns = _functions(helpers)
    except ValueError:
        return one
    protos, at = [], 0
    for a, sig, b in fns:  # the helpers' types, their functions declared
        protos += [helpers[at:a], _HIDDEN, helpers[a:sig].rstrip(), ";"]
        at = b
    protos = "".join(protos) + helpers[at:]
    if re.search(r"\)\s*\{", protos):
        return one  # a function _DEF did not recognise: its body would be compiled twice
    rt = head + helpers
    units = [(rt, OPT[0], f"rt-{cache.key(rt, repr((os.environ.get('CC', 'gcc'), UNIT_FLAGS, OPT[0])))}.o")]
    main, at = [code[:start], head, protos], rt_end.start()
    for m in exprs:
        body = m.group(0)
        inline = []
        for name in sorted(set(re.findall(r"\b(casadi_\w+)\(", body)) - {m.group(1)}):
            d = re.search(rf"^casadi_real {name}\(casadi_real x\) {{[^\n]*}}$", helpers, re.M)
            if d is None:  # only one-line scalar helpers (casadi_sq) are expected
                return one
            inline.append("static inline " + d.group(0))
        units.append((head + "\n".join(inline) + "\n" + body.replace("static int ", _HIDDEN + "int ", 1), OPT[1], None))
        main.append(code[at:m.start()] + _HIDDEN + f"int {m.group(1)}{_SIG};\n")
        at = m.end()
    return [("".join(main) + code[at:], OPT[0], None)] + units


def _compile(code: str, lib: Path) -> None:
    """Run the system compiler on `code`'s units (_units, in parallel; the runtime's object from the cache if it is
    there) into a private name, then move the library into place (atomically: a reader sees no library or a whole
    one, and concurrent builds agree)."""
    cc = os.environ.get("CC", "gcc")
    tag = f"{os.getpid()}"
    part = lib.with_name(f"{lib.stem}.{tag}.so")
    temp, objs, procs = [], [], []
    try:
        for k, (text, opt, kept) in enumerate(_units(code)):
            if kept is not None and (lib.parent / kept).exists():
                objs.append(lib.parent / kept)
                continue
            src, obj = lib.with_name(f"{lib.stem}.{tag}.{k}.c"), lib.with_name(f"{lib.stem}.{tag}.{k}.o")
            temp += [src, obj]
            objs.append(obj)
            src.write_text(text)
            hidden = ["-fvisibility=hidden"] if k else []  # only the main unit exports (casadi's API, tubempc_*)
            procs.append((src, obj, kept, subprocess.Popen([cc, opt, *UNIT_FLAGS, *hidden, "-c", str(src), "-o",
                                                            str(obj)], stdout=subprocess.DEVNULL,
                                                           stderr=subprocess.PIPE)))
        for src, obj, kept, p in procs:
            err = p.communicate()[1]
            if p.returncode:
                raise RuntimeError(f"'{cc}' failed on {src.name}: {err.decode(errors='replace')[:500]}")
        r = subprocess.run([cc, *CC_FLAGS, *map(str, objs), "-o", str(part), "-lm"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        if r.returncode:
            raise RuntimeError(f"'{cc}' failed to link {part.name}: {r.stderr.decode(errors='replace')[:500]}")
        for src, obj, kept, p in procs:  # the runtime's object kept for the next OCP (renamed: atomic)
            if kept is not None:
                obj.replace(lib.parent / kept)
    except OSError as exc:
        raise RuntimeError(f"cannot run the C compiler '{cc}': {exc}") from None
    finally:
        for f in temp:
            f.unlink(missing_ok=True)
    try:
        part.replace(lib)
    finally:
        part.unlink(missing_ok=True)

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


def _instrument(code: str, name: str) -> str:
    for pat, rep in _SQP_PATCHES:
        code, k = re.subn(pat, rep, code)
        if not k:
            raise RuntimeError(f"casadi {ca.__version__} generated an SQP loop this project cannot "
                               f"instrument (no match for {pat!r}); use solver 'sqpmethod'")
    return "long long int tubempc_iter_count = 0;\nint tubempc_status = 0;\n" + code + _VIOLATION + \
        _SOLVE.replace("SOLVER", name)


# The acceptance test of NominalOCP._attempt in C, on the solve's own argument and result arrays:
# max(lbx - x, x - ubx, lbg - g, g - ubg, 0), NaN if x or g is not finite (what ocp.violation computes).
_VIOLATION = """
CASADI_SYMBOL_EXPORT double tubempc_violation(const casadi_real** arg, casadi_real** res, long long int nx,
                                              long long int ng) {
  const casadi_real *x = res[0], *g = res[2], *lbx = arg[2], *ubx = arg[3], *lbg = arg[4], *ubg = arg[5];
  double v = 0.0, d;
  long long int i;
  for (i = 0; i < nx; ++i) {
    if (!isfinite(x[i])) return NAN;
    d = lbx[i] - x[i]; if (d > v) v = d;
    d = x[i] - ubx[i]; if (d > v) v = d;
  }
  for (i = 0; i < ng; ++i) {
    if (!isfinite(g[i])) return NAN;
    d = lbg[i] - g[i]; if (d > v) v = d;
    d = g[i] - ubg[i]; if (d > v) v = d;
  }
  return v;
}
"""

# One call per solve (CompiledSolver.solve): the solve, its acceptance test (tubempc_violation), the plan's arrays
# and the followers (compiled functions of slices of x, see Followers), into
# out = [x_bar | u_bar (res[0] gathered at xu, nx entries), per follower (1.0 if evaluated, its output),
#        violation, iterations, status, return code].
# A follower is called on its own argument and work arrays (pointers in its table row), its argument and result
# pointers set to the slices of x and its place in out for the call, then restored.
_SOLVE = """
typedef int (*tubempc_fn)(const casadi_real**, casadi_real**, casadi_int*, casadi_real*, int);
CASADI_SYMBOL_EXPORT int tubempc_solve(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w,
                                       int mem, long long int nx, long long int ng, const long long int* xu,
                                       long long int nf, const long long int* follow, casadi_real* out) {
  int ret = SOLVER(arg, res, iw, w, mem);
  long long int i, k;
  casadi_real* o = out + nx;
  for (i = 0; i < nx; ++i) out[i] = res[0][xu[i]];
  for (k = 0; k < nf; ++k) {
    const long long int* t = follow + FOLLOW_WIDTH * k;  /* fn, argv, resv, iw, w, mem, n_in, n_out, offsets */
    o[0] = 0.0;
    if (t[0]) {
      const casadi_real** a = (const casadi_real**) t[1];
      casadi_real** r = (casadi_real**) t[2];
      const casadi_real* keep_a[FOLLOW_IN];
      casadi_real* keep_r = r[0];
      for (i = 0; i < t[6]; ++i) { keep_a[i] = a[i]; a[i] = res[0] + t[8 + i]; }
      r[0] = o + 1;
      o[0] = ((tubempc_fn) t[0])(a, r, (casadi_int*) t[3], (casadi_real*) t[4], (int) t[5]) ? 0.0 : 1.0;
      for (i = 0; i < t[6]; ++i) a[i] = keep_a[i];
      r[0] = keep_r;
    }
    o += 1 + t[7];
  }
  o[0] = tubempc_violation(arg, res, nx, ng);
  o[1] = (casadi_real) tubempc_iter_count;
  o[2] = (casadi_real) tubempc_status;
  o[3] = (casadi_real) ret;
  return ret;
}
"""
FOLLOW_WIDTH, FOLLOW_IN = 12, 4  # a follower's table row: 8 numbers and at most 4 input offsets
_SOLVE = _SOLVE.replace("FOLLOW_WIDTH", str(FOLLOW_WIDTH)).replace("FOLLOW_IN", str(FOLLOW_IN))


def _code(fn: ca.Function, instrument: bool) -> str:
    cg = ca.CodeGenerator(f"{fn.name()}.c", {"with_header": False})
    cg.add(fn)
    code = cg.dump()
    return _instrument(code, fn.name()) if instrument else code


_SAID: set[str] = set()


def say_once(msg: str) -> None:
    """A warning in the log, once per process."""
    if msg not in _SAID:
        _SAID.add(msg)
        log.warning(msg)


def _nice_prefix() -> list[str]:
    """`nice -n 19` before the child's command: low priority from its first instruction, without a
    preexec_fn (with one, Popen forks and waits for the child, starved by its own niceness, to exec:
    measured 0.5 s per compiler started on a loaded machine).  The child stays in its parent's session,
    hence in its autogroup: niceness is relative within an autogroup, so the compiler yields to the run
    that started it, and gets the run's idle time.  (In a session of its own, at autogroup niceness 19 or
    SCHED_IDLE, it got no CPU second in 9 minutes on a machine kept busy by others; at autogroup niceness
    0 it would take as large a share as the whole run.)  Its own process group keeps a Ctrl-C of the run
    from killing it, so that the next run finds the library."""
    nice = shutil.which("nice")
    return [nice, "-n", str(NICE)] if nice else []


class _Batch:
    """One background compiler process (`python -m tubempc.agents.codegen`) and the libraries it compiles, one
    after the other: a process that hosts several OCPs starts one compiler, not one per library (each Popen of
    this process and each python + casadi start-up of a compiler cost the run its time)."""

    def __init__(self, jobs: list["Library"], nice: bool):
        self.err = jobs[0].path.with_name(f"{jobs[0].path.stem}.{os.getpid()}.err")
        argv = []
        for lib in jobs:
            argv += [str(lib._src), lib.str, "1" if lib._make[1] else "0", str(lib.lock), lib._kept or "-"]
        with open(self.err, "wb") as e:
            self.proc = subprocess.Popen([*(_nice_prefix() if nice else []), sys.executable, "-m",
                                          "tubempc.agents.codegen", *argv], stdin=subprocess.DEVNULL,
                                         stdout=subprocess.DEVNULL, stderr=e, process_group=0,
                                         pass_fds=tuple(lib._fd for lib in jobs),
                                         env={**os.environ, "TUBEMPC_COMPILE_PARENT": str(os.getpid()),
                                              "TUBEMPC_COMPILE_ERR": str(self.err)})
        self.text: list[str] | None = None
        self.jobs = jobs

    def finish(self) -> None:
        """Once every library of the batch is in place: the compiler reaped (it exits right after the last) and its
        stderr file removed."""
        if self.text is None and all(os.path.exists(lib.str) for lib in self.jobs):
            self.proc.wait()
            self.text = []
            self.err.unlink(missing_ok=True)

    def failed(self, lib: "Library") -> str | None:
        """Why lib was not made, once the compiler has exited without it (None while it runs)."""
        rc = self.proc.poll()
        if rc is None:
            return None
        if self.text is None:
            try:
                self.text = self.err.read_bytes().decode(errors="replace").strip().splitlines()
            except OSError:
                self.text = []
            self.err.unlink(missing_ok=True)
        mine = [ln for ln in self.text if ln.startswith(lib.path.name + ": ")]
        last = mine[-1][len(lib.path.name) + 2:] if mine else (self.text[-1] if self.text else f"exit {rc}")
        return f"compiler failed ({last})"


_QUEUE: list["Library"] = []  # libraries locked by this process, their compiler not started yet (see launch)
_QUEUE_LOCK = threading.Lock()
LAUNCH_S = 1.0  # the background compiler starts this long after the first library is wanted (or when one is waited for)


def launch() -> None:
    """Start one compiler for every queued library (if any), the waited-for ones at normal priority."""
    with _QUEUE_LOCK:
        jobs = [lib for lib in _QUEUE if lib.owner == os.getpid()]
        _QUEUE.clear()
        if not jobs:
            return
        jobs.sort(key=lambda lib: not lib._make[1])  # the solvers first: their switch gains the most
        for nice in (True, False):
            group = [lib for lib in jobs if lib._make[2] == nice]
            if not group:
                continue
            try:
                batch = _Batch(group, nice)
            except OSError as exc:  # no python to start: not compiled
                for lib in group:
                    lib.error = f"cannot start the compiler: {exc}"
                    lib.lock.unlink(missing_ok=True)
            else:
                for lib in group:
                    lib.batch = batch
            finally:
                for lib in group:
                    os.close(lib._fd)  # the compiler's copy keeps the flock
                    lib._fd = -1


def _launch_later() -> None:
    t = threading.Timer(LAUNCH_S, launch)
    t.daemon = True
    t.start()


class Library:
    """One shared library of the cache, compiled from a casadi Function by a background compiler process (_Batch)
    at low priority, so that the caller goes on solving.

    One compiler per library across processes and hosts sharing the cache: the first creates
    `LIB.lock` (O_EXCL) and compiles; the others wait for the file, which appears whole (the
    compiler writes a private name, then renames it).  `ready()` costs a stat until then."""

    def __init__(self, path: Path, fn: ca.Function, instrument: bool, start: bool = True, nice: bool = True,
                 source: Path | None = None):
        self.path, self.name, self.str = path, fn.name(), str(path)
        self.batch: _Batch | None = None
        self.owner, self.error, self.started = os.getpid(), None, False
        self.lock = path.with_name(path.name + ".lock")
        self._make = (fn, instrument, nice, source)
        if path.exists() or not start:  # not started: picked up when another process (`tubempc build`) makes it
            return
        cc = compiler()
        if cc is None:
            self.error = f"no C compiler ('{os.environ.get('CC', 'gcc')}' not found)"
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        lock, fd = self.lock, -1
        for _ in range(2):
            try:
                fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
                break
            except FileExistsError:
                if held(lock):
                    return  # another process compiles it
                lock.unlink(missing_ok=True)  # its compiler died: this process compiles it
        else:
            return
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # held here until the compiler starts, then by it
        except OSError:
            pass
        try:
            if source is not None and source.exists():  # the solver's cache entry (zlib): not serialized again
                self._src, self._kept = source, "z"
            else:
                self._src, self._kept = path.with_name(f"{path.stem}.{os.getpid()}.casadi"), ""
                self._src.write_text(fn.serialize())
        except OSError as exc:  # a cache that cannot be written: not compiled
            os.close(fd)
            lock.unlink(missing_ok=True)
            self.error = f"cannot start the compiler: {exc}"
            return
        self._fd, self.started = fd, True
        with _QUEUE_LOCK:
            first = not _QUEUE
            _QUEUE.append(self)
        if not nice:
            launch()  # waited for (sqpmethod-c, `tubempc build`): now
        elif first:
            _launch_later()

    def take_over(self) -> bool:
        """Compile it here, the compiler of another process having died without it (its lock is stale); True
        if this process now compiles it (or it is there)."""
        if self.ready() or self.started:
            return True
        fn, instrument, nice, source = self._make
        self.__init__(self.path, fn, instrument, True, nice, source)
        return self.started or self.ready()

    def ready(self) -> bool:
        if os.path.exists(self.str):
            if self.batch is not None and os.getpid() == self.owner:
                self.batch.finish()
                self.batch = None
            return True
        if self.error is None and self.batch is not None and os.getpid() == self.owner:
            self.error = self.batch.failed(self)
        return False

    def wait(self, poll_s: float = 0.05) -> None:
        """Until the library is in place (or raise RuntimeError with why it is not)."""
        if self.started and self.batch is None:
            launch()
        while not self.ready():
            if self.error is not None:
                raise RuntimeError(f"{self.path.name}: {self.error}")
            if self.batch is not None and os.getpid() == self.owner:
                try:
                    self.batch.proc.wait(poll_s)
                except subprocess.TimeoutExpired:
                    pass
            else:
                time.sleep(poll_s)
                if not held(self.lock) and not self.ready() and not self.take_over():  # its compiler died
                    self.error = self.error or "the compiler of another process failed"


_LIBRARIES: dict[Path, Library] = {}  # this process's libraries, shared by the OCPs that have the same one


def library(path: Path, fn: ca.Function, instrument: bool, start: bool = True, nice: bool = True,
            source: Path | None = None) -> Library:
    """The Library at `path`, being compiled from fn if it is not cached and `start`."""
    lib = _LIBRARIES.get(path)
    if lib is None or (start and not lib.started and lib.error is None and not lib.ready()):
        lib = _LIBRARIES[path] = Library(path, fn, instrument, start, nice, source)
    elif start and not nice and lib.started and lib.batch is None:
        launch()
    return lib


def compiling() -> int:
    """How many libraries this process queued or compiles that are not ready yet (none started by asking)."""
    return sum(1 for lib in list(_LIBRARIES.values()) if lib.started and lib.owner == os.getpid() and lib.error is None
               and not os.path.exists(lib.str))


def pending() -> list[Library]:
    """The libraries this process started compiling, or that another process compiles (its lock is there),
    that are not ready yet (for `tubempc build`); not those left uncompiled (TUBEMPC_COMPILE=off)."""
    launch()
    return [lib for lib in _LIBRARIES.values() if not lib.ready() and (lib.started or held(lib.lock))]


def compile_now(src: Path, lib: Path, instrument: bool, compressed: bool = False) -> None:
    """The child process: generate the C code of the serialized Function in `src` (a zlib cache entry
    if `compressed`), compile it into `lib`."""
    import zlib
    fn = ca.Function.deserialize(zlib.decompress(src.read_bytes()).decode() if compressed else src.read_text())
    _compile(_code(fn, instrument), lib)



class _Compiled:
    """A library compiled from casadi's generated code, called through ctypes on preallocated buffers."""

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
        self._last: list = [None] * max(n_arg, 8)  # the arrays whose addresses are in _argv
        self._resv = (ctypes.c_void_p * max(n_res, len(outs)))()
        for i, o in enumerate(outs):
            self._resv[i] = o.ctypes.data
        self._iw_p, self._w_p = self._iw.ctypes.data_as(ctypes.c_void_p), self._w.ctypes.data_as(ctypes.c_void_p)
        self._after_bind(lib)

    def _run(self, args: list[np.ndarray]) -> int:
        argv, last = self._argv, self._last
        for i, a in enumerate(args):
            if a is not last[i]:  # a new array: its address (the preallocated buffers keep theirs; held here)
                argv[i] = a.ctypes.data if a.size else None
                last[i] = a
        return self._fn(argv, self._resv, self._iw_p, self._w_p, self._mem)


class CompiledSolver(_Compiled):
    """The whole SQP method (sqpmethod + qrqp: the loop, the QP solver, every function) as C code
    generated by casadi from a built nlpsol, compiled by the system compiler (see Library); called
    through ctypes on preallocated buffers, so a solve crosses from Python into C once.  Same
    interface as ocp._CasadiSolver."""

    def __init__(self, lib: Library, fn: ca.Function, unpack: np.ndarray | None = None,
                 follow: "Followers | None" = None, blocks: list[tuple[int, ...]] | None = None):
        """unpack: the entries of x that are x_bar then u_bar (ocp.NominalOCP's layout; default: x as it is), and
        blocks: the shapes of its consecutive parts (default: one, (len(unpack),));
        follow: functions of x evaluated after each solve (see Followers)."""
        self._ret = 0
        nx, ng, n_p = fn.nnz_out(0), fn.nnz_out(2), fn.nnz_out(5)
        self._follow = follow or Followers([])
        nf = self._follow.size
        # every output in one buffer, in the result layout (see ocp.NominalOCP: x, g, lam_x, lam_g, a zero), then
        # tubempc_solve's (x_bar | u_bar, the followers, violation, iterations, status, return code), then f and
        # lam_p: a solve's results are one gather of its first 3 nx + 2 ng + 5 + nf entries (`_order`)
        self._n = 2 * nx + 2 * ng + 1
        self._flat = np.zeros(self._n + nx + nf + 4 + 1 + n_p)
        end = self._n + nx + nf + 4
        at = {0: 0, 2: nx, 3: nx + ng, 4: 2 * nx + ng, 1: end, 5: end + 1}
        self._unpack = np.ascontiguousarray(np.arange(nx) if unpack is None else unpack, dtype=np.int64)
        self._nx, self._ng = nx, ng
        self._bind(lib.path, lib.name, [self._flat[at[i]:at[i] + fn.nnz_out(i)] for i in range(6)])
        self._head = self._flat[:self._n]
        self._all = self._flat[:end]
        # the gathered copy: r, the unpack gather, each follower's output in row-major order, their flags, then
        # violation, iterations, status, return code (the flags and those four: one tolist); views of it: r, x,
        # lam_x, lam_g (_flat_parts), the unpack blocks and the followers, shaped (_parts, _follow_parts)
        self._flat_parts = (slice(0, self._n), slice(0, nx), slice(nx + ng, 2 * nx + ng),
                            slice(2 * nx + ng, 2 * nx + 2 * ng))
        self._parts, at_b = [], self._n
        for shape in blocks or [(nx,)]:
            size = int(np.prod(shape))
            self._parts.append((tuple(shape), slice(at_b, at_b + size)))
            at_b += size
        if at_b != self._n + nx:
            raise ValueError(f"blocks {blocks} of {at_b - self._n} entries for an unpack of {nx}")
        order, base, self._follow_parts = list(range(self._n + nx)), self._n + nx, []
        for (flag, a, _), (rows, cols) in zip(self._follow.at, self._follow.shapes):
            start = len(order)
            order += [base + a + i + j * rows for i in range(rows) for j in range(cols)]
            self._follow_parts.append(((rows, cols), slice(start, len(order))))
        order += [base + flag for flag, _, _ in self._follow.at] + list(range(end - 4, end))
        self._order = np.array(order, dtype=np.intp)
        self._tail = slice(-len(self._follow_parts) - 4, None)
        self._parts, self._follow_parts = tuple(zip(*self._parts)), tuple(zip(*self._follow_parts)) or ((), ())

    def _after_bind(self, lib) -> None:
        import ctypes
        self._iter = ctypes.c_longlong.in_dll(lib, "tubempc_iter_count")
        self._status = ctypes.c_int.in_dll(lib, "tubempc_status")
        viol = lib.tubempc_violation
        viol.restype = ctypes.c_double
        viol.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_longlong, ctypes.c_longlong]
        argv, resv, nx, ng = self._argv, self._resv, self._out[0].size, self._out[2].size

        def violation(args, w, g) -> float:
            """max bound violation of the last solve's x and g, NaN if not finite (computed in C)."""
            return viol(argv, resv, nx, ng)
        self.violation = violation
        glue = lib.tubempc_solve
        glue.restype = ctypes.c_int
        out = self._flat[self._n:].ctypes.data_as(ctypes.c_void_p)
        table = self._follow.table
        glue_args = (self._argv, self._resv, self._iw_p, self._w_p, ctypes.c_int(self._mem),
                     ctypes.c_longlong(self._nx), ctypes.c_longlong(self._ng),
                     self._unpack.ctypes.data_as(ctypes.c_void_p), ctypes.c_longlong(len(table)),
                     table.ctypes.data_as(ctypes.c_void_p) if table.size else None, out)
        self._solve_c = functools.partial(glue, *glue_args)

    def call(self, args: list[np.ndarray]) -> np.ndarray:
        """args: x0, p, lbx, ubx, lbg, ubg, lam_x0, lam_g0 as C-contiguous float64 arrays; the results in one
        new array: x, g, lam_x, lam_g, 0.0."""
        self._ret = self._run(args)
        return self._head.copy()

    def status(self) -> tuple[str, int]:
        if self._ret:
            return "Function_Evaluation_Failed", int(self._iter.value)
        return _SQP_STATUS.get(self._status.value, "Unknown"), int(self._iter.value)

    def solve(self, args: list[np.ndarray]) -> tuple:
        """One solve as one call into C (tubempc_solve): (r = x, g, lam_x, lam_g, 0.0 in one new read-only array,
        views of the same copy: [x, lam_x, lam_g, the `unpack` gather's blocks], violation, status, iterations, the
        solve's time in seconds, the followers' outputs (per follower a view of the same copy, shaped like
        np.asarray of its DM, or None where it was not evaluated; None without followers))."""
        argv, last = self._argv, self._last
        if any(map(operator.is_not, args, last)):
            for i, a in enumerate(args):
                if a is not last[i]:
                    argv[i] = a.ctypes.data if a.size else None
                    last[i] = a
        t0 = time.perf_counter()
        self._ret = self._solve_c()
        elapsed = time.perf_counter() - t0
        o = self._all.take(self._order)
        o.setflags(write=False)  # the plan's arrays are views of it
        *flags, viol, iters, code, ret = o[self._tail].tolist()
        status = "Function_Evaluation_Failed" if ret else _SQP_STATUS.get(code, "Unknown")  # 1.0 finds 1
        r, *views = map(o.__getitem__, self._flat_parts)
        views += map(_reshape, map(o.__getitem__, self._parts[1]), self._parts[0])
        if not flags:
            return r, views, viol, status, int(iters), elapsed, None
        follow = list(map(_reshape, map(o.__getitem__, self._follow_parts[1]), self._follow_parts[0]))
        if 0.0 in flags:  # a follower not evaluated (not compiled yet, or it failed)
            follow = [v if flag == 1.0 else None for v, flag in zip(follow, flags)]
        return r, views, viol, status, int(iters), elapsed, follow


class Followers:
    """Compiled functions of a solve's x, evaluated in C right after it by tubempc_solve (one call per solve): row k
    of `table` is follower k's compiled function (its pointers, filled when it has switched to its library; 0: not
    compiled, skipped) and its inputs' offsets into x.  Their outputs come with the solve's results, each as
    [1.0 if evaluated, its output (column-major, of shape `shapes[k]`)] at `at[k]` of the followers' part, which
    CompiledSolver.solve hands back as views: the same compiled code on the same numbers as calling it afterwards,
    so the same bits."""

    def __init__(self, fns: list):
        """fns: (the function as called (a Switching to a CompiledFunction, or else never followed), its casadi
        Function (one dense output), the offsets into x of its inputs) each."""
        self.table = np.zeros((len(fns), FOLLOW_WIDTH), dtype=np.int64)
        self.at, self.shapes, at = [], [], 0
        for k, (fn, vm, offsets) in enumerate(fns):
            if len(offsets) > FOLLOW_IN or vm.n_out() != 1:
                raise ValueError(f"a follower of {len(offsets)} inputs and {vm.n_out()} outputs (at most "
                                 f"{FOLLOW_IN}, and 1)")
            size = vm.nnz_out(0)
            self.shapes.append((vm.size1_out(0), vm.size2_out(0)))
            self.table[k, 6:8] = len(offsets), size
            self.table[k, 8:8 + len(offsets)] = offsets
            self.at.append((at, at + 1, at + 1 + size))  # its flag, its output's start and end
            at += 1 + size
            if isinstance(fn, Switching):
                fn.on_switch(lambda cf, k=k: self._fill(k, cf))
        self.size = at

    def _fill(self, k: int, cf: "CompiledFunction") -> None:
        import ctypes
        self.table[k, :6] = (ctypes.cast(cf._fn, ctypes.c_void_p).value, ctypes.addressof(cf._argv),
                             ctypes.addressof(cf._resv), cf._iw.ctypes.data, cf._w.ctypes.data, cf._mem)


class CompiledFunction(_Compiled):
    """A small casadi Function (dense inputs and outputs) compiled like CompiledSolver and called
    through ctypes: a few microseconds instead of casadi's Python call overhead (~17 us on the
    benchmark machine).  Called with numpy arrays, returns numpy arrays shaped like np.asarray(DM)."""

    def __init__(self, lib: Library, fn: ca.Function):
        self._bind(lib.path, lib.name, [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())])
        self._shapes = [(fn.size1_out(i), fn.size2_out(i)) for i in range(fn.n_out())]
        sizes = np.cumsum([0] + [fn.nnz_in(i) for i in range(fn.n_in())])
        self._in_flat = np.zeros(sizes[-1])  # the arguments are copied here, one after the other: their addresses
        self._in = [self._in_flat[a:b] for a, b in zip(sizes[:-1], sizes[1:])]  # are set once (a numpy array's
        for i, a in enumerate(self._in):  # address costs more than the copy)
            self._argv[i] = a.ctypes.data if a.size else None

    @staticmethod
    def dense(fn: ca.Function) -> bool:
        return all(fn.sparsity_in(i).is_dense() for i in range(fn.n_in())) and \
            all(fn.sparsity_out(i).is_dense() for i in range(fn.n_out()))

    def _eval(self, args) -> None:
        for buf, a in zip(self._in, args):
            buf[:] = np.ravel(a, order="F") if np.ndim(a) > 1 else a
        if self._fn(self._argv, self._resv, self._iw_p, self._w_p, self._mem):
            raise RuntimeError("compiled function failed")

    def __call__(self, *args):
        self._eval(args)
        out = [o.reshape(sh, order="F").copy() for o, sh in zip(self._out, self._shapes)]
        return out[0] if len(out) == 1 else out

    def packed(self, v: np.ndarray) -> np.ndarray:
        """The first output, shaped like np.asarray(DM), at the inputs given one after the other in v."""
        self._in_flat[:] = v
        if self._fn(self._argv, self._resv, self._iw_p, self._w_p, self._mem):
            raise RuntimeError("compiled function failed")
        return self._out[0].reshape(self._shapes[0], order="F").copy()

    def into(self, dst: np.ndarray, v: np.ndarray) -> None:
        """The first output (a vector) written into dst, at the inputs given one after the other in v."""
        self._in_flat[:] = v
        if self._fn(self._argv, self._resv, self._iw_p, self._w_p, self._mem):
            raise RuntimeError("compiled function failed")
        dst[:] = self._out[0]


def _fn_path(fn: ca.Function) -> Path:
    return _lib_dir() / f"fn-{cache.key(fn.serialize(), _build_id())}-{fn.name()}.so"


class Switching:
    """`vm` (a casadi solver or Function) until its compiled library is ready, then the library: the
    same operations in the same order, so the same bits (tests/test_compile.py).  wait=True: the
    library before the first call (solver 'sqpmethod-c'); else the switch happens at the first call
    after the background compiler is done.  A library that cannot be built leaves vm in place, said
    once in the log (or, with wait=True, raises)."""

    def __init__(self, vm, lib: Library | None, make, wait: bool):
        self.active, self._lib, self._make, self._wait = vm, lib, make, wait
        self._hooks: list = []
        if lib is not None and lib.ready():
            self._switch()

    def on_switch(self, hook) -> None:
        """hook(the compiled object) once it is active (at once if it is)."""
        if self.compiled:
            hook(self.active)
        else:
            self._hooks.append(hook)

    @property
    def compiled(self) -> bool:
        return self._lib is None and self._make is None

    def _switch(self) -> None:
        self.active = self._make(self._lib)
        self._lib = self._make = None
        self._bind_active()
        for hook in self._hooks:
            hook(self.active)
        self._hooks = []

    def _bind_active(self) -> None:
        """Once nothing is left to switch, the active object's methods as this one's (instance attributes
        shadow the class's): a call costs no frame of this wrapper."""
        a = self.active
        names = ("call", "status", "violation", "solve") + (("packed", "into") if isinstance(a, CompiledFunction)
                                                             else ())
        for name in names:
            if hasattr(a, name):
                setattr(self, name, getattr(a, name))

    def _check(self) -> None:
        lib = self._lib
        if self._wait:
            lib.wait()
            self._switch()
        elif lib.ready():
            self._switch()
        elif lib.error is not None:
            say_once(f"solver: staying on the uncompiled sqpmethod: {lib.error}")
            self._lib = None
            self._bind_active()

    def call(self, args):
        if self._lib is not None:
            self._check()
        return self.active.call(args)

    def status(self):
        return self.active.status()

    def solve(self, args):
        if self._lib is not None:
            self._check()
        return self.active.solve(args)

    def violation(self, args, w, g) -> float:
        return self.active.violation(args, w, g)

    def __call__(self, *args):
        if self._lib is not None:
            self._check()
        return self.active(*args)

    def _vm_args(self, v: np.ndarray) -> list:
        fn, at, args = self.active, 0, []
        for i in range(fn.n_in()):
            args.append(v[at:at + fn.nnz_in(i)].tolist())
            at += fn.nnz_in(i)
        return args

    def packed(self, v: np.ndarray) -> np.ndarray:
        """A function's first output (as np.asarray of its DM) at its inputs given one after the other in v."""
        if self._lib is not None:
            self._check()
        if isinstance(self.active, CompiledFunction):
            return self.active.packed(v)
        return np.asarray(self.active.call(self._vm_args(v))[0])

    def into(self, dst: np.ndarray, v: np.ndarray) -> None:
        """A vector-valued function's output written into dst, its inputs given one after the other in v."""
        if self._lib is not None:
            self._check()
        if isinstance(self.active, CompiledFunction):
            self.active.into(dst, v)
        else:
            dst[:] = self.active.call(self._vm_args(v))[0].nonzeros()


def _start() -> bool:
    return os.environ.get(BACKGROUND, "on") != "off"


def switching_solver(vm, fn: ca.Function, key: str, wait: bool, source: Path | None = None,
                     unpack: np.ndarray | None = None, follow: Followers | None = None,
                     blocks: list | None = None) -> Switching:
    """The SQP solver `vm` (wrapping nlpsol fn), switching to its compiled library (see Switching);
    source: fn serialized in the cache, if it is there; unpack, follow, blocks: see CompiledSolver."""
    lib = library(_lib_dir() / f"sqp{GENERATION}-{key}-{fn.name()}.so", fn, True, start=wait or _start(),
                  nice=not wait, source=source)
    if wait and lib.error is not None:
        raise RuntimeError(f"solver 'sqpmethod-c': {lib.error}")
    return Switching(vm, lib, lambda lb: CompiledSolver(lb, fn, unpack, follow, blocks), wait)


def switching_function(fn: ca.Function, wait: bool):
    """fn, switching to its compiled library like switching_solver (dense functions only; others stay fn)."""
    if not CompiledFunction.dense(fn):
        return fn
    lib = library(_fn_path(fn), fn, False, start=wait or _start(), nice=not wait)
    return Switching(fn, lib, lambda lb: CompiledFunction(lb, fn), wait)


def _compile_jobs(argv: list[str]) -> int:
    """The background compiler: the libraries of argv (SRC LIB INSTRUMENT LOCK KEPT each; KEPT "z": SRC is the
    solver's cache entry, else a file of this job, removed), one after the other.  A failure is one line on stderr,
    `LIB: why`; the next library is compiled all the same.  Each lock goes when its library is done or failed."""
    jobs = [argv[k:k + 5] for k in range(0, len(argv), 5)]
    failed = 0
    try:
        for src, lib, instrument, lock, kept in jobs:
            src, lib, lock = Path(src), Path(lib), Path(lock)
            try:
                compile_now(src, lib, instrument == "1", kept == "z")
            except Exception as exc:  # noqa: BLE001 - reported to the parent, in one line
                failed += 1
                print(f"{lib.name}: {str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__}",
                      file=sys.stderr, flush=True)
            finally:
                if kept != "z":
                    src.unlink(missing_ok=True)
                lock.unlink(missing_ok=True)
    finally:
        for src, lib, instrument, lock, kept in jobs:  # stopped midway (SIGTERM): no lock left behind
            Path(lock).unlink(missing_ok=True)
            if kept != "z":
                Path(src).unlink(missing_ok=True)
    return 1 if failed else 0


if __name__ == "__main__":  # the background compiler: (SRC LIB INSTRUMENT LOCK KEPT) per library
    def _stop(*_) -> None:  # its gcc (in its process group) goes with it; the finally above removes the locks
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        try:
            os.killpg(0, signal.SIGTERM)
        except OSError:
            pass
        if os.environ.get("TUBEMPC_COMPILE_ERR"):  # stopped, nothing to report: no empty .err left in the cache
            Path(os.environ["TUBEMPC_COMPILE_ERR"]).unlink(missing_ok=True)
        sys.exit(143)
    signal.signal(signal.SIGTERM, _stop)
    from tubempc.protocol.rules import die_with_parent
    die_with_parent(int(os.environ.get("TUBEMPC_COMPILE_PARENT", os.getppid())))  # gcc goes with it: _stop
    sys.exit(_compile_jobs(sys.argv[1:]))
