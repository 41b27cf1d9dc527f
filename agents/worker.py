"""Where an agent host's solves run: off the feedback path.

CasADi holds the GIL for a whole solve, so a solve in the process that answers the
states delays every command behind it.  `SolverWorker` forks one process per host
(before any Zenoh session or thread exists) that owns a copy of each hosted agent's
OCP and solves `PlanJob`s in order; the host's main thread keeps answering states
meanwhile.  `InlineSolver` solves in the caller (the old behaviour: for comparison).
Both deliver ("solved", agent_id, solution) events to the host's inbox, and both run
`NominalOCP.solve_job`, so the plans are the same bit for bit.

Over the pipe a job is one flat buffer, not pickled objects: a small header and the bytes of the OCP's
job buffer (`ocp.JobBuffer.flat`, where `AgentController.prepare` wrote it), copied on arrival into the
worker's own copy of that buffer; a solution comes back as a header, its strings and its float64 arrays.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import signal
import struct
import threading

import numpy as np

from tubempc.agents.controller import PlanJob
from tubempc.agents.ocp import Attempt, NominalOCP, Solution

SOLVERS = ("worker", "inline")
NICE = 10  # the solver process's niceness: a solve has a sampling period of slack, a feedback tick has none


class SolverExited(RuntimeError):
    """The solver process is gone (killed, crashed): a job could not be handed to it."""


class InlineSolver:
    def __init__(self, ocps: dict[int, NominalOCP]):
        self.ocps, self.sink = ocps, None

    def attach(self, sink) -> None:
        self.sink = sink

    def submit(self, agent_id: int, job: PlanJob) -> None:
        self.sink(("solved", agent_id, self.ocps[agent_id].solve_job(job)))

    def close(self) -> None:
        pass


_JOB = struct.Struct("<c5q")  # b"J", agent_id, step, epoch, late, flags (1: collide, 2: lam_x/lam_g given)
_SOL = struct.Struct("<cqqddqqq")  # b"S", agent_id, iterations, solve_time_s, violation, accepted, attempts, text
_ATT = struct.Struct("<qdq")  # per attempt: iterations, time_s, accepted


def encode_job(agent_id: int, job: PlanJob) -> bytes:
    """A job as one buffer: its header, then the bytes of the OCP's job buffer (a job not written into one,
    pickled)."""
    if job.buf is None:
        return b"P" + pickle.dumps((agent_id, job), pickle.HIGHEST_PROTOCOL)
    flags = (job.collide is not None) | (job.lam_x is not None) << 1
    return _JOB.pack(b"J", agent_id, job.step, job.epoch, job.late, flags) + job.buf.tobytes()


def decode_job(data: bytes, ocps: dict[int, NominalOCP]) -> tuple[int, PlanJob]:
    """(agent_id, job) of encode_job's bytes, the job's arrays views of that agent's OCP's job buffer."""
    if data[:1] == b"P":
        return pickle.loads(data[1:])
    _, agent_id, step, epoch, late, flags = _JOB.unpack_from(data)
    jb = ocps[agent_id].jb
    if len(data) != _JOB.size + jb.flat.nbytes:
        raise ValueError(f"agent {agent_id}: a job of {len(data)} bytes, its OCP's are {_JOB.size + jb.flat.nbytes}")
    jb.flat[:] = np.frombuffer(data, dtype=np.float64, offset=_JOB.size)
    lam = (jb.lam_x, jb.lam_g) if flags & 2 else (None, None)
    return agent_id, PlanJob(agent_id, step, epoch, jb.x_init, jb.Y, jb.active, jb.w0, *lam, jb.limits, late,
                             (jb.C, jb.lower) if flags & 1 else None, jb.flat)


def encode_solution(agent_id: int, sol: Solution) -> bytes:
    """A Solution as one buffer: the numbers, the strings, then w, lam_x, lam_g (x_bar, u_bar: unpack(w))."""
    text = "\0".join([sol.status, sol.solver, *(s for a in sol.attempts for s in (a.solver, a.status))]).encode()
    head = _SOL.pack(b"S", agent_id, sol.iterations, sol.solve_time_s, sol.violation, sol.accepted,
                     len(sol.attempts), len(text))
    atts = b"".join(_ATT.pack(a.iterations, a.time_s, a.accepted) for a in sol.attempts)
    flat = sol.flat if sol.flat is not None else np.concatenate([sol.w, sol.lam_x, sol.lam_g])
    return head + atts + text + struct.pack("<q", flat.size) + flat.tobytes()


def decode_solution(data: bytes, ocps: dict[int, NominalOCP]) -> tuple[int, Solution]:
    _, agent_id, iterations, time_s, violation, accepted, n_att, n_text = _SOL.unpack_from(data)
    at = _SOL.size + n_att * _ATT.size
    atts = [_ATT.unpack_from(data, _SOL.size + k * _ATT.size) for k in range(n_att)]
    status, solver, *names = data[at:at + n_text].decode().split("\0")
    ocp = ocps[agent_id]
    size = struct.unpack_from("<q", data, at + n_text)[0]
    v = np.frombuffer(data, dtype=np.float64, offset=at + n_text + 8).copy()
    nw, ng = ocp.nw, ocp.ng
    if size == 2 * nw + 2 * ng + 1:  # the solver's whole result: w, g, lam_x, lam_g, 0
        w, lam_x, lam_g, flat = v[:nw], v[nw + ng:2 * nw + ng], v[2 * nw + ng:-1], v
    else:  # w, lam_x, lam_g
        w, lam_x, lam_g, flat = v[:nw], v[nw:2 * nw], v[2 * nw:], None
    x, u = ocp.unpack(w)
    attempts = tuple(Attempt(names[2 * k], names[2 * k + 1], it, t, bool(ok)) for k, (it, t, ok) in enumerate(atts))
    return agent_id, Solution(w, lam_x, lam_g, x, u, status, iterations, time_s, violation, bool(accepted), solver,
                              attempts, flat)


def _failed(agent_id: int, msg: str) -> bytes:
    return b"F" + struct.pack("<q", agent_id) + msg.encode()


def _serve(conn, parent_end, ocps: dict[int, NominalOCP]) -> None:
    """The worker process: solve jobs until the host's end of the pipe closes."""
    parent_end.close()  # so that the host's exit, however it happens, is an EOF here
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the host decides when to stop
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    os.nice(NICE)  # the feedback path (this host's main thread, the plant) preempts the solves, which have slack
    while True:
        try:
            data = conn.recv_bytes()
        except (EOFError, OSError):
            break
        if not data:  # the host closes
            break
        agent_id = 0
        try:
            if data[:1] == b"J":
                agent_id = struct.unpack_from("<q", data, 1)[0]
            agent_id, job = decode_job(data, ocps)
            out = encode_solution(agent_id, ocps[agent_id].solve_job(job))
        except Exception as exc:  # noqa: BLE001 - reported to the host, which fails with it
            out = _failed(agent_id, f"{type(exc).__name__}: {exc}")
        try:
            conn.send_bytes(out)
        except (BrokenPipeError, OSError):
            break
    os._exit(0)  # no atexit handlers or finalizers of the host's copied state


