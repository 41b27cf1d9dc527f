"""The in-process closed loop (`tubempc sim`) and the OCP, on the paper scenario."""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from types import SimpleNamespace

import casadi as ca
import numpy as np
import pytest

from tubempc.problem import models
from tubempc.problem.dynamics import agent_dynamics
from tubempc.problem.graph import coupling_limit
from tubempc.agents.controller import AgentController, InfeasibleStart, in_process
from tubempc.problem.dynamics import rk4_fixed_u
from tubempc.problem.tube import design
from tubempc.plant.world import World, WorldError
from tubempc.protocol.messages import Plan
from tubempc.problem import scenario

from harness.background import COMPILED_PAPER
from harness.cli import CERTIFIED, EXE, PAPER, reap, run_cli, run_main, start, wait_all
from harness.equal import assert_equals_sim, trajectory


def sim(path, out: Path) -> dict:
    r = run_cli("sim", path, "--out", out, "--rerun", "off")
    assert r.returncode == 0, r.stderr
    return json.loads((out / "summary.json").read_text())


def check_acceptance(summary: dict, out: Path, scn) -> None:
    header, T = trajectory(out)
    n = 2
    for a in scn.agents:
        s = summary["agents"][str(a.id)]
        r = T[T[:, 1] == a.id]
        x, xb = r[:, 2:2 + n], r[:, 2 + n:2 + 2 * n]
        u = r[:, header.index("u_0"):header.index("u_0") + 2]
        assert np.linalg.norm(x[-1] - a.x_des) <= 0.1, f"agent {a.id} did not reach its target"
        assert np.linalg.norm(x - xb, axis=1).max() <= s["tube_radius"], f"agent {a.id} left its tube"
        assert np.all(x >= scn.workspace[:, 0]) and np.all(x <= scn.workspace[:, 1])
        assert np.all(u >= a.input_box[:, 0]) and np.all(u <= a.input_box[:, 1])
        assert s["fallbacks"] == 0
        assert s["max_neighbour_distance"] < a.sensing_range - scn.epsilon
        for j in (1, 2, 3):
            if j != a.id and np.linalg.norm(a.x0 - scn.agent(j).x0) < a.sensing_range:
                xj = T[T[:, 1] == j][:, 2:2 + n]
                assert np.linalg.norm(x - xj, axis=1).max() < a.sensing_range - scn.epsilon
    assert len(T) == 3 * (scn.steps * scn.feedback_rate + 1)


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    return sim(PAPER, out), out


def test_paper_scenario_meets_every_objective(paper_run):
    summary, out = paper_run
    check_acceptance(summary, out, scenario.load(PAPER))
    assert summary["run"]["certified"] is False
    solves = list(csv.DictReader(open(out / "solves.csv")))
    assert len(solves) == 3 * 101 and all(s["fallback"] == "0" for s in solves)


def test_certified_scenario_converges(tmp_path):
    summary = sim(CERTIFIED, tmp_path)
    check_acceptance(summary, tmp_path, scenario.load(CERTIFIED))
    assert summary["run"]["certified"] is True
    assert all(a["tube_radius"] == pytest.approx(0.3125) for a in summary["agents"].values())


def test_paper_cost_leaves_agent_2_offset(tmp_path):
    text = PAPER.read_text().replace('cost = "tracking"', 'cost = "paper"')
    p = tmp_path / "paper-cost.toml"
    p.write_text(text)
    summary = sim(p, tmp_path / "out")
    _, T = trajectory(tmp_path / "out")
    last = T[T[:, 1] == 2][-1]
    nominal_offset = np.linalg.norm(last[4:6] - [2.0, 0.0])
    assert 0.45 < nominal_offset < 0.52, nominal_offset  # u'Ru pulls u to 0; holding x_des needs (-0.5, -0.92)
    assert summary["agents"]["2"]["final_error"] > 0.4
    assert summary["agents"]["1"]["final_error"] < 0.1


