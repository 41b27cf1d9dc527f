"""Event-triggered plan exchange (issue 13, first half): the notice, the trigger, the tightened limit, the design
check, the sessions on the in-memory bus and a lockstep `tubempc run` against `tubempc sim`."""
from __future__ import annotations

import dataclasses
import re
import subprocess
import tomllib

import msgpack
import numpy as np
import pytest

from tubempc.agents.controller import in_process
from tubempc.problem.tube import DesignError, design
from tubempc.problem import scenario
from tubempc.problem.graph import coupling_limit
from tubempc.protocol import keys
from tubempc.protocol.codec import ProtocolError, decode, encode
from tubempc.protocol.messages import Plan, SolveInfo, Unchanged, hold_shift

from harness.bus import RID, RUN, on_bus, short, sim_rows
from harness.cli import ENV, EXE, PAPER, ROOT, run_cli
from harness.equal import assert_equals_sim

INFO = SolveInfo(step=4, status="Solve_Succeeded", iterations=3, solve_time_s=0.001, fallback=False, late_plans=0,
                 rejected=0, solver="sqpmethod", attempt_times_s=(0.001,))


def triggered(text: str, deltas, exchange: str = "triggered") -> str:
    """A scenario text with exchange = ... and trigger = delta_j in every [[agent]] (deltas: id -> delta)."""
    text = text.replace("[problem]\n", f'[problem]\nexchange = "{exchange}"\n', 1)
    return re.sub(r"^id = (\d+)\n", lambda m: f"{m.group(0)}trigger = {deltas[int(m.group(1))]!r}\n", text,
                  flags=re.M)


def paper(delta: float, exchange: str = "triggered", **problem) -> scenario.Scenario:
    scn = scenario.parse(tomllib.loads(triggered(PAPER.read_text(), {1: delta, 2: delta, 3: delta}, exchange)),
                         "paper-triggered.toml")
    return dataclasses.replace(scn, **problem)


# ---------------------------------------------------------------- the notice on the wire

def test_notice_round_trips_and_bad_fields_are_rejected():
    u = Unchanged(agent_id=2, step=4, since=1, solve=INFO, run_id=7)
    data = encode(u)
    assert decode(data, expect=Unchanged, key_agent_id=2) == u
    assert decode(data, expect=(Plan, Unchanged)) == u
    assert len(data) < 250  # a plan of the paper's scenario is 912 bytes
    wire = msgpack.unpackb(data, raw=False)
    bad = [({"since": 4}, "Unchanged.since: 4 is not below step 4"), ({"since": -1}, "Unchanged.since: -1 out of range"),
           ({"step": 1.5}, "Unchanged.step: expected int"), ({"solve": None}, "Unchanged.solve: expected SolveInfo map"),
           ({"agent_id": 0}, "Unchanged.agent_id: 0 out of range"), ({"extra": 1}, "unexpected field 'extra'")]
    for change, msg in bad:
        with pytest.raises(ProtocolError, match=re.escape(msg)):
            decode(msgpack.packb({**wire, **change}, use_bin_type=True))
    no_solve = {k: v for k, v in wire.items() if k != "solve"}
    with pytest.raises(ProtocolError, match="missing field 'solve'"):
        decode(msgpack.packb(no_solve, use_bin_type=True))
    with pytest.raises(ProtocolError, match="expected Plan, got Unchanged"):
        decode(data, expect=Plan)
    with pytest.raises(ProtocolError, match="agent id 2 arrived on key of agent 3"):
        decode(data, key_agent_id=3)
    with pytest.raises(ProtocolError, match="stale step 4"):
        decode(data, after=4)
    with pytest.raises(ProtocolError, match="since: 9 is not below step 4"):
        encode(dataclasses.replace(u, since=9))


# ---------------------------------------------------------------- scenario keys and design

@pytest.mark.parametrize("value, what", [(-0.1, "must be non-negative"), ('"x"', "expected a finite number"),
                                         ("inf", "expected a finite number"), ("nan", "expected a finite number")])
def test_a_bad_trigger_is_a_one_line_error(tmp_path, value, what):
    p = tmp_path / "bad.toml"
    p.write_text(PAPER.read_text().replace("x0 = [-2.5, -0.2]", f"x0 = [-2.5, -0.2]\ntrigger = {value}"))
    r = run_cli("design", p)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert f"agent[id=2].trigger: {what}" in r.stderr


