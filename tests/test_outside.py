"""Nothing from outside crashes, stalls or corrupts a run (issue 23): tokens, keys and replies from anyone.

Driven through the sans-I/O sessions on the in-memory bus of test_sessions (no Zenoh): a faked
liveliness token (B11), crafted commands keys (B12), a token that goes before the start (B10).
"""
from __future__ import annotations

import json
import signal
import subprocess
import time

import numpy as np
import pytest

from tubempc.agents.controller import AgentController
from tubempc.agents.session import REQUERY_INTERVAL, AgentSession
from tubempc.plant.session import PlantSession
from tubempc.protocol import keys
from tubempc.protocol.actions import Token
from tubempc.protocol.codec import ProtocolError

from harness.cli import EXE, PAPER, run_cli, run_main, start, stderr_of
from harness.bus import RUN, Bus, Peer, short, sim_rows


def agent(scn, des, i, join_timeout=120.0):
    d = des.agents[i]
    ctrl = AgentController(scn, d, {j: des.agents[j].z_tilde for j in d.neighbours})
    return AgentSession(scn, d, ctrl, RUN, lambda z, rank: AgentController(scn, d, z, None, rank), join_timeout)


def fake_token(bus: Bus, key: str) -> Peer:
    """Another peer declares only a liveliness token (no announcement, no agent behind it)."""
    intruder = Peer("intruder", None)
    bus.perform(intruder, [Token(key)])
    return intruder


def test_a_faked_token_delays_the_start_until_the_real_agent_comes_and_the_run_equals_sim(scn, des):
    """B11: agents 1 and 3 see agent 2's token, but no announcement: they ask again at a bounded rate
    (they recursed until RecursionError), and when the real agent 2 comes the run is the sim's."""
    s3 = short(scn, 3)
    ref = sim_rows(s3, des)
    bus = Bus()
    plant = bus.add("plant", PlantSession(s3, des, RUN))
    fake_token(bus, keys.agent_alive(RUN, 2))
    bus.add(1, agent(s3, des, 1)), bus.add(3, agent(s3, des, 3))
    real = {}

    def each(b):
        if b.now >= 1.2 and not real:  # the real agent comes 1.2 s later (two re-queries)
            real[2] = b.add(2, agent(s3, des, 2))
    bus.run(plant, each=each, limit=60.0)
    assert plant.finished.status == "completed", plant.logs
    for i in s3.ids:
        assert np.array_equal(plant.s.rec.rows[i], ref.rows[i])


def test_a_faked_token_alone_fails_the_join_with_one_line_naming_the_id(scn, des):
    s3 = short(scn, 3)
    bus = Bus()
    plant = bus.add("plant", PlantSession(s3, des, RUN, join_timeout=30.0))
    fake_token(bus, keys.agent_alive(RUN, 2))
    a1, a3 = bus.add(1, agent(s3, des, 1, 3.0)), bus.add(3, agent(s3, des, 3, 3.0))
    n_queries = []
    orig = bus.perform

    def perform(p, actions):
        actions = list(actions)
        n_queries.extend(a for a in actions if type(a).__name__ == "Query" and not a.liveliness)
        orig(p, actions)
    bus.perform = perform
    bus.run(plant, limit=6.0)
    for a in (a1, a3):
        assert a.finished is not None and a.finished.status == "failed"
        assert "agents [2]" in a.finished.reason and "\n" not in a.finished.reason, a.finished.reason
    # the rate is bounded: at most one query per REQUERY_INTERVAL and agent over the 3 s join (plus the first)
    assert len(n_queries) <= 2 * (3.0 / REQUERY_INTERVAL + 2), len(n_queries)


CRAFTED = "tubempc/t/cmds/" + "_".join(f"{200002 * k + 1}-{200002 * k + 100001}" for k in range(100))


@pytest.mark.timeout(10)
def test_a_crafted_commands_key_is_refused_before_any_work_that_grows_with_it():
    """B12: 100 ranges of 100001 ids (a 1.6 KB key) were listed, 10 million ids, before any check (8.6 s)."""
    for _ in range(3):
        with pytest.raises(ProtocolError):
            keys.ids_of_cmds(CRAFTED)
    short_crafted = "tubempc/t/cmds/1-4000_5000-9000"  # short, canonical, but more than MAX_CMDS_IDS
    with pytest.raises(ProtocolError):
        keys.ids_of_cmds(short_crafted)
    with pytest.raises(ProtocolError, match="outside the roster"):
        keys.ids_of_cmds("tubempc/t/cmds/1-3_5", roster={1, 2, 3, 4})
    with pytest.raises(ProtocolError):
        keys.ids_of_cmds("tubempc/t/cmds/1-5", roster={1, 2, 3})  # more than the roster
    with pytest.raises(ProtocolError):
        keys.ids_of_cmds("tubempc/t/cmds/" + "1" * 600)
    with pytest.raises(ProtocolError):
        keys.agent_id_of("tubempc/t/agent/" + "1" * 600 + "/plan")
    assert keys.ids_of_cmds("tubempc/t/cmds/1-2_4", roster={1, 2, 3, 4}) == (1, 2, 4)