class SolverWorker:
    """One forked solver process for a host's agents; fork it before opening Zenoh."""

    def __init__(self, ocps: dict[int, NominalOCP]):
        ctx = mp.get_context("fork")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_serve, args=(child, self.conn, ocps), daemon=True, name="tubempc-solver")
        self.proc.start()
        child.close()
        self.ocps = ocps  # their layouts decode the solutions
        self.sink = None
        self._send = threading.Lock()
        self._reap = threading.Lock()  # exited(): one thread at a time waits for the process

    def attach(self, sink) -> None:
        """Deliver results to sink(event) from a reader thread (pipe reads release the GIL)."""
        self.sink = sink
        threading.Thread(target=self._read, name="tubempc-solver-reader", daemon=True).start()

    def _read(self) -> None:
        while True:
            try:
                data = self.conn.recv_bytes()
            except (EOFError, OSError):
                if self.sink is not None:
                    self.sink(("solver_failed", 0, self.exited()))
                return
            sink = self.sink  # None once closed: a result that comes after is dropped (it raised TypeError)
            if sink is None:
                continue
            if data[:1] == b"F":
                sink(("solver_failed", struct.unpack_from("<q", data, 1)[0], data[9:].decode(errors="replace")))
            else:
                sink(("solved", *decode_solution(data, self.ocps)))

    def exited(self) -> str:
        """Why the solver process is gone, in a line (it is waited for up to 1 s; the reader thread and submit may
        both ask: one reaps it, the other reads what it found)."""
        with self._reap:
            self.proc.join(1.0)
            code = self.proc.exitcode
        how = f"signal {-code}" if code is not None and code < 0 else f"code {code}"
        return f"the solver process exited ({how})"

    def submit(self, agent_id: int, job: PlanJob) -> None:
        """Hand a job to the solver process; SolverExited if it is gone.  (Its death is also an EOF of the reader
        thread, which reports it after waiting for the process; a job handed over meanwhile meets a closed pipe: a
        BrokenPipeError, which `tubempc` took for `| head` closing its stdout, an exit 0 with nothing said.)"""
        data = encode_job(agent_id, job)
        try:
            with self._send:
                self.conn.send_bytes(data)
        except OSError:
            raise SolverExited(self.exited()) from None

    def close(self) -> None:
        self.sink = None
        try:
            with self._send:
                self.conn.send_bytes(b"")  # the worker ends, and with its end of the pipe the reader thread
        except OSError:
            pass
        self.proc.join(2.0)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(1.0)
        self.conn.close()


def make_solver(kind: str, ocps: dict[int, NominalOCP]):
    if kind == "worker":
        return SolverWorker(ocps)
    if kind == "inline":
        return InlineSolver(ocps)
    raise ValueError(f"unknown solve placement '{kind}' (known: {', '.join(SOLVERS)})")