def test_exchange_is_validated_and_defaults_to_always():
    assert scenario.load(PAPER).exchange == "always" and scenario.load(PAPER).agents[0].trigger == 0.0
    with pytest.raises(scenario.ScenarioError, match="problem.exchange: expected one of 'always', 'triggered'"):
        paper(0.1, exchange="sometimes")


def test_the_tightening_formula_and_the_controllers_limits():
    assert coupling_limit(5.0, 0.01, 0.3, 0.25, 0.2) == pytest.approx(5.0 - 0.01 - 0.3 - 0.25 - 0.2)
    assert coupling_limit(5.0, 0.01, 0.3, 0.25) == coupling_limit(5.0, 0.01, 0.3, 0.25, 0.0)
    for exchange, extra in (("triggered", 0.2), ("always", 0.0)):  # with "always" a trigger changes nothing
        scn = paper(0.2, exchange)
        d = design(scn)
        c = in_process(scn, d)[2]
        want = [coupling_limit(5.0, 0.01, d.agents[2].z_tilde, d.agents[j].z_tilde, extra) for j in (1, 3)]
        assert np.allclose(c.ocp.limits, want) and c.neighbours == (1, 3)
        c.set_neighbour_z({1: 0.3, 3: 0.3}, {1: 0.5, 3: 0.0})  # announced over the network
        assert c.ocp.limits[0] == pytest.approx(5.0 - 0.01 - d.agents[2].z_tilde - 0.3 - (0.5 if extra else 0.0))


def test_design_prints_the_largest_trigger_and_rejects_a_larger_one(tmp_path):
    d = design(paper(0.1))
    assert d.trigger_max[1] == pytest.approx(1.25, abs=1e-3) and d.trigger_max[2] == pytest.approx(0.569, abs=1e-3)
    r = run_cli("design", PAPER)
    assert "trigger delta_j must stay below 1: 1.25, 2: 0.569, 3: 0.569" in r.stdout
    p = tmp_path / "big.toml"
    p.write_text(triggered(PAPER.read_text(), {1: 0.1, 2: 0.1, 3: 0.6}))
    r = run_cli("design", p)
    assert r.returncode == 2 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert "agents 2-3: agent[id=3].trigger = 0.6 is too large" in r.stderr and "below 0.569" in r.stderr
    with pytest.raises(DesignError):
        design(paper(0.6))
    p.write_text(triggered(PAPER.read_text(), {1: 0.1, 2: 0.1, 3: 0.6}, "always"))  # not used: no check
    assert run_cli("design", p).returncode == 0


# ---------------------------------------------------------------- the trigger

def test_a_plan_within_delta_of_the_shifted_last_sent_plan_is_a_notice_beyond_it_the_plan():
    scn = paper(0.05)
    d = design(scn)
    c = in_process(scn, d)[1]
    p0, s0 = c.make_plan(0, scn.agent(1).x0)
    assert c.outgoing(p0, s0) is p0 and c.sent is p0  # nothing sent yet: the plan
    y1 = hold_shift(p0.x_bar, 1)
    assert np.array_equal(y1[-2:], p0.x_bar[[-1, -1]])  # the last point held
    within = dataclasses.replace(p0, step=1, x_bar=y1 + np.array([0.0499, 0.0]))  # just within delta
    note = c.outgoing(within, INFO)
    assert isinstance(note, Unchanged) and (note.step, note.since, note.solve) == (1, 0, INFO) and c.sent is p0
    y3 = hold_shift(p0.x_bar, 3)
    bump = y3.copy()
    bump[7] += [0.0, 0.0501]  # one stage beyond delta
    beyond = dataclasses.replace(p0, step=3, x_bar=bump)
    assert c.outgoing(beyond, INFO) is beyond and c.sent is beyond
    assert isinstance(c.outgoing(dataclasses.replace(p0, step=4, x_bar=hold_shift(bump, 1)), INFO), Unchanged)
    c_always = in_process(paper(0.05, "always"), design(paper(0.05, "always")))[1]
    assert c_always.outgoing(within, INFO) is within  # exchange = "always": every plan goes out


