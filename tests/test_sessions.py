"""The protocol sessions driven directly, without Zenoh, on the in-memory bus of tests/harness/bus.py."""
from __future__ import annotations

import pickle
from dataclasses import replace

import msgpack
import numpy as np
import pytest

from tubempc.problem.tube import design
from tubempc.plant.recorder import Recorder
from tubempc.problem import scenario
from tubempc.protocol import keys
from tubempc.protocol.actions import Publish
from tubempc.protocol.codec import decode, encode
from tubempc.protocol.messages import Command, Control, Plan, States
from tubempc.agents import session as agent_session
from tubempc.agents.session import commands_message, quick_commands
from tubempc.plant import session as plant_session
from tubempc.plant.session import PlantSession
from tubempc.protocol.machine import Machine, PhaseError

from harness.bus import RID, RUN, Bus, agent, cmds, on_bus, short, sim_rows
from harness.cli import PAPER
from harness.equal import assert_equals_sim


def test_lockstep_through_the_sessions_equals_sim_whatever_the_join_order(scn, des):
    s5 = short(scn)
    ref = sim_rows(s5, des)
    for order in (["plant", 1, 2, 3], [3, 1, "plant", 2], [2, 3, 1, "plant"]):
        bus = Bus()
        peers = {}
        for who in order:
            peers[who] = bus.add(who, PlantSession(s5, des, RUN) if who == "plant" else agent(s5, des, who))
        bus.run(peers["plant"])
        assert peers["plant"].finished.status == "completed", peers["plant"].logs
        rec = peers["plant"].s.rec
        assert_equals_sim(rec, ref)
        assert sorted(s[:5] for s in rec.solves) == sorted(s[:5] for s in ref.solves)  # but the solve times
        assert all(peers[i].finished.status == "completed" for i in s5.ids)


def test_a_start_that_is_repeated_or_duplicated_changes_nothing(scn, des):
    s3 = short(scn, 3)
    ref = sim_rows(s3, des)
    bus, plant, agents = on_bus(s3, des)
    start = encode(Control(kind="start", roster=s3.ids, run_id=RID))

    def dup(b):
        if b.now < 0.01:
            b.inject(keys.control(RUN), start)
    bus.run(plant, each=dup)
    assert plant.finished.status == "completed"
    assert_equals_sim(plant.s.rec, ref)


def test_messages_from_the_future_of_the_wrong_size_or_outside_the_box_are_rejected_and_harmless(scn, des):
    s4 = short(scn, 4)
    ref = sim_rows(s4, des)
    bus, plant, agents = on_bus(s4, des)
    N = s4.N
    bad = [
        (keys.states(RUN), encode(States(run_id=RID, tick=500, t=0.0, x=np.zeros(6)))),  # the future
        (keys.states(RUN), encode(States(run_id=RID, tick=1, t=0.0, x=np.zeros(7)))),  # wrong size
        (keys.plan(RUN, 1), encode(Plan(run_id=RID, agent_id=1, step=50, t=0.0, z_tilde=0.3,
                                        x_bar=np.zeros((N + 1, 2)), u_bar=np.zeros((N, 2))))),
        (keys.plan(RUN, 1), encode(Plan(run_id=RID, agent_id=1, step=1, t=0.0, z_tilde=0.3,
                                        x_bar=np.zeros((N + 1, 3)), u_bar=np.zeros((N, 2))))),
        (keys.cmds(RUN, [2]), cmds(Command(run_id=RID, agent_id=2, tick=0, u=np.array([50.0, 0.0]), x_bar=np.zeros(2),
                                           u_bar=np.zeros(2)))),  # outside U
        (keys.cmds(RUN, [2]), cmds(Command(run_id=RID, agent_id=2, tick=0, u=np.zeros(3), x_bar=np.zeros(2),
                                           u_bar=np.zeros(3)))),
        (keys.cmds(RUN, [2]), cmds(Command(run_id=RID, agent_id=2, tick=40, u=np.zeros(2), x_bar=np.zeros(2),
                                           u_bar=np.zeros(2)))),
        (keys.cmds(RUN, [2]), cmds(Command(run_id=RID, agent_id=3, tick=0, u=np.zeros(2), x_bar=np.zeros(2),
                                           u_bar=np.zeros(2)))),  # agent 3's command on agent 2's key
        (keys.cmds(RUN, [9]), b"\x93garbage"),
    ]
    sent = []

    def attack(b):
        if plant.s.phase == "running" and not sent:
            for k, d in bad:
                b.inject(k, d)
            sent.append(1)
    bus.run(plant, each=attack)
    assert plant.finished.status == "completed"
    assert_equals_sim(plant.s.rec, ref)
    assert agents[2].s.counters["rejected"] == 4  # two States, two plans of agent 1
    assert plant.s.stats.rejected == 7  # the same two plans (it hears every plan), five commands
    assert agents[1].s.counters["rejected"] == agents[3].s.counters["rejected"] == 2  # the two States


