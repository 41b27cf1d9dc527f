"""The wrapper around a solve (issue 20, item 3): the job in the OCP's preallocated buffer, the warm start in one
gather, and the job and the solution over the solver process's pipe as flat buffers, all bit for bit."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tubempc import sim
from tubempc.agents.controller import in_process
from tubempc.agents.ocp import NominalOCP
from tubempc.agents.worker import decode_job, decode_solution, encode_job, encode_solution
from tubempc.plant.recorder import Recorder
from tubempc.plant.world import World

from harness.background import COMPILED_PAPER


@pytest.fixture(scope="module")
def midway(scn, des):
    """The paper's controllers after 1 s of closed loop (every agent has plans and neighbours' plans)."""
    short = dataclasses.replace(scn, duration=1.0)
    ctrls = in_process(short, des, "sqpmethod")
    sim.closed_loop(short, des, ctrls, World(short), Recorder(short, des))
    return short, ctrls


def test_the_warm_start_is_the_candidate_and_the_shifted_multipliers(midway):
    _, ctrls = midway
    c, last = ctrls[2], ctrls[2]._sol
    o = c.ocp  # a last result of random numbers, laid out as the solver's: w, g, lam_x, lam_g, 0
    r = np.append(np.random.default_rng(1).uniform(-1, 1, 2 * o.nw + 2 * o.ng), 0.0)
    w = r[:o.nw]
    c._sol = sol = dataclasses.replace(last, w=w, lam_x=r[o.nw + o.ng:2 * o.nw + o.ng], lam_g=r[2 * o.nw + o.ng:-1],
                                       x_bar=o.unpack(w)[0], u_bar=o.unpack(w)[1], flat=r)
    try:
        job = c.prepare(c.next_step)
    finally:
        c._sol = last
    assert job.buf is c.ocp.jb.flat
    c._sol = sol
    xc, uc = c._candidate()
    c._sol = last
    assert np.array_equal(job.w0, NominalOCP.pack(xc, uc))  # Appendix B's candidate, packed
    N, sw, sg = c.N, c.n + c.m, c.n + c.ocp.n_nb + c.ocp.slots  # each stage's multipliers one stage on
    lx = np.concatenate([sol.lam_x[sw:N * sw], sol.lam_x[(N - 1) * sw:N * sw], sol.lam_x[N * sw:]])
    lx[:c.n] = 0.0  # x_0 is fixed by its bounds
    lg = np.concatenate([sol.lam_g[sg:N * sg], sol.lam_g[(N - 1) * sg:N * sg], sol.lam_g[N * sg:]])
    assert np.array_equal(job.lam_x, lx) and np.array_equal(job.lam_g, lg)
    assert np.array_equal(c.ocp.shift_duals(sol.lam_x, sol.lam_g)[0], lx)  # the candidate's, not gathered
    assert np.array_equal(job.x_init, sol.x_bar[1]) and job.active.tolist() == [1.0, 1.0]
    assert job.lam_x[c.n] != 0.0 and np.all(job.lam_x[:c.n] == 0.0)
    assert job.limits.tobytes() == c.ocp.limits.tobytes()  # kept in the buffer by set_limits


def test_every_plan_s_arrays_are_read_only(midway):
    """A solve's x_bar, u_bar and x_bar at the feedback ticks, and the candidate's, are never written again."""
    _, ctrls = midway
    c = ctrls[1]
    for plan, x_ticks in c.plans.values():
        assert not (plan.x_bar.flags.writeable or plan.u_bar.flags.writeable or x_ticks.flags.writeable)
    cand = c._candidate_solution("not ready in time")  # what candidate() adopts
    assert not (cand.x_bar.flags.writeable or cand.u_bar.flags.writeable)


def test_a_job_and_its_solution_cross_the_pipe_bit_for_bit(midway, des):
    scn, ctrls = midway
    c = ctrls[2]
    job = c.prepare(c.next_step)
    other = in_process(scn, des, "sqpmethod")[2].ocp  # the solver process's copy of the OCP
    agent, got = decode_job(encode_job(2, job), {2: other})
    assert agent == 2 and got.buf is other.jb.flat
    for f in ("x_init", "Y", "active", "w0", "lam_x", "lam_g", "limits"):
        assert np.array_equal(getattr(got, f), getattr(job, f)), f
    assert (got.step, got.epoch, got.late, got.collide) == (job.step, job.epoch, job.late, None)
    mine, theirs = c.ocp.solve_job(job), other.solve_job(got)
    assert mine.flat.tobytes() == theirs.flat.tobytes()
    agent, back = decode_solution(encode_solution(2, theirs), {2: c.ocp})
    for f in ("w", "lam_x", "lam_g", "x_bar", "u_bar", "flat"):
        assert getattr(back, f).tobytes() == getattr(mine, f).tobytes(), f
    assert (back.status, back.iterations, back.violation, back.accepted, back.solver, back.attempts[0][:3]) == \
        (mine.status, mine.iterations, mine.violation, mine.accepted, mine.solver, mine.attempts[0][:3])
    c.complete(job, back)  # adopted as the plan of its step, like the in-process solution
    assert c.plan.step == job.step and np.array_equal(c.plan.x_bar, mine.x_bar)


def test_a_job_of_the_wrong_size_is_refused_in_one_line(midway):
    _, ctrls = midway
    c = ctrls[1]
    data = encode_job(1, c.prepare(c.next_step))
    with pytest.raises(ValueError, match=r"agent 1: a job of \d+ bytes, its OCP's are \d+"):
        decode_job(data[:-8], {1: c.ocp})


def test_a_job_without_a_buffer_is_solved_from_its_fields(midway):
    """A job built by hand (no job buffer): pickled over the pipe, copied into the OCP's buffer, same bits."""
    _, ctrls = midway
    c = ctrls[3]
    job = c.prepare(c.next_step)
    ref = c.ocp.solve_job(job).flat.tobytes()
    loose = dataclasses.replace(job, **{f: np.array(getattr(job, f)) for f in ("x_init", "Y", "active", "w0", "lam_x",
                                                                                 "lam_g", "limits")}, buf=None)
    _, got = decode_job(encode_job(3, loose), {3: c.ocp})
    assert got.buf is None and c.ocp.solve_job(got).flat.tobytes() == ref