def test_a_notice_is_the_last_sent_plan_shifted_even_when_it_overtakes_that_plan():
    scn = paper(0.05)
    d = design(scn)
    cs = in_process(scn, d)
    p0, _ = cs[1].make_plan(0, scn.agent(1).x0)
    p2 = dataclasses.replace(p0, step=2, t=0.2, x_bar=p0.x_bar + 0.01)
    c = cs[2]
    c.receive(p0)
    c.receive(Unchanged(agent_id=1, step=3, since=2, solve=INFO))  # before the plan it refers to
    assert 3 not in c.inbox[1]
    c.receive(p2)
    assert np.array_equal(c.inbox[1][3].x_bar, hold_shift(p2.x_bar, 1)) and c.inbox[1][3].step == 3
    c.receive(Unchanged(agent_id=1, step=4, since=2, solve=INFO))
    assert np.array_equal(c.inbox[1][4].x_bar, hold_shift(p2.x_bar, 2))
    c.receive(Unchanged(agent_id=3, step=4, since=0, solve=INFO))  # 3's, but no plan of 3 yet: kept for later
    assert 4 not in c.inbox[3] and c.notices[3] == {4: 0}


# ---------------------------------------------------------------- sessions and the runtime

def test_a_notice_unblocks_the_lower_priority_neighbour_on_the_bus():
    s5 = short(paper(0.3), 5)
    des = design(s5)
    ref = sim_rows(s5, des)
    assert ref.exchange[1]["notices_sent"] == 5 and ref.exchange[1]["plans_sent"] == 1  # steps 1-5: notices
    bus, plant, agents = on_bus(s5, des)
    seen = []
    s2 = agents[2].s
    deliver = s2.receive_message

    def watched(key, data, now):  # agent 2 waits for agent 1's step-k plan; a notice is what comes
        m = decode(data) if key == keys.plan(RUN, 1) else None
        before = s2.ctrl.waiting_for(m.step) if isinstance(m, Unchanged) else None
        out = deliver(key, data, now)
        if before is not None:
            seen.append((m.step, before, s2.ctrl.waiting_for(m.step), s2.can_work()))
        return out
    s2.receive_message = watched
    bus.run(plant)
    assert plant.finished.status == "completed", plant.logs
    assert [k for k, *_ in seen] == [1, 2, 3, 4, 5]
    assert all(before == (1,) and after == () and go for _, before, after, go in seen)  # unblocked at once
    rec = plant.s.rec
    assert_equals_sim(rec, ref)
    for i in s5.ids:
        assert {k: v for k, v in rec.exchange[i].items() if "sent" in k} == \
            {k: v for k, v in ref.exchange[i].items() if "sent" in k}
    assert sorted(s[:5] for s in rec.solves) == sorted(s[:5] for s in ref.solves)  # every solve recorded


def test_a_notice_in_a_run_that_always_sends_plans_is_rejected():
    s3 = short(scenario.load(PAPER), 3)
    des = design(s3)
    bus, plant, agents = on_bus(s3, des)
    note = encode(Unchanged(agent_id=1, step=1, since=0, solve=dataclasses.replace(INFO, step=1), run_id=RID))
    sent = []

    def inject(b):
        if plant.s.phase == "running" and not sent:
            sent.append(1)
            b.inject(keys.plan(RUN, 1), note)
    bus.run(plant, each=inject)
    assert plant.finished.status == "completed"
    assert agents[2].s.counters["rejected"] == 1 and plant.s.stats.rejected == 1
    assert any("exchange = 'always'" in line for line in agents[2].logs)


def test_run_lockstep_equals_sim_with_triggered_exchange(tmp_path):
    p = tmp_path / "paper-triggered.toml"
    p.write_text(triggered(PAPER.read_text(), {1: 0.01, 2: 0.01, 3: 0.01}).replace("duration = 10.0", "duration = 4.0"))
    outs = {}
    for mode in ("sim", "run"):
        outs[mode] = tmp_path / mode
        r = subprocess.run(EXE + [mode, str(p), "--out", str(outs[mode]), "--rerun", "off"], cwd=ROOT, env=ENV,
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
    assert_equals_sim(outs["run"], outs["sim"])
    import json
    sa, sb = (json.loads((outs[m] / "summary.json").read_text()) for m in ("sim", "run"))
    for i in sa["agents"]:
        x, y = sa["agents"][i], sb["agents"][i]
        assert (x["plans_sent"], x["notices_sent"]) == (y["plans_sent"], y["notices_sent"])
        assert x["plans_sent"] > 1 and x["notices_sent"] > 1 and x["plans_sent"] + x["notices_sent"] == 41
        assert not y["tube_violated"] and y["max_neighbour_distance"] < y["distance_limit"]
        assert y["workspace_violation"] == 0 and y["input_violation"] == 0