def test_a_lost_neighbour_is_dropped_and_the_run_goes_on_in_realtime(scn, des):
    s6 = short(scn, 6)
    bus, plant, agents = on_bus(s6, des, clock="realtime")
    gone = []

    def kill(b):
        if not gone and plant.s.world.tick >= 15:
            b.remove(agents[3])
            gone.append(b.now)
    bus.run(plant, each=kill)
    assert gone
    assert any("neighbour 3 left" in t for t in agents[2].logs)
    assert agents[2].s.ctrl.lost == {3}
    assert plant.finished.status == "completed" and plant.s.lost == {3}
    assert plant.s.rec.counters["lost_agents"] == 1


def test_in_realtime_the_clock_starts_once_every_step_1_plan_is_in_or_a_sampling_period_after_tick_0(scn, des):
    """Tick 1 goes out when tick 0 has its commands and every agent's step-1 plan is in (plan 1 needs no
    measurement past x(0), so the first warm solves are off the clock as tick 0's cold ones are); where the plans
    do not come, a sampling period after tick 0 had its commands. The run is the same run either way."""
    s4 = short(scn, 4)
    rows = []
    for cut in (False, True):
        bus, plant, agents = on_bus(s4, des, clock="realtime")
        if cut:
            bus.drop = lambda peer, key: peer.name == "plant" and key.endswith("/plan") and plant.s.world.tick == 0
        seen = {}

        def watch(b):
            if plant.s.world.tick == 0 and plant.s.complete_at is not None:
                seen.setdefault("complete", plant.s.complete_at)
            if plant.s.world.tick >= 1 and "plans" not in seen:
                seen["plans"], seen["at"] = {i for i in s4.ids if (i, 1) in plant.s.recorded}, b.now
        bus.run(plant, each=watch)
        assert plant.finished.status == "completed", plant.logs
        assert plant.s.rec.counters["missed_commands"] == 0
        if cut:
            assert seen["plans"] == set() and seen["at"] >= seen["complete"] + s4.delta
        else:
            assert seen["plans"] == set(s4.ids) and seen["at"] < seen["complete"] + s4.delta
        rows.append(plant.s.rec.data.tobytes())
    assert rows[0] == rows[1]  # the same trajectory, bit for bit: only the wall time of tick 1 moved


def test_an_agent_whose_commands_alone_are_cut_off_is_told_so_and_rejoins(scn, des):
    """realtime: agent 3's commands do not reach the plant for 1.5 sampling periods while it still gets
    every state (a link cut toward the plant alone: it sees no gap). The plant drives its body with
    u_loc and lists it as lost in its States; agent 3 starts over from the measurement and is taken back."""
    s10 = short(scn, 10)
    bus, plant, agents = on_bus(s10, des, clock="realtime")
    bus.drop = lambda peer, key: peer.name == "plant" and key == keys.cmds(RUN, [3]) and 15 <= plant.s.world.tick < 30
    seen = []  # agent 3's phases, as they change

    def watch(b):
        if not seen or seen[-1] != agents[3].s.phase:
            seen.append(agents[3].s.phase)
    bus.run(plant, each=watch)
    assert plant.finished.status == "completed", plant.logs
    assert seen[-3:] == ["running", "restarting", "running"], seen  # the restart, named, and back
    c = plant.s.rec.counters
    assert c["unreachable"] == 1 and plant.s.lost == set(), plant.logs
    assert any("agent 3 rejoined the run" in t for t in plant.logs), plant.logs
    assert any("the plant drives its body with the safe input" in t for t in agents[3].logs), agents[3].logs
    assert agents[3].finished.status == "completed"