@pytest.mark.timeout(20)
def test_crafted_commands_keys_during_a_lockstep_run_are_rejected_and_the_run_equals_sim(scn, des):
    s3 = short(scn, 3)
    ref = sim_rows(s3, des)
    bus = Bus()
    plant = bus.add("plant", PlantSession(s3, des, RUN))
    for i in s3.ids:
        bus.add(i, agent(s3, des, i))
    sent = []

    def each(b):
        if plant.s.phase == "running" and len(sent) < 3:
            sent.append(1)
            b.inject(CRAFTED.replace("tubempc/t/", f"tubempc/{RUN}/"), b"\x93\x01\x02\x03")
    bus.run(plant, each=each)
    assert plant.finished.status == "completed"
    assert plant.s.stats.rejected == 3
    for i in s3.ids:
        assert np.array_equal(plant.s.rec.rows[i], ref.rows[i])


# ------------------------------------------------------------ the command line and files (B1-B5)
BAD_VALUES = [
    ("agent", "--scenario", PAPER, "--id", "1-99999999999"),  # B3: MemoryError
    ("agent", "--scenario", PAPER, "--id", "1-" + "9" * 30),
    ("agent", "--scenario", PAPER, "--id", "7"),  # not in the scenario: exit 1 from the child before
    ("agent", "--scenario", PAPER, "--id", "1", "--join-timeout", "nan"),  # B5
    ("agent", "--scenario", PAPER, "--id", "1", "--join-timeout", "-5"),
    ("plant", "--scenario", PAPER, "--join-timeout", "nan"),
    ("plant", "--scenario", PAPER, "--join-timeout", "inf"),
    ("run", PAPER, "--agents-per-process", "0"),  # B4
    ("run", PAPER, "--agents-per-process", "-1"),
    ("run", PAPER, "--run", ""),
    ("run", PAPER, "--run", "a/b"),
    ("run", PAPER, "--run", "*"),
    ("run", PAPER, "--rerun", "bogus"),
    ("generate", "--seed", "1", "--agents", "0", "--out", "/nonexistent/x.toml"),
    ("generate", "--seed", "1", "--duration", "nan", "--out", "/nonexistent/x.toml"),
    ("secure", PAPER, "--out", "/nonexistent", "--days", "0"),
]


@pytest.mark.parametrize("args", BAD_VALUES, ids=lambda a: " ".join(map(str, a[:1] + a[-2:])))
def test_every_bad_command_line_value_is_one_line_and_exit_2(args):
    code, out, err = run_main(*args)
    assert code == 2, (code, err)
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err


@pytest.mark.parametrize("content", [b"\xff\xfe[x]\n", ("a = " + "[" * 500 + "]" * 500 + "\n").encode(),
                                     ("a = " + "{b = " * 200 + "1" + "}" * 200 + "\n").encode()],
                         ids=["not-utf8", "array-500-deep", "table-200-deep"])
def test_a_binary_or_too_deep_scenario_file_is_one_line(tmp_path, content):
    f = tmp_path / "s.toml"
    f.write_bytes(content)
    code, _, err = run_main("design", f)
    assert code == 2 and len(err.strip().splitlines()) == 1 and str(f) in err, err


def test_a_model_that_returns_no_expression_is_named():
    from tubempc.problem import models
    for bad in (None, "x", {"a": 1}):
        with pytest.raises(models.ModelError, match=f"model returns {type(bad).__name__}, not an expression"):
            models.casadi_function(lambda x, u, p, r=bad: r, {}, 2, 2)
    with pytest.raises(models.ModelError) as exc:
        models.casadi_function(lambda x, u, p: [object()], {}, 2, 2)
    assert "\n" not in str(exc.value)


# ------------------------------------------------------------ one run per output directory (B7)
def test_a_second_run_into_a_locked_out_directory_is_refused_by_name_before_it_writes(tmp_path):
    import fcntl
    out = tmp_path / "out"
    out.mkdir()
    with open(out / ".tubempc.lock", "w") as held:  # a run in progress holds it
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        for cmd in (["sim", PAPER, "--out", out, "--rerun", "off"], ["run", PAPER, "--out", out, "--rerun", "off"],
                    ["plant", "--scenario", PAPER, "--out", out, "--rerun", "off"]):
            r = run_cli(*cmd, timeout=60)
            assert r.returncode == 2, r.stderr
            assert f"'{out}' is in use by another run" in r.stderr and len(r.stderr.strip().splitlines()) == 1
            assert sorted(p.name for p in out.iterdir()) == [".tubempc.lock"]