def test_trajectory_header(paper_run):
    header, _ = trajectory(paper_run[1])
    assert header == ["t", "agent", "x_0", "x_1", "xbar_0", "xbar_1", "ubar_0", "ubar_1", "u_0", "u_1", "w_0", "w_1"]


def test_feedback_rate_one_is_algorithm_2_zero_order_hold(tmp_path):
    text = PAPER.read_text().replace("feedback_rate = 10", "feedback_rate = 1").replace("duration = 10.0",
                                                                                        "duration = 3.0")
    p = tmp_path / "zoh.toml"
    p.write_text(text)
    sim(p, tmp_path / "out")
    _, T = trajectory(tmp_path / "out")
    assert len(T) == 3 * 31
    r = T[T[:, 1] == 1]
    # one command per sampling period: u = u_bar - k (x - x_bar) evaluated at t_k
    assert np.allclose(r[:, 8:10], r[:, 6:8] - 3.75 * (r[:, 2:4] - r[:, 4:6]), atol=1e-12)


# ------------------------------------------------------------------ OCP and controller units

@pytest.fixture(scope="module")
def paper():
    scn = scenario.load(PAPER)
    return scn, design(scn)


def test_plan_respects_every_constraint(paper):
    scn, d = paper
    ctrls = in_process(scn, d)
    out1 = ctrls[1].on_tick(0, scn.agent(1).x0)
    ctrls[2].receive_plan(out1.plan)
    out2 = ctrls[2].on_tick(0, scn.agent(2).x0)
    a, dd = scn.agent(2), d.agents[2]
    xb, ub = out2.plan.x_bar, out2.plan.u_bar
    box = scn.workspace + np.array([dd.z_tilde, -dd.z_tilde])
    assert np.all(xb >= box[:, 0] - 1e-9) and np.all(xb <= box[:, 1] + 1e-9)
    assert np.all(ub >= dd.input_box_tightened[:, 0] - 1e-9) and np.all(ub <= dd.input_box_tightened[:, 1] + 1e-9)
    e = xb[-1] - a.x_des
    assert e @ dd.terminal.P @ e <= dd.terminal.eta + 1e-7
    lim = coupling_limit(a.sensing_range, scn.epsilon, dd.z_tilde, d.agents[1].z_tilde)
    assert np.linalg.norm(xb[1:] - out1.plan.x_bar[1:], axis=1).max() <= lim + 1e-7
    f = models.casadi_function(models.resolve(a.model), a.model_params, 2, 2)
    for k in range(scn.N):
        nxt = np.asarray(rk4_fixed_u(f, ca.DM(xb[k]), ca.DM(ub[k]), scn.delta)).ravel()
        assert np.allclose(nxt, xb[k + 1], atol=1e-8)
    assert np.array_equal(xb[0], a.x0)  # e(0) = e_bar(0)


def test_warm_start_reproduces_previous_optimum(paper):
    scn, d = paper
    c = in_process(scn, d)[1]
    c.on_tick(0, scn.agent(1).x0)
    sol = c._sol
    again = c.ocp.solve(sol.x_bar[0], np.zeros((1, scn.N + 1, 2)), np.array([False]), sol.w, sol.lam_x, sol.lam_g)
    assert again.accepted and again.iterations <= 1
    assert np.abs(again.w - sol.w).max() < 1e-7


def test_fallback_when_solver_fails(paper):
    scn, d = paper
    c = in_process(scn, d)[3]
    c.on_tick(0, scn.agent(3).x0)
    prev = c.plan
    far = Plan(agent_id=2, step=1, t=0.1, z_tilde=0.3, x_bar=np.full((scn.N + 1, 2), 40.0),
               u_bar=np.zeros((scn.N, 2)))
    c.receive_plan(far)  # agent 2 "plans" 40 m away: the coupling constraint cannot hold
    out = c.on_tick(scn.feedback_rate, scn.agent(3).x0)
    assert out.solve.fallback and c.fallbacks == 1
    assert np.array_equal(out.plan.x_bar[:-1], prev.x_bar[1:])  # Appendix B: tail of the previous plan...
    K, u_ss = d.agents[3].terminal.K, d.agents[3].u_ss
    assert np.allclose(out.plan.u_bar[-1], u_ss - K @ (prev.x_bar[-1] - scn.agent(3).x_des))  # ...then u_loc