def test_a_rejoined_agent_whose_first_plan_is_late_is_not_dropped_again(scn, des):
    """As above, and agent 3's first plan after its restart takes 1.5 ticks to solve, so its first command
    misses its tick (it is solved from that tick's state). The plant gives its body u_loc for that tick and
    keeps it: one strike, not a whole sampling period, and never a loop of restarts (each would lose the
    plans of three instants)."""
    s10 = short(scn, 10)
    bus, plant, agents = on_bus(s10, des, clock="realtime")
    c3 = agents[3].s
    bus.solve_delay = lambda i, step: 0.015 if i == 3 and c3.ctrl.plan is None and step > 0 else 0.0
    bus.drop = lambda peer, key: peer.name == "plant" and key == keys.cmds(RUN, [3]) and 15 <= plant.s.world.tick < 30
    bus.run(plant)
    assert plant.finished.status == "completed", plant.logs
    assert plant.s.rec.counters["unreachable"] == 1 and plant.s.lost == set() and plant.s.rejoined == set(), plant.logs
    assert sum("the plant drives its body with the safe input" in t for t in agents[3].logs) == 1, agents[3].logs
    recorded = {(s[0], s[1]) for s in plant.s.rec.solves}
    gap = [k for k in range(s10.steps + 1) if (3, k) not in recorded]
    assert len(gap) <= 3 and all((i, k) in recorded for i in (1, 2) for k in range(s10.steps + 1)), gap


def test_neighbours_dropped_together_restart_together_without_waiting_for_each_other(scn, des):
    """realtime: every agent's commands are cut off at once (a host of all three, stalled), so all three
    restart at the same instant. A lower-priority neighbour makes no plan of the instant before its
    restart, so the first plans must not wait for it (they did, and no agent ever came back)."""
    s10 = short(scn, 10)
    bus, plant, agents = on_bus(s10, des, clock="realtime")
    bus.drop = lambda peer, key: peer.name == "plant" and key.startswith(keys.cmds_all(RUN)[:-1]) \
        and 15 <= plant.s.world.tick < 30
    bus.run(plant)
    assert plant.finished.status == "completed", plant.logs
    assert plant.s.rec.counters["unreachable"] == 3 and plant.s.lost == set(), plant.logs
    assert sum("rejoined the run" in t for t in plant.logs) == 3, plant.logs
    assert plant.s.rejoined == set()  # each of them answered again, on its own plans
    assert all((i, s10.steps) in {(s[0], s[1]) for s in plant.s.rec.solves} for i in s10.ids)


def test_the_plant_leaving_ends_an_agent_with_a_clear_reason(scn, des):
    s3 = short(scn, 3)
    bus, plant, agents = on_bus(s3, des)
    while plant.s.world.tick < 5:
        if not bus.step():
            bus.now += 0.001
    bus.remove(plant)
    for _ in range(15):  # past the grace for a `stop` that may still be on its way
        bus.step()
        bus.now += 0.1
    assert agents[1].finished.status == "failed" and "the plant left the run" in agents[1].finished.reason


def test_a_plan_not_ready_in_time_is_replaced_by_the_candidate_and_published(scn, des):
    """realtime: agent 2 never gets agent 1's step-2 plan (dropped), so at its tick it publishes
    the Appendix B candidate as its own step-2 plan; agent 3 uses that."""
    s4 = short(scn, 4)
    bus, plant, agents = on_bus(s4, des, clock="realtime")
    bus.drop = lambda peer, key: peer.name == 2 and key == keys.plan(RUN, 1) and agents[1].s.ctrl.plan.step == 2
    bus.run(plant)
    assert plant.finished.status == "completed"
    assert agents[2].s.counters["candidates"] >= 1
    c2 = agents[2].s.ctrl
    assert any(s == 2 for s in agents[3].s.ctrl.inbox[2])
    fallbacks = [s for s in plant.s.rec.solves if s[0] == 2 and s[6]]
    assert fallbacks and fallbacks[0][1] == 2 and c2.fallbacks >= 1


