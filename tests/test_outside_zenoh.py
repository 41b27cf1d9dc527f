"""The same classes of noise as tests/test_wire_fuzz.py, over Zenoh, against real processes (issue 23).

A peer that only declares a liveliness token for an agent that is not there yet (B11), puts on crafted
commands keys (B12) and declares stray tokens during a realtime run; an agent killed before the start (B10).
"""
from __future__ import annotations

import json
import os
import signal
import time

import pytest
import zenoh

from harness.cluster import scenario_file

CRAFTED = "_".join(f"{200002 * k + 1}-{200002 * k + 100001}" for k in range(100))


def intruder(c) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps(list(c.eps.values())))
    return zenoh.open(conf)


def test_a_realtime_run_survives_a_faked_token_and_crafted_keys_with_no_agent_lost(cluster, tmp_path):
    c = cluster(scenario=scenario_file(tmp_path, 4.0), clock="realtime")
    s = intruder(c)
    tokens = []
    try:
        tokens.append(s.liveliness().declare_token(f"tubempc/{c.run}/alive/agent/2"))  # B11: before agent 2 is up
        for who in ("plant", 1, 3):
            c.start(who)
        time.sleep(3.0)
        assert all(c.procs[i].poll() is None for i in (1, 3)), "an agent died of the faked token"
        c.start(2)  # the real agent 2: the start goes on
        deadline = time.monotonic() + 90
        while not (c.out / "trajectory.csv").exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(0.5)
        for k in range(3):  # B12, during the run; and stray tokens
            s.put(f"tubempc/{c.run}/cmds/{CRAFTED}", b"\x93\x01\x02\x03")
            tokens.append(s.liveliness().declare_token(f"tubempc/{c.run}/alive/agent/{7 + k}"))
            tokens.append(s.liveliness().declare_token(f"tubempc/{c.run}/alive/sub/{9 + k}/1"))
            time.sleep(0.3)
        summary = c.wait()
    finally:
        for t in tokens:
            t.undeclare()
        s.close()
    assert summary["run"]["status"] == "completed"
    assert summary["run"]["lost"] == [], summary["run"]
    assert summary["run"]["rejected_messages"] >= 3


def test_an_agent_killed_before_the_start_fails_the_run_at_once_naming_it(cluster):
    c = cluster()
    for who in ("plant", 1, 3):  # agent 2 never comes: the plant waits in its join
        c.start(who)
    s = intruder(c)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not list(s.liveliness().get(f"tubempc/{c.run}/alive/agent/1")):
            time.sleep(0.2)  # agent 1 is up (its solver built, its token declared)
    finally:
        s.close()
    time.sleep(0.5)
    t0 = time.monotonic()
    c.kill_9(1)
    c.procs["plant"].wait(timeout=20)
    took = time.monotonic() - t0
    err = c.stderr("plant")
    assert c.procs["plant"].returncode == 1 and "agent 1 left before the run started" in err, err
    print(f"the plant failed {took:.2f} s after agent 1 was killed (join timeout 60 s)")


def freeze(cluster, tmp_path, name: str, frozen: int, freeze_s: float, duration: float, at: float = 2.5) -> dict:
    """A realtime run of scenarios/<name>.toml lasting `duration` s; agent `frozen` SIGSTOPped at t = `at` for
    `freeze_s` s of wall time. Asserts it rejoined (summary.json `rejoined`), that no agent is lost but for a
    stall, and that its neighbours, on Appendix B candidates while it was silent, went back to fresh plans."""
    import csv
    from harness.cli import ROOT
    from harness.cluster import rows, stalled, wait_for_t
    from tubempc.problem.scenario import load
    src = ROOT / "scenarios" / f"{name}.toml"
    scn_file = tmp_path / f"{name}.toml"
    scn_file.write_text(src.read_text().replace("duration = 10.0", f"duration = {duration}", 1))
    scn = load(scn_file)
    assert scn.duration == duration
    c = cluster(scenario=scn_file, ids=tuple(scn.ids), clock="realtime")
    t0 = time.monotonic()
    for who in ("plant", *scn.ids):
        c.start(who)
    wait_for_t(c.out, at)
    os.kill(c.procs[frozen].pid, signal.SIGSTOP)
    try:
        t_stop = rows(c.out)[:, 0].max()
        time.sleep(freeze_s)
    finally:
        os.kill(c.procs[frozen].pid, signal.SIGCONT)
    summary = c.wait()
    run, events = summary["run"], [e["text"] for e in summary["events"]]
    why = (t_stop, run["dropped"], run["rejoined"], [t for t in events if f"agent {frozen}" in t][-8:])
    back = [e["t"] for e in run["rejoined"] if e["agent"] == frozen and e["t"] > t_stop]  # not a slow start's
    assert back, why
    assert set(run["lost"]) <= stalled(summary), (run["lost"], why)
    with open(c.out / "solves.csv") as fh:
        solves = list(csv.DictReader(fh))
    step_back = int(round(back[0] / scn.delta))  # its first rejoin after the freeze (a stall may drop it again)
    fresh = {}
    for j in scn.graph[frozen]:
        after = [r for r in solves if int(r["agent"]) == j and int(r["step"]) > step_back]
        assert after, (j, step_back)
        fresh[j] = sum(r["solver"] != "candidate" for r in after) / len(after)
        # B9 before its fix: the neighbours stayed on candidates for the rest of the run (0 fresh); a stall
        # of the machine costs a few (seen: 2 of the last 7 steps of chain12 at load average 9)
        assert fresh[j] >= 0.5, (j, fresh[j], step_back, [r["step"] for r in after if r["solver"] == "candidate"],
                                 why)
    print(f"\n{name}, agent {frozen} frozen {freeze_s} s at t = {t_stop}: dropped "
          f"{[e['t'] for e in run['dropped'] if e['agent'] == frozen]}, rejoined at t = {back} of {duration}; "
          f"neighbours' fresh plans after it {fresh}; lost {run['lost']}; wall {time.monotonic() - t0:.1f} s")
    return summary


def test_a_realtime_agent_stopped_for_2_s_comes_back(cluster, tmp_path):
    """B9 with SIGSTOP on a real process: it came back to 2 s of queued states and waited for ever for a
    neighbour plan lost meanwhile (29-31 of 101 plans sent, the rest of the run on u_loc)."""
    freeze(cluster, tmp_path, "paper", 2, 2.0, 8.0)


def test_a_realtime_agent_stopped_for_5_s_comes_back(cluster, tmp_path):
    """B9, 5 s: back, it works through 5 s of queued states (several restarts) before it rejoins."""
    freeze(cluster, tmp_path, "paper", 2, 5.0, 11.0)


def test_a_realtime_chain12_agent_stopped_for_2_s_comes_back(cluster, tmp_path):
    """B9 on chain12 (13 processes and 12 solver processes realtime on the machine): agent 6, between 5 and 7."""
    freeze(cluster, tmp_path, "chain12", 6, 2.0, 8.0)


def test_a_realtime_chain12_agent_stopped_for_5_s_comes_back(cluster, tmp_path):
    """B9 on chain12, 5 s: agent 6 works through 5 s of queued states before it rejoins; agents 5 and 7 go back
    to fresh plans."""
    freeze(cluster, tmp_path, "chain12", 6, 5.0, 11.0)
