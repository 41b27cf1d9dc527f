"""Collision avoidance (issue 13): the cell rule, the OCP's collision rows, the near rule, the spatial keys on an
in-memory bus and in real processes (lockstep run == sim, bit for bit)."""
from __future__ import annotations

import json
import subprocess
import tomllib
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import assume, given, settings, strategies as st

from tubempc.agents.controller import in_process
from tubempc.agents.ocp import NominalOCP
from tubempc.problem.tube import design
from tubempc.problem import scenario, spatial
from tubempc.problem.dynamics import agent_dynamics
from tubempc.protocol import keys
from tubempc.protocol.codec import encode
from tubempc.protocol.messages import Plan

from harness.bus import RID, RUN, on_bus, sim_rows
from harness.cli import ENV, EXE, ROOT
from harness.equal import assert_equals_sim
from harness.rrd import read_chunks, temporal

CROSSING = ROOT / "scenarios" / "crossing.toml"

coord = st.floats(-1e3, 1e3, allow_nan=False)
point = st.tuples(coord, coord)


@settings(max_examples=300, deadline=None)
@given(q=point, q1=point, p=point, R=st.floats(0.05, 50.0), frac=st.floats(0.0, 1.0))
def test_any_agent_within_reach_publishes_in_a_subscribed_cell(q, q1, p, R, frac):
    """Agent i subscribes to the cells around p_i^m and p_i^{m+1} (radius R = cell size); agent j publishes
    in the cell of p_j. Whenever p_j lies within R of either centre, i has subscribed to j's cell."""
    cells = spatial.cells_touching([q, q1], R, R)
    centre = q if frac < 0.5 else q1
    d = spatial.distance(centre, p)
    target = p if d <= R else tuple(np.asarray(centre) + (np.asarray(p) - centre) * (frac * R / max(d, 1e-300)))
    assume(spatial.distance(centre, target) <= R)  # (the scaling may round just past R)
    assert spatial.cell_of(target, R) in cells
    assert len(spatial.cells_touching([q], R, R)) <= 16  # a disc of radius c meets at most 4 x 4 closed squares


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(point, point), min_size=2, max_size=6))
def test_two_agents_within_reach_share_a_subscribed_cell(plans):
    """Random stage-0/stage-1 positions of several agents: for every pair within reach, each one's publishing
    cell is among the other's subscribed cells."""
    R = 7.5
    subs = [spatial.cells_touching([a, b], R, R) for a, b in plans]
    for i, (ai, bi) in enumerate(plans):
        for j, (aj, _) in enumerate(plans):
            if i != j and min(spatial.distance(ai, aj), spatial.distance(bi, aj)) <= R:
                assert spatial.cell_of(aj, R) in subs[i]


def test_reach_and_distances_follow_their_formulas():
    r = spatial.Reach({1: (0.4, 0.05, 1.0), 2: (0.3, 0.02, 2.0)}, horizon=2.0, delta=0.1)
    s = 0.4 + 0.3 + 0.05 + 0.02 + 0.5 * 3.0 * 0.1
    assert r.safety(1, 2) == pytest.approx(s)
    assert r.near(1, 2) == pytest.approx(s + 3.0 * 2.0)
    assert r.watch(1, 2) == pytest.approx(s + 3.0 * 2.0 + spatial.LAG * 3.0 * 0.1)
    W = s + 2 * 2.0 * (2.0 + spatial.LAG * 0.1)
    assert r.R == pytest.approx(W + 2 * max(1, spatial.LAG - 1) * 2.0 * 0.1 + spatial.MARGIN_STEPS * 2.0 * 0.1)
    assert r.cell == r.R


@pytest.fixture(scope="module")
def crossing():
    scn = scenario.load(CROSSING)
    return scn, design(scn)


def _ocp(scn, d, i, slots):
    a = scn.agent(i)
    ad = d.agents[i]
    return NominalOCP(agent_dynamics(a), n=2, m=2, N=scn.N, delta=scn.delta, x_des=a.x_des, u_ss=ad.u_ss, Q=a.Q,
                      R=a.R, P=ad.terminal.P, eta=ad.terminal.eta, x_box=scn.workspace + np.array([ad.z_tilde,
                                                                                                  -ad.z_tilde]),
                      u_box=ad.input_box_tightened, limits=[], K=ad.terminal.K, slots=slots)