def test_a_solve_that_ends_after_its_plan_was_replaced_is_dropped_and_feedback_never_waits(scn, des):
    """realtime: agent 2's step-2 solve takes two sampling periods (as in a solver process that fell
    behind); the feedback goes on, the candidate becomes its step-2 plan, and the late solution is
    dropped and counted, never published over the plan its neighbours already use."""
    s5 = short(scn, 5)
    bus, plant, agents = on_bus(s5, des, clock="realtime")
    bus.solve_delay = lambda i, step: 2 * s5.delta if (i, step) == (2, 2) else 0.0
    sent = []
    perform = bus.perform

    def spy(p, actions):
        sent.extend(decode(a.data) for a in actions if isinstance(a, Publish) and a.key == keys.plan(RUN, 2))
        perform(p, actions)
    bus.perform = spy
    bus.run(plant)
    assert plant.finished.status == "completed", plant.logs
    s2 = agents[2].s
    assert s2.counters["stale_solves"] == 1 and s2.counters["candidates"] >= 1
    assert any("step-2 solve ended after its plan was replaced" in t for t in agents[2].logs)
    steps = [p.step for p in sent]
    assert steps == sorted(set(steps)) and steps[-1] == s5.steps  # one plan per step, in order, to the end
    assert [p.solve.fallback for p in sent if p.step == 2] == [True]
    assert plant.s.rec.counters["missed_commands"] == 0  # the feedback never waited for the slow solve


def test_a_second_plant_on_the_same_name_is_refused_and_other_runs_messages_are_rejected(scn, des):
    s4 = short(scn, 4)
    ref = sim_rows(s4, des)
    bus, plant, agents = on_bus(s4, des)
    second = []
    N = s4.N

    def intrude(b):
        if plant.s.phase == "running" and not second:
            second.append(b.add("plant2", PlantSession(s4, des, RUN, run_id=2)))
            b.inject(keys.control(RUN), encode(Control(kind="stop", roster=s4.ids, run_id=2)))
            b.inject(keys.states(RUN), encode(States(run_id=2, tick=plant.s.world.tick + 1, t=0.0,
                                                     x=np.zeros(6))))
            b.inject(keys.plan(RUN, 1), encode(Plan(run_id=2, agent_id=1, step=1, t=0.0, z_tilde=0.3,
                                                    x_bar=np.zeros((N + 1, 2)), u_bar=np.zeros((N, 2)))))
    bus.run(plant, each=intrude)
    assert second[0].finished.status == "failed" and "another plant is already running" in second[0].finished.reason
    assert plant.finished.status == "completed"
    assert_equals_sim(plant.s.rec, ref)
    assert agents[1].s.counters["rejected"] == 2  # the stop and the States
    assert agents[2].s.counters["rejected"] == 3  # the stop, the States and agent 1's plan


def test_lockstep_with_the_colour_priority_equals_sim_with_it(scn, des):
    s4 = short(scn, 4, priority="colour")
    assert s4.rank != scn.rank  # agent 2 (the middle of the path) now solves before 1 and 3
    ref = sim_rows(s4, des)
    bus, plant, _ = on_bus(s4, des)
    bus.run(plant)
    assert plant.finished.status == "completed"
    assert_equals_sim(plant.s.rec, ref)


def test_a_run_that_ends_before_its_first_tick_still_writes_a_summary(scn, des, tmp_path):
    s = Recorder(scn, des).write(tmp_path, {"mode": "plant-lockstep", "wall_time_s": 0.0}, "failed", "no agent came")
    assert s["run"]["status"] == "failed" and s["run"]["reason"] == "no agent came"
    assert s["agents"]["1"]["final_error"] is None and s["agents"]["1"]["workspace_violation"] is None
    assert (tmp_path / "trajectory.csv").read_text().count("\n") == 1  # the header


