"""Faults with real processes: a lost agent is not the end of the run, and what was recorded survives."""
from __future__ import annotations

import json
import signal

import numpy as np
import pytest

from harness.cluster import rows, scenario_file, stalled, wait_for_t


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_kill_9_of_an_agent_mid_run_and_the_others_finish_the_run(cluster, tmp_path, clock):
    c = cluster(scenario=scenario_file(tmp_path, 10.0 if clock == "realtime" else 30.0), clock=clock)
    for who in ("plant", 1, 2, 3):
        c.start(who)
    wait_for_t(c.out, 2.0)
    c.kill_9(3)
    s = c.wait()
    texts = [e["text"] for e in s["events"]]
    assert s["run"]["status"] == "completed" and s["run"]["lost_agents"] == 1, texts
    assert 3 in s["run"]["lost"] and set(s["run"]["lost"]) - {3} <= stalled(s), texts
    assert any("agent 3 lost" in e["text"] for e in s["events"])
    (left,) = s["run"]["left"]  # one list per fact (B-item 9): whose process left, when; not among the dropped
    # (killed once the run had recorded t = 2.0: a drop or a rejoin of agent 3 before that was a stall of a
    # loaded machine, seen once at a load average of 12)
    after_kill = [e for e in s["run"]["dropped"] + s["run"]["rejoined"] if e["agent"] == 3 and e["t"] >= 2.0]
    assert left["agent"] == 3 and left["t"] >= 2.0 and not after_kill, (left, after_kill)
    T = rows(c.out)
    for i in (1, 2):
        a = s["agents"][str(i)]
        assert a["final_error"] < 0.1, (i, a)
        assert not a["tube_violated"] and a["workspace_violation"] == 0 and a["input_violation"] == 0
    x1, x2 = T[T[:, 1] == 1][:, 2:4], T[T[:, 1] == 2][:, 2:4]
    assert np.linalg.norm(x1 - x2, axis=1).max() < 5.0 - 0.01  # connectivity of the pair 1-2: d - eps
    print(f"\nkill -9 ({clock}): {[e['text'] for e in s['events'] if 'lost' in e['text']]}; final errors "
          f"{[round(s['agents'][str(i)]['final_error'], 4) for i in (1, 2)]}; max |x1 - x2| "
          f"{np.linalg.norm(x1 - x2, axis=1).max():.3f}; missed {s['run']['missed_commands']}")


def test_a_killed_solver_process_ends_its_agent_with_one_line_and_the_run_goes_on(cluster, tmp_path):
    import psutil
    c = cluster(scenario=scenario_file(tmp_path, 4.0), clock="realtime")  # paced by the clock: killed mid-run, surely
    for who in ("plant", 1, 2, 3):
        c.start(who)
    wait_for_t(c.out, 1.0)
    (solver,) = psutil.Process(c.procs[3].pid).children()  # agent 3's forked solver process
    solver.kill()
    c.procs[3].wait(timeout=30)
    err = c.stderr(3)
    assert c.procs[3].returncode == 1, err
    assert "the solver process exited (signal 9)" in err and "Traceback" not in err, err
    del c.procs[3]
    s = c.wait()
    assert s["run"]["status"] == "completed" and 3 in s["run"]["lost"] and set(s["run"]["lost"]) - {3} <= stalled(s)


def test_with_on_agent_loss_stop_the_run_fails_and_keeps_its_records(cluster, tmp_path):
    c = cluster(scenario=scenario_file(tmp_path, 100.0, 'on_agent_loss = "stop"'))
    for who in ("plant", 1, 2, 3):
        c.start(who)
    wait_for_t(c.out, 1.0)
    c.kill_9(3)
    c.procs["plant"].wait(timeout=60)
    err = c.stderr("plant")
    assert c.procs["plant"].returncode == 1 and "agent 3 left the run" in err, err
    s = json.loads((c.out / "summary.json").read_text())
    assert s["run"]["status"] == "failed" and "agent 3" in s["run"]["reason"]
    assert rows(c.out)[:, 0].max() >= 1.0
    for i in (1, 2):  # the others are told to stop (abort) and exit on their own
        c.procs[i].wait(timeout=30)


def test_ctrl_c_to_the_plant_of_a_realtime_run_writes_an_aborted_summary(cluster, tmp_path):
    c = cluster(scenario=scenario_file(tmp_path, 20.0), clock="realtime")
    for who in ("plant", 1, 2, 3):
        c.start(who)
    wait_for_t(c.out, 3.0)
    c.procs["plant"].send_signal(signal.SIGINT)
    c.wait_for("plant", 30)  # a plant that hangs on its way out fails with its stacks (seen once, in a full suite)
    s = json.loads((c.out / "summary.json").read_text())
    assert s["run"]["status"] == "aborted"
    t_end = rows(c.out)[:, 0].max()
    assert 3.0 <= t_end < 6.0 and s["run"]["sim_time_s"] == pytest.approx(t_end)
    print(f"\nCtrl-C: status {s['run']['status']}, trajectory up to t = {t_end:.2f} s")


def test_an_agent_killed_and_restarted_mid_run_rejoins(cluster, tmp_path):
    # realtime: the rejoin step, three sampling periods on, is 0.3 s of wall time (in lockstep, a few tens of
    # ms: a subscription may not have propagated by then, see RELIABILITY.md)
    # 15 s: agent 2 is back from t = 5 s or so and the paper's agents settle within 0.1 in about 4.2 s
    c = cluster(scenario=scenario_file(tmp_path, 15.0), clock="realtime")
    for who in ("plant", 1, 2, 3):
        c.start(who)
    wait_for_t(c.out, 2.0)
    c.kill_9(2)
    wait_for_t(c.out, 3.0)  # the others went on without it
    c.start(2)  # the same command again: a new process with the same id
    s = c.wait()
    texts = [e["text"] for e in s["events"]]
    assert any("agent 2 lost" in t for t in texts) and any("agent 2 rejoined the run" in t for t in texts), texts
    assert s["run"]["status"] == "completed" and s["run"]["lost_agents"] == 1 and set(s["run"]["lost"]) <= stalled(s), \
        texts
    T = rows(c.out)
    x2 = T[T[:, 1] == 2]
    assert [e["agent"] for e in s["run"]["left"]] == [2] and s["run"]["left"][0]["t"] >= 2.0, s["run"]
    back = next(e["t"] for e in s["run"]["rejoined"] if e["agent"] == 2)  # the list says when
    assert back > s["run"]["left"][0]["t"] and \
        back == [float(t.split("t = ")[1].split(" s")[0]) for t in texts if "agent 2 rejoined" in t][0]
    after = x2[x2[:, 0] >= back]
    own = np.isfinite(after[:, 4:6]).all(axis=1)  # on its own nominal state (not u_loc: NaN x_bar)
    assert own.any(), [t for t in texts if "agent 2" in t]  # it answered again, on its own plans
    if 2 not in stalled(s):  # and kept answering (its first plan may take a while: the plant waits on u_loc)
        assert own[np.argmax(own):].all(), [t for t in texts if "agent 2" in t]
    for i in (1, 2, 3):
        a = s["agents"][str(i)]
        assert a["final_error"] < 0.1 and a["workspace_violation"] == 0 and a["input_violation"] == 0, (i, a)
    print(f"\nrestart: {[t for t in texts if 'agent 2' in t]}; final errors "
          f"{[round(s['agents'][str(i)]['final_error'], 4) for i in (1, 2, 3)]}")
