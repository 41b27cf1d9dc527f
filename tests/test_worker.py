"""The solver process (agents/worker.py): jobs over the pipe, solutions back, to the bit."""
from __future__ import annotations

import queue
import struct

from tubempc.agents.controller import in_process
from tubempc.agents.worker import SolverWorker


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
