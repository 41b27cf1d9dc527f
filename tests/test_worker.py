"""The solver process (agents/worker.py): jobs over the pipe, solutions back, to the bit."""
from __future__ import annotations

import os
import queue
import signal
import struct
import subprocess

import pytest

from harness.cli import ENV, EXE, PAPER, ROOT, run_main
from tubempc.agents.controller import in_process
from tubempc.agents.worker import SolverExited, SolverWorker


def test_the_solver_process_gives_each_agent_its_inline_solution_bit_for_bit_and_a_bad_job_fails_loudly(scn, des):
    """SolverWorker: the jobs of several hosted agents, handed over one after the other, come back as the
    solutions the host's own solve of the same jobs gives, to the bit, each to its agent; a job that does not
    parse is reported as a failed solve (the host then stops with it), not lost."""
    ctrls = in_process(scn, des)
    ids = sorted(ctrls)
    ocps = {i: ctrls[i].ocp for i in ids}
    worker = SolverWorker(ocps)  # forked here, before any Zenoh session (none in this test)
    got: queue.SimpleQueue = queue.SimpleQueue()
    worker.attach(got.put)
    try:
        jobs = [(i, ctrls[i].prepare(0, scn.agent(i).x0)) for i in ids]
        for i, job in jobs:
            worker.submit(i, job)
        out = {}
        for _ in ids:
            kind, i, sol = got.get(timeout=120)
            assert kind == "solved" and i not in out
            out[i] = sol
        for i, job in jobs:
            mine = ocps[i].solve_job(job)
            assert out[i].w.tobytes() == mine.w.tobytes() and out[i].lam_g.tobytes() == mine.lam_g.tobytes()
            assert (out[i].status, out[i].iterations, out[i].accepted) == (mine.status, mine.iterations, mine.accepted)
        worker.conn.send_bytes(b"J" + struct.pack("<5q", ids[0], 0, 0, 0, 0) + b"\x00" * 8)  # a job of the wrong size
        kind, i, why = got.get(timeout=60)
        assert kind == "solver_failed" and i == ids[0] and "bytes" in why
    finally:
        worker.close()
    assert not worker.proc.is_alive()


def test_a_job_handed_to_a_killed_solver_process_fails_with_the_line_of_its_death(scn, des):
    """A killed solver process is an EOF of the reader thread, which reports it once the process is waited for;
    a job the host hands over meanwhile meets the closed pipe.  That send raised BrokenPipeError, which went up to
    `tubempc`'s handler of a closed stdout (`| head`): the agent exited 0 with nothing said (the killed-solver
    test of test_faults.py, 2 failures in 20 runs).  Now it is SolverExited with the reader's line, which the
    host fails with (agents/process.py)."""
    ctrls = in_process(scn, des)
    i = min(ctrls)
    worker = SolverWorker({i: ctrls[i].ocp})
    got: queue.SimpleQueue = queue.SimpleQueue()
    worker.attach(got.put)
    try:
        os.kill(worker.proc.pid, signal.SIGKILL)
        assert got.get(timeout=60) == ("solver_failed", 0, "the solver process exited (signal 9)")
        with pytest.raises(SolverExited, match=r"^the solver process exited \(signal 9\)$"):
            worker.submit(i, ctrls[i].prepare(0, scn.agent(i).x0))
    finally:
        worker.close()


def test_a_broken_pipe_other_than_stdout_is_no_silent_exit_0(monkeypatch, tmp_path):
    """`tubempc` exits 0 on a BrokenPipeError only where its stdout's reader has gone (`tubempc design --json |
    head`); one from any other pipe (an agent's to its solver process) is a failure said in one line, exit 1."""
    import tubempc.cli

    def broken(path):
        raise BrokenPipeError(32, "Broken pipe")
    monkeypatch.setattr(tubempc.cli, "_load", broken)
    code, _, err = run_main("design", PAPER)  # stdout: a StringIO, open
    assert code == 1 and err.splitlines() == ["tubempc design: failed: a pipe closed under it ([Errno 32] Broken pipe)"]
    monkeypatch.undo()
    with open(tmp_path / "err", "w") as err:  # stdout a pipe closed before the design is written: exit 0, silent
        p = subprocess.Popen([*EXE, "design", "--json", str(PAPER)], cwd=ROOT, env=ENV, stdout=subprocess.PIPE,
                             stderr=err)
    p.stdout.close()
    assert p.wait(timeout=120) == 0 and (tmp_path / "err").read_text() == ""