def test_the_collision_rows_are_tightened_by_both_bodies_both_tubes_and_the_sampling_term(crossing):
    scn, d = crossing
    ocp = _ocp(scn, d, 1, 2)
    N = scn.N
    s13 = 0.4 + 0.4 + d.agents[1].z_tilde + d.agents[3].z_tilde + 0.5 * (d.agents[1].speed + d.agents[3].speed) * 0.1
    lbg = ocp.collision_bounds(np.array([s13 ** 2, -np.inf]))
    rows = ocp._collision_rows
    assert rows.shape == (N, 2)
    assert np.all(lbg[rows[:, 0]] == s13 ** 2) and np.all(lbg[rows[:, 1]] == -np.inf)
    assert np.all(ocp._ubg[rows] == np.inf)
    # an obstacle standing on the straight path: the solve keeps s13 from it at every stage 1..N
    x0 = scn.agent(1).x0
    C = np.zeros((2, N + 1, 2))
    C[0] = [0.0, 1.2]
    w0 = ocp.cold_start(x0)
    sol = ocp.solve(x0, np.zeros((0, N + 1, 2)), np.zeros(0, bool), w0, collide=(C, np.array([s13 ** 2, -np.inf])))
    assert sol.accepted
    gaps = np.linalg.norm(sol.x_bar[1:] - C[0, 1:], axis=1)
    assert gaps.min() >= s13 - 1e-6
    free = ocp.solve(x0, np.zeros((0, N + 1, 2)), np.zeros(0, bool), w0, collide=(C, np.array([-np.inf, -np.inf])))
    assert np.linalg.norm(free.x_bar[1:] - C[0, 1:], axis=1).min() < s13  # relaxed: straight through it


def test_the_controller_puts_near_agents_in_slots_with_algorithm_1s_plans(crossing):
    scn, d = crossing
    ctrls = in_process(scn, d)
    c4 = ctrls[4]
    assert scn.graph[1] == (2,) and 3 not in scn.graph[1]  # 1 and 3 start out of each other's range
    plans = {}
    for i in (1, 2, 3):
        plans[i], _ = ctrls[i].make_plan(0, scn.agent(i).x0)
        for c in ctrls.values():
            c.receive_plan(plans[i])
    assert c4.near(0) == [1, 2, 3]
    C, lower = c4._collision_trajectories(0)
    for k, j in enumerate((1, 2, 3)):  # higher priority: their step-0 plans
        assert np.array_equal(C[k], plans[j].x_bar)
        assert lower[k] == c4.reach.safety(4, j) ** 2
    C1, lower1 = ctrls[1]._collision_trajectories(0)
    assert np.all(lower1 == -np.inf)  # step 0, lower priority: enforced by the lower ones


def test_no_overlap_with_the_constraint_and_overlap_without(crossing):
    scn, d = crossing
    on = sim_rows(scn, d).separation()
    off_scn = replace(scn, collision_avoidance=False, collision_slots=0)
    rec = sim_rows(off_scn, design(off_scn))
    rec.scn = scn
    off = rec.separation()
    assert on["collision"] is False and on["min_separation"] > 0
    assert off["collision"] is True and off["min_separation"] < -0.3


def test_far_groups_never_hear_each_other_and_the_sessions_equal_sim():
    """Two crossings 30 apart: on the bus (lockstep through the sessions) the run equals sim, and no agent of
    one group ever subscribes to a cell the other publishes in."""
    doc = tomllib.loads(CROSSING.read_text())
    doc["problem"]["workspace"] = [[-6.0, 36.0], [-6.0, 6.0]]
    doc["problem"]["duration"] = 3.0
    far = [{**a, "id": a["id"] + 4, "x0": [a["x0"][0] + 30, a["x0"][1]], "x_des": [a["x_des"][0] + 30, a["x_des"][1]]}
           for a in doc["agent"]]
    doc["agent"] += far
    scn = scenario.parse(doc, "crossing8")
    d = design(scn)
    ref = sim_rows(scn, d)
    bus, plant, agents = on_bus(scn, d)
    published = {i: set() for i in scn.ids}
    subscribed = {i: set() for i in scn.ids}

    def spy(b):
        for i, p in agents.items():
            subscribed[i] |= p.s.near_cells
            if p.s.ctrl is not None and p.s.ctrl.plan is not None:
                pos = p.s.ctrl.plan.x_bar[0]
                published[i].add(spatial.cell_of(pos, p.s.ctrl.reach.cell))
    bus.run(plant, each=spy)
    assert plant.finished.status == "completed", plant.logs
    assert_equals_sim(plant.s.rec, ref)
    left, right = {1, 2, 3, 4}, {5, 6, 7, 8}
    for a, b in ((left, right), (right, left)):
        assert not set().union(*(subscribed[i] for i in a)) & set().union(*(published[j] for j in b))
        for i in a:  # a plan once received stays until a newer one of the same agent replaces it
            assert all(not agents[i].s.ctrl.near_inbox[j] for j in b)