@pytest.mark.parametrize("m", [agent_session, plant_session], ids=["agent", "plant"])
def test_the_phase_tables_reach_every_phase_end_anywhere_and_refuse_the_rest(m):
    """Every phase is reachable from joining, `end` leads to done from every phase, nothing leaves done but `end`,
    and an event that the table does not hold in the current phase is an error, not a silent change."""
    reached, todo = {m.Phase.JOINING}, [m.Phase.JOINING]
    while todo:
        here = todo.pop()
        for (src, _), dst in m.TRANSITIONS.items():
            if src is here and dst not in reached:
                reached.add(dst)
                todo.append(dst)
    assert reached == set(m.Phase)
    assert all(m.TRANSITIONS[p, m.Event.END] is m.Phase.DONE for p in m.Phase)
    assert {e for (p, e) in m.TRANSITIONS if p is m.Phase.DONE} == {m.Event.END}
    machine = type("Session", (Machine,), {"TRANSITIONS": m.TRANSITIONS})()
    machine.phase = m.Phase.JOINING
    refused = [e for e in m.Event if (m.Phase.JOINING, e) not in m.TRANSITIONS]
    assert refused
    for e in refused:
        with pytest.raises(PhaseError, match=f"event '{e}' in phase 'joining'"):
            machine.fire(e)
        assert machine.phase is m.Phase.JOINING
    assert machine.fire(m.Event.END) == "done"  # the shells compare phases with strings


@pytest.mark.parametrize("in_c", [False, True], ids=["python", "c"])
@pytest.mark.parametrize("clock, hosted, first", [("lockstep", (1,), 1), ("realtime", (1,), 1),
                                                  ("realtime", (2, 3), 2), ("realtime", (2, 3), 1)])