def test_infeasible_start_names_agent_and_constraint(tmp_path):
    text = PAPER.read_text().replace("horizon = 2.0", "horizon = 0.5")
    scn = scenario.parse(__import__("tomllib").loads(text), "short.toml")
    d = design(scn)
    c = AgentController(scn, d.agents[2], {1: 0.3, 3: 0.3})
    with pytest.raises(InfeasibleStart, match=r"agent 2: .*terminal set"):
        c.on_tick(0, scn.agent(2).x0)
    p = tmp_path / "short.toml"
    p.write_text(text)
    r = run_cli("sim", p, "--out", tmp_path / "o", "--rerun", "off")
    assert r.returncode == 2 and "Traceback" not in r.stderr and "terminal set" in r.stderr


def test_lower_priority_plan_of_this_step_is_not_used(paper):
    """Algorithm 1: agent 2 uses the shifted step-(k-1) plan of agent 3 even if step k already arrived."""
    scn, d = paper
    c = in_process(scn, d)[2]
    p_old = Plan(agent_id=3, step=0, t=0.0, z_tilde=0.3, x_bar=np.tile([1.0, -3.0], (scn.N + 1, 1)),
                 u_bar=np.zeros((scn.N, 2)))
    p_new = Plan(agent_id=3, step=1, t=0.1, z_tilde=0.3, x_bar=np.tile([9.0, 9.0], (scn.N + 1, 1)),
                 u_bar=np.zeros((scn.N, 2)))
    c.receive_plan(p_old)
    c.receive_plan(p_new)
    Y, active, _ = c._neighbour_trajectories(1)
    assert active[1] and np.allclose(Y[1], [1.0, -3.0])
    assert c.waiting_for(1) == (1,)


def test_report_draws_every_figure_of_the_paper_run(paper_run):
    from tubempc.plant.report import write_report
    paths = write_report(paper_run[1])
    names = {p.name for p in paths}
    assert {"workspace.png", "distances.png", "inputs.png", "report.md"} <= names
    assert {f"agent_{i}_{k}.png" for i in (1, 2, 3) for k in ("tube", "error")} <= names
    assert all(p.stat().st_size > 10_000 for p in paths if p.suffix == ".png")


def test_late_higher_priority_plan_is_replaced_by_its_shifted_previous_plan(paper):
    scn, d = paper
    ctrls = in_process(scn, d)
    out1 = ctrls[1].on_tick(0, scn.agent(1).x0)
    c2 = ctrls[2]
    c2.receive_plan(out1.plan)
    c2.on_tick(0, scn.agent(2).x0)
    assert c2.waiting_for(1) == (1, 3)  # agent 1's step-1 plan and agent 3's step-0 plan are missing
    Y, active, late = c2._neighbour_trajectories(1)  # as if the deadline passed without agent 1's plan
    assert late == 1 and active[0] and not active[1]
    assert np.array_equal(Y[0][:-1], out1.plan.x_bar[1:]) and np.array_equal(Y[0][-1], out1.plan.x_bar[-1])
    out = c2.on_tick(scn.feedback_rate, c2.plan.x_bar[1])
    assert out.solve.late_plans == 1 and c2.late_plans == 1


# ------------------------------------------------------------------ non-finite states are failures