# ------------------------------------------------------------ signals and process lifetime (B8)
@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGHUP, 129), (signal.SIGKILL, -9)],
                         ids=["SIGTERM", "SIGHUP", "SIGKILL"])
def test_a_signal_to_a_realtime_run_leaves_no_process_behind(tmp_path, sig, code):
    """SIGTERM and SIGHUP to `tubempc run` act like SIGINT: every descendant stopped, an aborted summary,
    128 + signum; even a SIGKILL of the launcher leaves none behind (they died with it)."""
    import psutil
    out = tmp_path / "out"
    launcher = start([*EXE, "run", PAPER, "--clock", "realtime", "--rerun", "off", "--out", out],
                     tmp_path / "run.stderr")
    try:
        deadline = time.monotonic() + 90
        while not (out / "trajectory.csv").exists() and launcher.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)  # the plant writes it once the run is its own: every agent ready, tick 0 out
        assert launcher.poll() is None, stderr_of(launcher)
        time.sleep(1.0)
        family = psutil.Process(launcher.pid).children(recursive=True)
        assert len(family) >= 7  # the plant, three agents, their three solvers
        t0 = time.monotonic()
        launcher.send_signal(sig)
        assert launcher.wait(timeout=15) == code
        gone, alive = psutil.wait_procs(family, timeout=10)
        assert not alive, [(p.pid, p.name()) for p in alive]
        stopped_in = time.monotonic() - t0
        err = stderr_of(launcher)
        if sig != signal.SIGKILL:
            assert f"interrupted by {signal.Signals(sig).name}" in err and "Traceback" not in err, err
        summary = json.loads((out / "summary.json").read_text())
        assert summary["run"]["status"] == "aborted", summary["run"]
        print(f"{signal.Signals(sig).name}: {len(family)} descendants gone {stopped_in:.2f} s after the signal")
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()


# ------------------------------------------------------------ deaths and twins before the start (B10, item 8)
def test_an_agent_that_dies_before_the_start_fails_the_run_at_once_naming_it(scn, des):
    """B10: the plant waited out its join timeout (120 s) and the launcher then blamed another agent."""
    s3 = short(scn, 3)
    bus = Bus()
    plant = bus.add("plant", PlantSession(s3, des, RUN, join_timeout=120.0))
    a1 = bus.add(1, agent(s3, des, 1))
    bus.add(3, agent(s3, des, 3))
    bus.step()
    bus.now = 1.0
    bus.remove(a1)  # killed before agent 2 came: the start never went out
    bus.run(plant, limit=130.0)
    assert plant.finished.status == "failed" and "agent 1 left before the run started" in plant.finished.reason
    assert bus.now < 2.0, bus.now  # at once, not at the join timeout


def test_a_second_process_with_the_same_id_is_refused_by_name(scn, des):
    s3 = short(scn, 3)
    bus = Bus()
    plant = bus.add("plant", PlantSession(s3, des, RUN))
    first = bus.add(2, agent(s3, des, 2))
    twin = bus.add("twin", agent(s3, des, 2))
    assert twin.finished is not None and twin.finished.status == "failed"
    assert "already agent 2" in twin.finished.reason
    for i in (1, 3):
        bus.add(i, agent(s3, des, i))
    bus.run(plant)
    assert plant.finished.status == "completed" and first.finished.status == "completed"


# ------------------------------------------------------------ a full disk (B6)
def tmpfs(tmp_path, size: str):
    """A tmpfs of `size` at tmp_path/disk (needs root and mount(2) in this container; else skipped)."""
    import os
    d = tmp_path / "disk"
    d.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(d)],
                                           capture_output=True).returncode != 0:
        pytest.skip("cannot mount a small tmpfs here")
    try:
        yield d
    finally:
        subprocess.run(["umount", str(d)], capture_output=True)


@pytest.fixture
def small_disk(tmp_path):
    """A 64 KiB tmpfs."""
    yield from tmpfs(tmp_path, "64k")


@pytest.mark.parametrize("cmd", ["sim", "run"])
def test_a_full_disk_is_one_line_naming_the_path_and_keeps_what_was_written(small_disk, cmd):
    out = small_disk / "o"
    r = run_cli(cmd, PAPER, "--out", out, "--rerun", "off", timeout=120)
    assert r.returncode == 1, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith(f"tubempc {cmd}:")]
    assert "Traceback" not in r.stderr and len(lines) == 1, r.stderr
    assert "no space left on the device" in r.stderr and str(small_disk) in r.stderr, r.stderr
    assert (out / "trajectory.csv").stat().st_size > 0  # kept
    summary = out / "summary.json"
    assert not summary.exists() or json.loads(summary.read_text())["run"]["status"] == "failed"