def test_the_common_tick_by_template_is_the_full_path_bit_for_bit(scn, des, clock, hosted, first, in_c):
    """quick_commands (what an agent process answers a States with), in Python or by agents/tick.c, gives way, or
    returns exactly the Commands bytes and leaves exactly the bookkeeping of receive_message + respond +
    commands_message, over ticks near the last one, lost agents, another run's id and non-finite states. first:
    how many of the hosted agents the last Commands sent held (1 of 2: they answered their first tick apart, as
    their first solves ended; the next tick is still answered by template)."""
    from tubempc.agents import codegen, tick as c_tick
    from tubempc.protocol.actions import Answer
    tk, in_tk = None, []
    if in_c:
        if codegen.compiler() is None:
            pytest.skip("no C compiler here: the feedback tick runs in Python")
        tk = c_tick.make()
        assert tk is not None, "a compiler is here, and agents/tick.c did not build"
        run = tk.tick
        tk.tick = lambda *a: in_tk.append(run(*a)) or in_tk[-1]
    s = short(scn, steps=3)
    bus, plant, peers = on_bus(s, des, clock=clock)
    while not all(p.s.phase == "running" and p.s.ctrl.has_plan(1) and p.s.ctrl.has_plan(2) for p in peers.values()):
        if not bus.step():
            bus.now += 0.001
    host = [peers[i].s for i in hosted]
    rate, key, rng = s.feedback_rate, keys.states(RUN), np.random.default_rng(3)
    x0 = np.concatenate([a.x0 for a in s.agents])

    def full(data, templates, answering=None):
        acts = [a for h in (answering or host) for a in h.receive_message(key, data, 0.0) + h.respond(0.0)]
        answers = [a for a in acts if isinstance(a, Answer)]
        return [a for a in acts if not isinstance(a, Answer)] + commands_message(answers, hosted, templates)

    def books():
        return [(h.last_tick, h.state, h.waiting_since, dict(h.counters), h.phase) for h in host]
    templates: dict = {}
    for h in host:
        h.last_tick = rate - 1
    full(encode(States(tick=rate, t=s.delta, x=x0, run_id=host[0].run_id)), templates, host[:first])  # templates
    assert len(next(iter(templates.values())).fixed["ids"]) == first
    hits = 0
    for _ in range(300):
        for h in host:
            h.last_tick, h.state = rate - 1 + int(rng.integers(0, 3)), None
        tick = host[0].last_tick + int(rng.choice([1, 1, 1, 1, 2, rate, rate + 1, 0, -1]))  # plans 1, 2 here
        x = x0 + rng.normal(scale=0.1, size=x0.size)
        if rng.random() < 0.05:
            x[int(rng.integers(x.size))] = np.inf
        sts = States(tick=max(tick, 0), t=max(tick, 0) * s.delta / rate, x=x,
                     run_id=host[0].run_id + (rng.random() < 0.05), lost=(hosted[0],) if rng.random() < 0.05 else ())
        data = encode(sts) if np.isfinite(x).all() else encode(replace(sts, x=x0)).replace(
            np.asarray(x0, "<f8").tobytes(), np.asarray(x, "<f8").tobytes())
        if rng.random() < 0.05:  # the tick in a wider form than msgpack's shortest: not canonical
            data = data.replace(b"\xa4tick" + msgpack.packb(sts.tick), b"\xa4tick\xcd" + sts.tick.to_bytes(2, "big"))
        before = books()
        quick = quick_commands(host, hosted, data, templates, tk)
        if quick is None:
            assert books() == before  # gave way and changed nothing
            continue
        after = books()
        for h, (last, _, since, _, _) in zip(host, before):
            h.last_tick, h.waiting_since = last, since
        assert full(data, dict(templates)) == [quick[0]]
        assert books() == after
        assert quick[1] == any(b[0] // rate != tick // rate for b in before)  # a solve may start
        hits += 1
    assert hits > 100
    assert not in_c or sum(n > 0 for n in in_tk) == hits  # every hit was tick.c's


def test_a_change_of_what_quick_checks_disarms_the_c_ticks_row_and_a_new_plan_rearms_it(scn, des):
    """agents/tick.c checks a session's row, not the session: a change of its phase, state, run id or clock (set
    as any code sets it) must make the C tick give way until the row is armed again from the session, and a plan
    adopted meanwhile must be in the row at the next sampling instant (answered by C, from that plan)."""
    from tubempc.agents import codegen, tick as c_tick
    from tubempc.agents.session import Phase
    if codegen.compiler() is None:
        pytest.skip("no C compiler here: the feedback tick runs in Python")
    tk = c_tick.make()
    assert tk is not None
    ran, run = [], tk.tick
    tk.tick = lambda *a: ran.append(run(*a)) or ran[-1]
    s = short(scn, steps=3)
    bus, plant, peers = on_bus(s, des, clock="realtime")
    while not all(p.s.phase == "running" and p.s.ctrl.has_plan(1) for p in peers.values()):
        if not bus.step():
            bus.now += 0.001
    h, rate = peers[1].s, s.feedback_rate
    x0 = np.concatenate([a.x0 for a in s.agents])
    templates: dict = {}
    h.last_tick = rate - 1
    h.receive_message(keys.states(RUN), encode(States(tick=rate - 1, t=0.0, x=x0, run_id=h.run_id)), 0.0)
    h.respond(0.0)  # the States template
    h.last_tick = rate - 1

    def tick(t):
        data = encode(States(tick=t, t=t * s.delta / rate, x=x0, run_id=h.run_id))
        ran.clear()
        return quick_commands([h], [1], data, templates, tk), list(ran)
    quick, calls = tick(rate)
    assert quick is not None and calls[-1] > 0  # armed, answered by C
    quick, calls = tick(rate + 1)
    assert quick is not None and calls == [calls[0]] and calls[0] > 0  # one call: the row was still armed
    for name, other, ahead in [("phase", Phase.RESTARTING, 1), ("run_id", h.run_id + 1, 1), ("clock", "lockstep", 2)]:
        before = getattr(h, name)
        setattr(h, name, other)
        last = h.last_tick
        quick, calls = tick(last + ahead)  # 2 ahead: a tick realtime takes, lockstep does not
        assert quick is None, name  # the row re-armed from the session, which quick refuses: the full path
        assert h.last_tick == last
        setattr(h, name, before)
        quick, calls = tick(last + 1)
        assert quick is not None and calls[0] == -2 and calls[-1] > 0, name  # armed again, then answered
    t = h.last_tick + 1
    h.receive_message(keys.states(RUN), encode(States(tick=t, t=t * s.delta / rate, x=x0, run_id=h.run_id)), 0.0)
    assert h.state is not None
    quick, _ = tick(t + 1)
    assert quick is None  # a state pending: the full path answers it
    h.respond(0.0)
    while not h.ctrl.has_plan(2):  # plan 2 adopted while the row is armed (finish_work re-arms it)
        job = h.begin_work(0.0)
        h.finish_work(job, h.ctrl.ocp.solve_job(job), 0.0)
    quick, calls = tick(h.last_tick + 1)
    assert quick is not None
    h.last_tick = 2 * rate - 1
    data = encode(States(tick=2 * rate, t=s.delta, x=x0, run_id=h.run_id))  # the first tick of instant 2
    ran.clear()
    quick = quick_commands([h], [1], data, templates, tk)
    assert quick is not None and ran == [ran[0]] and ran[0] > 0  # by C, in one call: plan 2 was in the row
    h.last_tick = 2 * rate - 1
    acts = h.receive_message(keys.states(RUN), data, 0.0) + h.respond(0.0)
    assert commands_message([a for a in acts if type(a).__name__ == "Answer"], [1], dict(templates)) == [quick[0]]
    assert decode(quick[0].data).u_bar.tolist() == h.ctrl.plans[2][0].u_bar[0].tolist()


@pytest.mark.parametrize("scan", ["python", "c"])
@pytest.mark.parametrize("clock, layout", [("lockstep", ((1,), (2, 3))), ("realtime", ((1,), (2,), (3,))),
                                           ("realtime", ((1, 2, 3),))])
def test_the_plants_quick_commands_are_the_full_path_bit_for_bit(scn, des, clock, layout, scan, monkeypatch):
    """PlantSession._quick_commands (a key's template scanned in Python or by protocol/scan.c, checks in Python
    floats) takes the common Commands and gives way on the rest: fed the same stream of good, late, early, stale,
    out-of-the-box, non-finite, non-canonical and foreign-run commands, a plant with it and one without return the
    same actions, keep the same books, record the same bytes."""
    from tubempc.protocol.messages import Commands, Ready
    from tubempc.problem import cache
    if scan == "python":
        monkeypatch.setattr(plant_session.Scanner, "of", classmethod(lambda cls, t: None))
    elif cache.compiler() is None:
        pytest.skip("no C compiler here: commands are scanned in Python")
    s = short(scn, steps=8)
    plants = [PlantSession(s, des, RUN, clock=clock, run_id=RID) for _ in range(2)]
    plants[1]._quickable = lambda *a: None  # the full path only
    hits = []
    quick = plants[0]._quick_commands
    plants[0]._quick_commands = lambda *a: hits.append(quick(*a)) or hits[-1]
    h, rng = plants[0].world.h, np.random.default_rng(5)

    def both(f, *args):
        outs = [getattr(p, f)(*args) for p in plants]
        assert pickle.dumps(outs[0]) == pickle.dumps(outs[1]), f  # actions hold arrays: compared as bytes
        return outs[0]

    def books(p):
        return ({i: (c.tick, c.u.tobytes(), c.x_bar.tobytes(), c.u_bar.tobytes()) for i, c in p.cmds.items()},
                dict(p.last_tick), list(p.stats.latency), p.stats.rejected, p.complete_at, p.phase, p.world.tick)
    both("start", 0.0)
    both("receive_replies", [], 0.0)
    for i in s.ids:
        both("receive_liveliness", keys.agent_alive(RUN, i), True, 0.0)
        both("receive_message", keys.ready(RUN, i),
             encode(Ready(agent_id=i, neighbours=des.agents[i].neighbours, run_id=RID)), 0.0)
    both("advance", 0.0)
    spec = {a.id: a for a in s.agents}
    now = 0.0
    for k in range(s.steps * s.feedback_rate):
        for ids in layout:
            U = np.concatenate([spec[i].input_box for i in ids])
            n = sum(spec[i].n for i in ids)
            for _ in range(int(rng.integers(1, 4))):
                u = rng.uniform(U[:, 0], U[:, 1]) * (3.0 if rng.random() < 0.1 else 1.0)
                x_bar, u_bar = rng.normal(size=n), rng.normal(size=u.size)
                tick = k + int(rng.choice([0, 0, 0, 0, 0, -1, 1]))
                msg = Commands(tick=max(tick, 0), ids=ids, u=u, x_bar=x_bar, u_bar=u_bar,
                               run_id=RID + (rng.random() < 0.05))
                data = encode(msg)
                if rng.random() < 0.05:  # a non-finite value where the template expects a float
                    data = data.replace(np.asarray(u, "<f8").tobytes()[:8], np.asarray([np.nan], "<f8").tobytes())
                elif rng.random() < 0.05:  # and where it expects a nominal state
                    data = data.replace(np.asarray(x_bar, "<f8").tobytes()[:8], np.asarray([np.inf], "<f8").tobytes())
                elif rng.random() < 0.04 and msg.tick < 0x80:  # the tick as a non-canonical int (decode takes it)
                    data = data.replace(b"\xa4tick" + bytes([msg.tick]), b"\xa4tick\xcc" + bytes([msg.tick]), 1)
                now += 1e-4
                both("receive_message", keys.cmds(RUN, ids), data, now)
                assert books(plants[0]) == books(plants[1])
            good = Commands(tick=k, ids=ids, u=U.mean(axis=1), x_bar=np.zeros(n), u_bar=np.zeros(U.shape[0]),
                            run_id=RID)
            both("receive_message", keys.cmds(RUN, ids), encode(good), now)  # so that a lockstep tick ends
        if plants[0].t0 is not None:
            now = max(now, plants[0].t0 + (k + 1) * h)
        elif clock == "realtime" and plants[0].complete_at is not None:
            now = max(now, plants[0].complete_at + s.delta)  # no step-1 plan comes: the clock starts after a period
        both("advance", now)
        assert books(plants[0]) == books(plants[1])
        if plants[0].phase == "draining":
            break
    for p in plants:
        p.rec.flush() if p.rec._files else None
    assert plants[0].rec.data.tobytes() == plants[1].rec.data.tobytes()
    assert plants[0].world.X.tobytes() == plants[1].world.X.tobytes()
    assert sum(x is not None for x in hits) > 30 * len(layout) and sum(x is None for x in hits) > 10
    quicks = [known[2] for known in plants[0]._cmd_keys.values() if known[2] is not None]
    assert quicks and all((q.scanner is not None) == (scan == "c") for q in quicks)


def test_an_overload_of_fallbacks_late_plans_and_late_commands_is_counted_exactly_and_logged_sparingly(scn, des):
    """Each agent's first ten, then every hundredth: a fallback a step of every agent must not flood the log (nor
    summary.json's events), while the counts stay exact."""
    from tubempc.protocol.actions import Log
    from tubempc.protocol.messages import SolveInfo
    ps = PlantSession(scn, des, RUN, clock="realtime", run_id=RID)
    logs = []
    for step in range(1, 251):
        for i in scn.ids:
            info = SolveInfo(step=step, status="candidate", iterations=0, solve_time_s=0.0, fallback=True,
                             late_plans=2, rejected=0, solver="candidate", attempt_times_s=())
            logs += [a for a in ps._solve(i, info, 0.0) if isinstance(a, Log)]
    per_agent = 2 * (10 + 2)  # fallbacks and steps with late plans: 1-10, 100, 200
    assert len(logs) == per_agent * len(scn.ids) and len(ps.rec.events) == len(logs)
    assert ps.rec.counters["fallbacks"] == 250 * len(scn.ids) and ps.rec.counters["late_plans"] == 500 * len(scn.ids)
    assert any("its fallback #200" in a.text for a in logs)
    i = scn.ids[0]  # commands after their tick (the session is not running: every one of them is late)
    late = [a for k in range(250) for a in ps._command(Command(agent_id=i, tick=k, u=np.zeros(2), x_bar=np.zeros(2),
                                                               u_bar=np.zeros(2)), 0.0) if isinstance(a, Log)]
    assert len(late) == 12 and ps.stats.late[i] == 250 and "its late command #200" in late[-1].text