def test_non_finite_state_is_a_world_error(paper):
    """A NaN command makes the next state NaN: the world raises, keeps the last finite state and its tick."""
    scn, _ = paper
    w = World(scn)
    x0 = {i: x.copy() for i, x in w.x.items()}
    with pytest.raises(WorldError, match=r"^agent 2: state became non-finite at t = 0.01 s"):
        w.step({1: np.zeros(2), 2: np.array([np.nan, 0.0]), 3: np.zeros(2)})
    assert w.tick == 0 and all(np.array_equal(w.x[i], x0[i]) for i in x0)


def test_diverging_sim_fails_in_one_line(tmp_path):
    """A disturbance of 1e5 (within the bounds) drives the state to inf in the second tick (the draws of the
    counter-based uniform_ball stream, issue 18): exit 1, one line."""
    p = tmp_path / "diverges.toml"
    p.write_text(PAPER.read_text().replace('disturbance = { name = "paper_sinusoid" }',
                                           'disturbance = { name = "uniform_ball", bound = 1e5 }'))
    code, out, err = run_main("sim", p, "--rerun", "off", "--out", tmp_path / "out")
    assert code == 1 and out == ""
    assert len(err.strip().splitlines()) == 1, err
    assert err.startswith("tubempc sim: failed: agent 2: state became non-finite at t = 0.02 s"), err


def test_summary_reports_a_nan_state_as_a_violation(paper):
    """Python's max(0.0, nan) is 0.0: the summary must not turn a NaN state into 'no violation'."""
    from tubempc.plant.recorder import Recorder
    from tubempc.plant.report import _checks
    scn, d = paper
    rec = Recorder(scn, d)
    for tick, bad in ((0, False), (1, True)):
        states = {a.id: (np.full(2, np.nan) if bad and a.id == 2 else a.x0) for a in scn.agents}
        outs = {a.id: SimpleNamespace(x_bar=a.x0, u_bar=np.zeros(2), u=np.zeros(2)) for a in scn.agents}
        rec.record(tick, tick * 0.01, states, outs, {a.id: np.zeros(2) for a in scn.agents})
    s = rec.summary({"mode": "test"})
    assert s["agents"]["2"]["workspace_violation"] == math.inf
    assert s["agents"]["1"]["workspace_violation"] == 0.0 and s["agents"]["1"]["input_violation"] == 0.0
    assert math.isnan(s["agents"]["2"]["final_error"]) and math.isnan(s["agents"]["1"]["min_neighbour_distance"])

    class Data:
        def summary_agent(self, aid):
            return s["agents"][str(aid)]
    assert "**workspace violated**" in _checks(Data(), 2) and "workspace ok" in _checks(Data(), 1)


@pytest.mark.background(COMPILED_PAPER)
def test_compiled_solver_is_bit_identical_and_run_equals_sim(tmp_path, background):
    """sqpmethod-c (the whole SQP method compiled, called through ctypes) takes the same iterates
    as casadi's sqpmethod: same trajectory bit for bit, same statuses and iteration counts; and
    the multi-process lockstep run with it equals sim."""
    # the background job: sqpmethod's sim of short.toml into vm/, and `tubempc build` of each agent's compiled
    # libraries into the cache, side by side (one compiler per agent)
    p = background / "short.toml"

    vm = background / "vm"
    # then sqpmethod-c's sim and lockstep run, side by side, on those libraries
    procs = [start([*EXE, mode, p, "--out", tmp_path / out, "--rerun", "off", "--solver", "sqpmethod-c"],
                   tmp_path / f"{out}.stderr") for mode, out in (("sim", "c"), ("run", "run"))]
    try:
        wait_all(procs)
    finally:
        reap(procs)
    assert_equals_sim(tmp_path / "c", vm)
    assert_equals_sim(tmp_path / "run", vm)
    solves = {k: list(csv.DictReader(open(d / "solves.csv"))) for k, d in (("vm", vm), ("c", tmp_path / "c"))}
    assert [(s["status"], s["iterations"]) for s in solves["vm"]] == [(s["status"], s["iterations"])
                                                                      for s in solves["c"]]
    assert {s["solver"] for s in solves["c"]} == {"sqpmethod-c"}