@pytest.mark.background(COMPILED_PAPER)
def test_the_compiled_solve_hands_back_views_of_one_copy(scn, des, background):
    """sqpmethod-c: w, lam_x, lam_g, the plan's x_bar and u_bar and the followers' outputs (x_bar at the feedback
    ticks, x_N+) are read-only views of one gathered copy per solve, C-contiguous, and the followers' are the bits
    of calling their compiled functions afterwards."""
    short = dataclasses.replace(scn, duration=1.0)
    ctrls = in_process(short, des, "sqpmethod-c")
    sim.closed_loop(short, des, ctrls, World(short), Recorder(short, des))
    c = ctrls[2]
    sol, (plan, x_ticks) = c._sol, c.plans[c.plan.step]
    x_next = c.ocp.follower(sol, 1)
    views = (sol.w, sol.lam_x, sol.lam_g, sol.x_bar, sol.u_bar, x_ticks, x_next)
    assert plan.x_bar is sol.x_bar and x_ticks is c.ocp.follower(sol, 0)
    for v in views:
        assert v.base is sol.flat.base and not v.flags.writeable and v.flags.c_contiguous
    n, m = c.n, c.m
    assert x_ticks.tobytes() == c._interval.packed(sol.w[:n + m]).tobytes()
    assert x_next.shape == (n, 1) and x_next.tobytes() == c._loc_step(sol.w[-n:]).tobytes()
    assert np.array_equal(sol.x_bar, c.ocp.unpack(sol.w)[0]) and np.array_equal(sol.u_bar, c.ocp.unpack(sol.w)[1])