def test_near_plans_are_validated_like_plans(crossing):
    """Agent 3's cell, which agent 1 subscribes to: a plan whose position is in another cell, one of another run,
    one of the wrong size are rejected and counted; the run goes on."""
    scn, d = crossing
    s = replace(scn, duration=3 * scn.delta)
    ref = sim_rows(s, d)
    bus, plant, agents = on_bus(s, d)
    N = s.N
    sent = []

    def attack(b):
        if plant.s.phase == "running" and not sent:
            c = agents[1].s.ctrl.reach.cell
            cell = spatial.cell_of([1.8, 1.0], c)
            assert cell in agents[1].s.near_cells
            x, away = np.tile([1.8, 1.0], (N + 1, 1)), np.tile([1.8 + 2 * c, 1.0], (N + 1, 1))
            for run_id, xb in ((RID, away), (7, x), (RID, np.zeros((N + 1, 3)))):
                b.inject(keys.near(RUN, *cell, 3), encode(Plan(run_id=run_id, agent_id=3, step=0, t=0.0, z_tilde=0.1,
                                                               x_bar=xb, u_bar=np.zeros((N, 2)))))
            sent.append(1)
    bus.run(plant, each=attack)
    assert plant.finished.status == "completed" and sent
    assert agents[1].s.counters["rejected"] == 3
    assert any("not the cell of its position" in t for t in agents[1].logs)
    assert_equals_sim(plant.s.rec, ref)