@pytest.fixture
def rrd_disk(tmp_path):
    """A 1000 KiB tmpfs: the paper run's CSV files and summary (656 KB) fit, its run.rrd (675 KB) does not."""
    yield from tmpfs(tmp_path, "1000k")


@pytest.mark.parametrize("cmd", ["sim", "run"])
def test_a_full_disk_under_reruns_writer_is_one_line_naming_run_rrd(rrd_disk, cmd):
    """Rerun's file sink fails on a thread of its own and said so in several lines of its Rust log ("Failed to
    write log stream", "encoder couldn't be finished", "Failed to flush previous sink"), then the run exited 0."""
    out = rrd_disk / "o"
    r = run_cli(cmd, PAPER, "--out", out, "--rerun", "save", timeout=120)
    assert r.returncode == 1, r.stderr
    assert "Traceback" not in r.stderr and "re_log" not in r.stderr and "ERROR" not in r.stderr, r.stderr
    rrd = out / "run.rrd"
    who = "sim" if cmd == "sim" else "plant"  # in `run` the plant says it, and the launcher blames the plant
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith(f"tubempc {who}:")]
    assert len(lines) == 1 and f"cannot write the recording '{rrd}': no space left on the device" in lines[0] \
        and "summary.json are written" in lines[0], r.stderr
    if cmd == "run":
        assert r.stderr.strip().splitlines()[-1] == "tubempc run: failed: plant exited with code 1; the run was " \
            "stopped", r.stderr
    assert json.loads((out / "summary.json").read_text())["run"]["status"] == "completed"
    assert len((out / "trajectory.csv").read_text().splitlines()) > 1000  # every tick: kept whole
    print(f"\n{cmd}: {lines[0]}; run.rrd {rrd.stat().st_size} B")


# ------------------------------------------------------------ a long freeze (B9)
def test_a_realtime_agent_frozen_for_2_s_whose_neighbour_plans_were_lost_rejoins(scn, des):
    """B9: frozen 2 s (SIGSTOP), agent 2 came back to a backlog of states and restarted from one of them;
    agent 1's plan of that instant had been lost meanwhile, and it waited for it for ever (the rest of the run
    on u_loc).  Now a restart whose first instant passes without a first plan starts over later."""
    s = short(scn, 40)
    bus = Bus()
    plant = bus.add("plant", PlantSession(s, des, RUN, clock="realtime"))
    peers = {i: bus.add(i, agent(s, des, i)) for i in s.ids}
    frozen = [False]
    bus.drop = lambda peer, key: frozen[0] and peer.name == 2 and key.endswith("/plan")  # its queue overflowed

    def each(b):
        if 1.0 <= b.now < 3.0 and not frozen[0] and plant.s.started:
            frozen[0], peers[2].finished = True, "frozen"  # the bus steps no peer that has finished
        elif b.now >= 3.0 and frozen[0]:
            frozen[0], peers[2].finished = False, None  # SIGCONT: its inbox holds 2 s of states
    bus.run(plant, each=each, limit=60.0)
    assert plant.finished.status == "completed"
    events = [e["text"] for e in plant.s.rec.events]
    assert any("agent 2 rejoined" in t for t in events), events[-10:]
    assert 2 not in plant.s.lost, events[-10:]


def test_a_forced_stop_inside_a_c_extension_is_an_interrupt_not_a_traceback(monkeypatch, capsys):
    """A second signal raises KeyboardInterrupt wherever the interpreter is: inside casadi's Python called
    from C (an agent still designing its tube) it surfaces as a SystemError caused by it. main() ends with the
    interrupt's one line and 128 + the signal, as for the plain KeyboardInterrupt."""
    from tubempc import cli

    def design_interrupted(args):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as exc:
            raise SystemError("<method 'get' of 'dict' objects> returned a result with an exception set") from exc

    class Parser:
        def parse_args(self, argv):
            import argparse
            return argparse.Namespace(fn=design_interrupted, cmd="agent")
    monkeypatch.setattr(cli, "parser", Parser)
    monkeypatch.setattr(cli, "_stop_signal", [signal.SIGTERM])
    assert cli.main([]) == 143
    err = capsys.readouterr().err
    assert err.strip() == "tubempc agent: interrupted by SIGTERM"

    def plain_bug(args):
        raise SystemError("a real bug")
    Parser.parse_args = lambda self, argv: __import__("argparse").Namespace(fn=plain_bug, cmd="agent")
    with pytest.raises(SystemError):
        cli.main([])
