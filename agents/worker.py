"""Where an agent host's solves run: off the feedback path.

CasADi holds the GIL for a whole solve, so a solve in the process that answers the
states delays every command behind it.  `SolverWorker` forks one process per host
(before any Zenoh session or thread exists) that owns a copy of each hosted agent's
OCP and solves `PlanJob`s in order; the host's main thread keeps answering states
meanwhile.  `InlineSolver` solves in the caller (the old behaviour: for comparison).
Both deliver ("solved", agent_id, solution) events to the host's inbox, and both run
`NominalOCP.solve_job`, so the plans are the same bit for bit.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import signal
import threading

from tubempc.agents.controller import PlanJob
from tubempc.agents.ocp import NominalOCP

SOLVERS = ("worker", "inline")
NICE = 10  # the solver process's niceness: a solve has a sampling period of slack, a feedback tick has none


class InlineSolver:
    def __init__(self, ocps: dict[int, NominalOCP]):
        self.ocps, self.sink = ocps, None

    def attach(self, sink) -> None:
        self.sink = sink

    def submit(self, agent_id: int, job: PlanJob) -> None:
        self.sink(("solved", agent_id, self.ocps[agent_id].solve_job(job)))

    def close(self) -> None:
        pass


def _serve(conn, parent_end, ocps: dict[int, NominalOCP]) -> None:
    """The worker process: solve jobs until the host's end of the pipe closes."""
    parent_end.close()  # so that the host's exit, however it happens, is an EOF here
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the host decides when to stop
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    os.nice(NICE)  # the feedback path (this host's main thread, the plant) preempts the solves, which have slack
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            break
        if msg is None:  # the host closes
            break
        agent_id, job = msg
        try:
            out = ("solved", agent_id, ocps[agent_id].solve_job(job))
        except Exception as exc:  # noqa: BLE001 - reported to the host, which fails with it
            out = ("solver_failed", agent_id, f"{type(exc).__name__}: {exc}")
        try:
            conn.send(out)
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
        self.sink = None
        self._send = threading.Lock()

    def attach(self, sink) -> None:
        """Deliver results to sink(event) from a reader thread (pipe reads release the GIL)."""
        self.sink = sink
        threading.Thread(target=self._read, name="tubempc-solver-reader", daemon=True).start()

    def _read(self) -> None:
        while True:
            try:
                ev = self.conn.recv()
            except (EOFError, OSError):
                if self.sink is not None:
                    self.proc.join(1.0)
                    code = self.proc.exitcode
                    how = f"signal {-code}" if code is not None and code < 0 else f"code {code}"
                    self.sink(("solver_failed", 0, f"the solver process exited ({how})"))
                return
            self.sink(ev)

    def submit(self, agent_id: int, job: PlanJob) -> None:
        with self._send:
            self.conn.send((agent_id, job))

    def close(self) -> None:
        self.sink = None
        try:
            with self._send:
                self.conn.send(None)  # the worker ends, and with its end of the pipe the reader thread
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