def test_run_lockstep_with_agents_sharing_processes_equals_sim(tmp_path, crossing):
    """Real processes and Zenoh on loopback: agents 1-2 in one process, 3-4 in another; 1 and 3 start out of
    range and meet in the middle; near-key plans cross processes and are routed within them."""
    scn, d = crossing
    outs = {}
    for mode in ("sim", "run"):
        out = tmp_path / mode
        extra = ["--agents-per-process", "2"] if mode == "run" else []
        r = subprocess.run(EXE + [mode, str(CROSSING), "--out", str(out), "--rerun", "off", *extra], cwd=ROOT,
                           env=ENV, capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        outs[mode] = out
    assert_equals_sim(outs["run"], outs["sim"])
    s = json.loads((outs["run"] / "summary.json").read_text())["run"]
    assert s["collision"] is False and s["min_separation"] > 0 and s["min_separation_pairs"]["1-3"] > 0
    assert s["rejected_messages"] == 0 and s["fallbacks"] == 0


def test_scenario_keys_are_checked():
    doc = tomllib.loads(CROSSING.read_text())
    for bad, where in (({"collision_avoidance": 1}, "collision_avoidance"),
                       ({"collision_avoidance": False, "collision_slots": 2}, "collision_slots"),
                       ({"collision_slots": 9}, "collision_slots"),
                       ({"exchange": "triggered"}, "exchange")):
        with pytest.raises(scenario.ScenarioError) as e:
            scenario.parse({**doc, "problem": {**doc["problem"], **bad}})
        assert where in str(e.value)
    assert scenario.parse(doc).collision_slots == 3  # min(agents - 1, 8)
    assert keys.cell_of_key(keys.near(RUN, -3, 12, 4)) == (-3, 12)
    assert keys.agent_id_of(keys.near(RUN, -3, 12, 4)) == 4
    assert keys.cell_of_key(keys.plan(RUN, 4)) is None


def test_the_rerun_view_shows_the_safety_discs(tmp_path):
    """`sim --rerun save` with the option on: every agent's safety disc (r_i + z_i around x_bar) at every step."""
    r = subprocess.run(EXE + ["sim", str(CROSSING), "--out", str(tmp_path), "--rerun", "save"], cwd=ROOT, env=ENV,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    scn = scenario.load(CROSSING)
    chunks = read_chunks(tmp_path / "run.rrd")
    d = design(scn)
    for a in scn.agents:
        base = f"/workspace/agent/{a.id}/safety"
        static = [rb for rb, is_static in chunks[base] if is_static and "Ellipses2D:half_sizes" in rb.schema.names]
        half = static[0].column("Ellipses2D:half_sizes").to_pylist()[0][0]
        np.testing.assert_allclose(half, [a.radius + d.agents[a.id].z_tilde] * 2, rtol=1e-6)
        idx, centres = temporal(chunks, base, "Ellipses2D:centers")
        assert idx["step"] == list(range(scn.steps + 1))
        np.testing.assert_allclose(centres[0][0], a.x0, atol=1e-6)


def test_a_near_only_agent_whose_token_went_and_came_back_is_avoided_again(crossing):
    """Agent 3 is near agent 1 but not its neighbour. Agent 1 sees 3's liveliness token go (a link between their
    hosts down a moment) and come back while 3 runs on: it stops avoiding 3, and takes it back at 3's next near
    plan. Before, 3 stayed in `ctrl.lost` (only a neighbour's plan took an agent back) and was never avoided again."""
    scn, d = crossing
    s = replace(scn, duration=25 * scn.delta)
    bus, plant, agents = on_bus(s, d)
    c1 = lambda: agents[1].s.ctrl  # noqa: E731 - made at the start
    token = keys.agent_alive(RUN, 3)
    seen = {"gone": None, "back": None}
    near = {}  # step -> agents agent 1 avoids at that step

    def each(b):
        step = plant.s.world.tick // s.feedback_rate
        if c1() is not None and plant.s.phase == "running":
            near.setdefault(step, c1().near(step) if step in c1().plans else None)
        if step == 3 and seen["gone"] is None:
            agents[1].inbox.append(("live", token, False))
            seen["gone"] = step
        elif step == 6 and seen["back"] is None:
            assert 3 in c1().lost and 3 not in c1().near(step)  # dropped: no longer avoided
            agents[1].inbox.append(("live", token, True))
            seen["back"] = step
    bus.run(plant, each=each)
    assert plant.finished.status == "completed", plant.logs
    assert any("agent 3 left the run; it is no longer avoided" in t for t in agents[1].logs)
    assert 3 not in c1().lost, agents[1].logs
    assert any("agent 3 is back; it is avoided again" in t for t in agents[1].logs), agents[1].logs
    avoided = [k for k, js in near.items() if js and 3 in js and k > seen["back"]]
    assert avoided, near  # they cross in the middle: 3 is in agent 1's collision slots again
    assert c1().near_inbox[3]


def test_an_agent_that_leaves_a_collision_run_crashes_nobody(crossing):
    """Agent 3's process goes (its token with it) mid-run: agents 1 and 2, which avoid it without being its
    neighbours, raised KeyError in ctrl.drop (the notices are kept for neighbours only); now every other agent
    ends the run, 4 having dropped its coupling to 3 and 1, 2 no longer avoiding it."""
    scn, d = crossing
    s = replace(scn, duration=12 * scn.delta)
    bus, plant, agents = on_bus(s, d)

    def each(b):
        if plant.s.world.tick == 5 * s.feedback_rate and agents[3] in b.peers:
            b.remove(agents[3])
    bus.run(plant, each=each)
    assert plant.finished.status == "completed", plant.logs
    for i in (1, 2):
        assert any("agent 3 left the run; it is no longer avoided" in t for t in agents[i].logs), agents[i].logs
    assert any("neighbour 3 left the run" in t for t in agents[4].logs), agents[4].logs
    assert all(agents[i].finished is not None and agents[i].finished.status == "completed" for i in (1, 2, 4))


def test_kill_9_of_an_agent_in_a_collision_run_the_others_finish(tmp_path):
    """Real processes, lockstep: agent 3 of crossing killed mid-run. Agents 1 and 2 avoid it without being its
    neighbours; they died of a KeyError in ctrl.drop when its token went. Now all three finish the run."""
    from harness.cluster import Cluster, wait_for_t
    doc = CROSSING.read_text().replace("duration = 10.0", "duration = 3.0", 1)
    scn_file = tmp_path / "crossing.toml"
    scn_file.write_text(doc)
    c = Cluster(tmp_path / "c", scenario=scn_file, ids=(1, 2, 3, 4))
    try:
        for who in ("plant", 1, 2, 3, 4):
            c.start(who)
        wait_for_t(c.out, 1.0)
        c.kill_9(3)
        s = c.wait()
    finally:
        c.kill()
    assert s["run"]["status"] == "completed" and [e["agent"] for e in s["run"]["left"]] == [3], s["run"]
