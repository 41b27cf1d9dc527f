"""The distributed runtime: real processes, real Zenoh sessions on loopback, ports of their own."""
from __future__ import annotations

import csv

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from tubempc.protocol.net import free_ports

from harness.cli import ENV, EXE, PAPER, ROOT, reap, wait_all
from harness.cluster import scenario_file, wait_for_t
from harness.equal import assert_equals_sim
from harness.rrd import assert_one_row_per_step, read_chunks


def test_run_lockstep_equals_sim(tmp_path, sim_out):
    out = tmp_path / "run"
    r = subprocess.run(EXE + ["run", str(PAPER), "--out", str(out), "--rerun", "off"], cwd=ROOT, env=ENV,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "plant-lockstep" in r.stdout
    assert_equals_sim(out, sim_out)
    s = json.loads((out / "summary.json").read_text())
    for i, ag in s["agents"].items():
        assert ag["final_error"] <= 0.1 and ag["max_tube_deviation"] <= ag["tube_radius"]
        assert ag["max_neighbour_distance"] < ag["distance_limit"]
        assert ag["workspace_violation"] == 0 and ag["input_violation"] == 0 and ag["fallbacks"] == 0
    assert s["run"]["missed_commands"] == 0 and s["run"]["rejected_messages"] == 0


def test_two_agents_per_process_with_inline_solves_equals_sim_to_the_bit(tmp_path, short_paper, short_sim_out):
    """The solver placement (a forked solver process by default, inline here) and the hosting change no bit."""
    out = tmp_path / "run"
    r = subprocess.run(EXE + ["run", str(short_paper), "--out", str(out), "--rerun", "off", "--agents-per-process", "2",
                              "--solve-in", "inline"], cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert_equals_sim(out, short_sim_out)


@pytest.mark.parametrize("order", [("1", "2", "3", "plant"), ("plant", "1", "2", "3"), ("3", "2", "1", "plant")],
                         ids=["plant-last", "plant-first", "agents-reversed"])
def test_start_order_does_not_matter(cluster, short_paper, short_sim_out, order):
    c = cluster(scenario=short_paper)
    for who in order:
        c.start("plant" if who == "plant" else int(who))
        time.sleep(0.3)
    c.wait()
    assert_equals_sim(c.out, short_sim_out)


def test_malformed_messages_are_rejected_and_counted(cluster, sim_out):
    c = cluster()
    for who in ("plant", 1, 2, 3):
        c.start(who)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps(list(c.eps.values())))
    s = zenoh.open(conf)
    done = threading.Event()

    def inject():  # garbage on three keys every 20 ms, for as long as the run lasts
        while not done.wait(0.02):
            s.put(f"tubempc/{c.run}/agent/1/plan", b"\x93garbage")
            s.put(f"tubempc/{c.run}/cmds/2", b"\xc1")
            s.put(f"tubempc/{c.run}/states", b"not msgpack at all")
    injector = threading.Thread(target=inject)
    injector.start()
    try:
        summary = c.wait()
    finally:
        done.set()
        injector.join()
        s.close()
    assert summary["run"]["rejected_messages"] >= 5
    # the run went on and stayed bit-identical to the in-process loop
    assert_equals_sim(c.out, sim_out)


def test_realtime_meets_every_deadline(cluster, tmp_path):
    # feedback_rate = 1 is Algorithm 2's zero-order hold: one tick per sampling period (100 ms), which
    # must hold the whole sequential chain of Algorithm 1 (three solves and their messages)
    p = tmp_path / "rt.toml"
    p.write_text(PAPER.read_text().replace("duration = 10.0", "duration = 3.0")
                 .replace("feedback_rate = 10", "feedback_rate = 1"))
    c = cluster(scenario=p, clock="realtime")
    for who in ("plant", 1, 2, 3):
        c.start(who)
    s = c.wait()
    assert s["run"]["mode"] == "plant-realtime"
    assert s["run"]["sim_time_s"] == pytest.approx(3.0)
    # ticks 1..30 followed the wall clock (tick n starts (n - 1) * 0.1 s after tick 0 ended)
    assert s["run"]["wall_time_s"] >= 2.9 - 0.02
    assert s["run"]["missed_commands"] == 0
    for ag in s["agents"].values():
        assert ag["max_tube_deviation"] <= ag["tube_radius"]
    # every solve recorded once, though past tick 0 the plant takes plans at its next pass (PlantProcess._on_plan)
    with open(c.out / "solves.csv") as fh:
        rows = [(int(r["agent"]), int(r["step"])) for r in csv.DictReader(fh)]
    assert sorted(rows) == [(i, k) for i in (1, 2, 3) for k in range(31)]


def test_an_agent_that_dies_is_named_and_the_run_goes_on(tmp_path):
    import psutil
    out = tmp_path / "o"
    p = subprocess.Popen(EXE + ["run", str(PAPER), "--out", str(out), "--rerun", "off"], cwd=ROOT, env=ENV,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        victim = None
        deadline = time.monotonic() + 60
        while victim is None and time.monotonic() < deadline:
            for ch in psutil.Process(p.pid).children():
                if "--id" in ch.cmdline() and ch.cmdline()[ch.cmdline().index("--id") + 1] == "2":
                    victim = ch
            time.sleep(0.1)
        wait_for_t(out, 1.0)
        victim.kill()
        _, err = p.communicate(timeout=60)
        assert p.returncode == 0, err
        assert "agent 2 exited with code -9; the plant goes on without it" in err
        assert json.loads((out / "summary.json").read_text())["run"]["lost"] == [2]
        assert "Traceback" not in err
        time.sleep(0.5)
        assert not any(c.is_running() and c.status() != psutil.STATUS_ZOMBIE
                       for c in psutil.Process().children(recursive=True) if c.pid != p.pid)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def test_agents_never_import_rerun_and_off_writes_no_recording(tmp_path, sim_out):
    r = subprocess.run([sys.executable, "-c", "import sys, agents.process, tubempc.cli as c; "
                        "c.parser().parse_args(['agent', '--scenario', 'x', '--id', '1']); "
                        "print('rerun' in sys.modules)"], cwd=ROOT, env=ENV, capture_output=True, text=True)
    assert r.stdout.strip() == "False", r.stderr
    assert not (sim_out / "run.rrd").exists()  # sim_out ran with --rerun off


def test_run_with_rerun_save_writes_a_valid_recording(tmp_path):
    out = tmp_path / "rr"
    r = subprocess.run(EXE + ["run", str(PAPER), "--out", str(out), "--rerun", "save"], cwd=ROOT, env=ENV,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    v = subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "verify", str(out / "run.rrd")],
                       capture_output=True, text=True)
    assert v.returncode == 0, v.stderr
    # the plant logged what the agents sent: every agent's plan and tube at every step
    chunks = read_chunks(out / "run.rrd")
    for i in (1, 2, 3):
        assert_one_row_per_step(chunks, f"/workspace/agent/{i}/plan", "LineStrips2D:strips", 0.1)
        assert_one_row_per_step(chunks, f"/workspace/agent/{i}/tube", "Ellipses2D:centers", 0.1)
    assert "never reached the plant" not in r.stderr


def test_ctrl_c_stops_every_process_cleanly(tmp_path):
    import psutil
    long = tmp_path / "long.toml"
    long.write_text(PAPER.read_text().replace("duration = 10.0", "duration = 100.0"))
    p = subprocess.Popen(EXE + ["run", str(long), "--out", str(tmp_path / "o"), "--rerun", "off"], cwd=ROOT,
                         env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 120  # the design comes first: seconds, more on a loaded machine
        while len(psutil.Process(p.pid).children(recursive=True)) < 7 and time.monotonic() < deadline:
            time.sleep(0.2)
        time.sleep(2.0)  # in the middle of the run
        children = psutil.Process(p.pid).children(recursive=True)
        direct = psutil.Process(p.pid).children()
        assert len(direct) == 4  # the plant and three agents, each agent with its solver process
        assert sorted(len(c.children()) for c in direct) == [0, 1, 1, 1] and len(children) == 7
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=30)
        assert p.returncode == 130 and "interrupted by SIGINT; every process was stopped" in err, err
        assert "Traceback" not in err, err
        gone, alive = psutil.wait_procs(children, timeout=10)
        assert not alive
        # each child closed its session and said why it stopped (its own signal, or the plant's abort,
        # whichever came first); none had to be killed
        assert err.count("tubempc agent: ") == 3 and "tubempc plant: interrupted" in err, err
        assert "was killed" not in err
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def test_clients_of_a_router_with_config_files(tmp_path, short_paper, short_sim_out):
    """As with a zenohd router: a Python session in router mode; every process a client of it.
    The plant takes a --zenoh-config file, agent 1 the ZENOH_CONFIG variable, the others flags."""
    (port,) = free_ports(1)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    router = zenoh.open(conf)
    cfg = tmp_path / "client.json5"
    cfg.write_text('{ mode: "client", // a JSON5 file, comments allowed\n'
                   f'  connect: {{ endpoints: ["tcp/127.0.0.1:{port}"] }}, scouting: {{ multicast: {{ enabled: false }} }} }}\n')
    run, out = f"router{os.getpid()}", tmp_path / "out"
    procs = []
    try:
        procs.append(subprocess.Popen(EXE + ["plant", "--scenario", str(short_paper), "--out", str(out), "--run", run,
                                             "--rerun", "off", "--zenoh-config", str(cfg)], cwd=ROOT, env=ENV,
                                      stderr=subprocess.PIPE, text=True))
        procs.append(subprocess.Popen(EXE + ["agent", "--scenario", str(short_paper), "--id", "1", "--run", run],
                                      cwd=ROOT, env={**ENV, "ZENOH_CONFIG": str(cfg)}, stderr=subprocess.PIPE, text=True))
        for i in (2, 3):
            procs.append(subprocess.Popen(EXE + ["agent", "--scenario", str(short_paper), "--id", str(i), "--run", run,
                                                 "--mode", "client", "--connect", f"tcp/127.0.0.1:{port}"],
                                          cwd=ROOT, env=ENV, stderr=subprocess.PIPE, text=True))
        wait_all(procs)
    finally:
        reap(procs)
        router.close()
    assert_equals_sim(out, short_sim_out)


def test_bad_network_options_are_one_line_errors(tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    for args in (["--zenoh-config", str(bad)], ["--listen", "nonsense"], ["--run", "has spaces"]):
        r = subprocess.run(EXE + ["agent", "--scenario", str(PAPER), "--id", "1", "--join-timeout", "1"] + args,
                           cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, (args, r.stderr)
        assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_the_inbox_hands_out_urgent_events_first_and_each_lane_in_order():
    from tubempc.protocol.net import Inbox
    box = Inbox()
    box.put(("msg", "plan/1", b"1"))
    box.put(("solved", 1, None))
    box.put(("msg", "states", b"s1"), urgent=True)
    box.put(("msg", "states", b"s2"), urgent=True)
    assert box.urgent_waiting()
    got = [box.get(None) for _ in range(5)]
    assert [e[2] for e in got[:4]] == [b"s1", b"s2", b"1", None] and got[4] is None
    assert not box.urgent_waiting()
    assert box.get(0.01) is None  # an empty inbox waits, then says so


def test_an_agent_process_sends_its_commands_in_the_order_of_their_ticks():
    """The loop carries out answers of tick 548 and, queued behind them, the feedback handler's Commands of tick 549
    (the handler leaves its Commands to the loop when a non-simple action, e.g. a rejoin's Subscribe, is queued): 548
    leaves first. It used to leave after 549, and the plant rejected it as stale ('command for tick 548, not after
    549': 25 rejected messages in an overloaded realtime grid100 run)."""
    import numpy as np
    from types import SimpleNamespace
    from tubempc.agents.process import AgentHost
    from tubempc.agents.session import commands_message
    from tubempc.protocol import keys
    from tubempc.protocol.actions import Answer
    from tubempc.protocol.codec import decode
    from tubempc.protocol.messages import Command, Commands
    from tubempc.protocol.net import Shell, config, open_session
    port, = free_ports(1)
    tx = open_session(config([f"tcp/127.0.0.1:{port}"], []))
    rx = open_session(config([], [f"tcp/127.0.0.1:{port}"]))
    got, done, key = [], threading.Event(), keys.cmds("t", (1,))

    def on(sample):
        data = sample.payload.to_bytes()
        got.append(data)
        if data != b"probe" and sum(d != b"probe" for d in got) == 2:
            done.set()
    sub = rx.declare_subscriber(key, on)
    shell = Shell(tx, None)
    try:
        deadline = time.monotonic() + 10
        while not got and time.monotonic() < deadline:  # the subscription propagates
            tx.put(key, b"probe")
            time.sleep(0.05)
        assert got, "the subscription never reached tx"
        s = SimpleNamespace(id=1, run="t")
        host = AgentHost([s], shell, SimpleNamespace(attach=lambda put: None))

        def answer(tick):
            return Answer("t", Command(agent_id=1, tick=tick, u=np.zeros(1), x_bar=np.zeros(1), u_bar=np.zeros(1),
                                       run_id=1), True)
        later, = commands_message([answer(549)], host.by_id)  # the handler's Publish (urgent), as its quick path
        host.out = [(s, [answer(548)]), (s, [later])]
        host._flush()
        assert done.wait(5), got
        assert [decode(d, expect=Commands).tick for d in got if d != b"probe"] == [548, 549]
    finally:
        sub.undeclare()
        shell.close()
        tx.close()
        rx.close()


def test_the_feedback_handler_runs_on_the_callback_thread_and_its_errors_reach_the_loop():
    """An urgent key with a handler: called on the subscription's callback thread, nothing queued for the loop; an
    exception of the handler comes out of the loop's inbox as ("error", key, exc), never into Zenoh."""
    from tubempc.protocol.actions import Subscribe
    from tubempc.protocol.net import Shell, config, open_session
    port, = free_ports(1)
    rx = open_session(config([f"tcp/127.0.0.1:{port}"], []))
    tx = open_session(config([], [f"tcp/127.0.0.1:{port}"]))
    shell = Shell(rx, None)
    seen: list = []

    def handler(key, data):
        seen.append((threading.current_thread() is threading.main_thread(), key, data))
        if data == b"bad":
            raise ValueError("a handler's bug")
    try:
        shell.inbox.on_urgent = handler
        shell.perform([Subscribe("t/states", urgent=True)])
        deadline = time.monotonic() + 10
        while not seen and time.monotonic() < deadline:  # the subscription propagates
            tx.put("t/states", b"ok")
            time.sleep(0.05)
        assert seen and seen[0] == (False, "t/states", b"ok")
        assert shell.inbox.get(None) is None  # handled, not queued
        tx.put("t/states", b"bad")
        ev = shell.inbox.get(5.0)
        assert ev is not None and ev[:2] == ("error", "t/states") and str(ev[2]) == "a handler's bug"
    finally:
        shell.close()
        tx.close()
        rx.close()


def test_the_data_queue_is_deepened_only_where_the_user_left_zenohs_default(tmp_path):
    from tubempc.protocol.net import DATA_QUEUE_BATCHES, config
    assert config([], []).get_json("transport/link/tx/queue/size/data") == str(DATA_QUEUE_BATCHES)
    own = tmp_path / "z.json5"
    own.write_text('{mode: "peer", transport: {link: {tx: {queue: {size: {data: 4}}}}}}')
    assert config([], [], str(own)).get_json("transport/link/tx/queue/size/data") == "4"


def _sched(pid: int, tid: int) -> tuple[int, int, int]:
    """(policy, rt priority, nice) of one thread, from /proc (fields 41, 40 and 19 of stat)."""
    f = Path(f"/proc/{pid}/task/{tid}/stat").read_text().rpartition(")")[2].split()
    return int(f[38]), int(f[37]), int(f[16])


def _rx(proc) -> list[int]:
    """The ids of Zenoh's receive threads of a process."""
    return [t.id for t in proc.threads() if Path(f"/proc/{proc.pid}/task/{t.id}/comm").read_text().startswith("rx-")]


def test_rt_priority_puts_the_feedback_path_in_sched_fifo_and_leaves_the_solvers_at_nice_10(tmp_path):
    import psutil
    # 4 s of wall time: the processes and Zenoh's threads are all up before the run starts (every agent joined)
    p = subprocess.Popen(EXE + ["run", str(scenario_file(tmp_path, 4.0)), "--out", str(tmp_path / "o"), "--rerun", "off",
                                "--clock", "realtime", "--rt-priority", "3"], cwd=ROOT, env=ENV, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True)
    def solvers(k):  # an agent's forked solver process (its cmdline is the agent's), not a background compiler
        try:
            return [c for c in k.children() if c.cmdline() == k.cmdline()]
        except psutil.NoSuchProcess:
            return []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:  # the plant, three agents, their solver processes at nice 10, Zenoh's
            kids = psutil.Process(p.pid).children()  # threads up (a solver sets its niceness just after the fork)
            if len(kids) == 4 and all(_rx(k) for k in kids) and sum(len(solvers(k)) for k in kids) == 3 and \
                    all(_sched(c.pid, c.pid)[2] == 10 for k in kids for c in solvers(k)):
                break
            time.sleep(0.2)
        kids = psutil.Process(p.pid).children()
        assert len(kids) == 4
        for k in kids:
            assert _sched(k.pid, k.pid)[:2] == (os.SCHED_FIFO, 3), k.cmdline()  # the main thread
            rx = _rx(k)
            assert rx and all(_sched(k.pid, t)[:2] == (os.SCHED_FIFO, 3) for t in rx)
            for solver in solvers(k):
                assert _sched(solver.pid, solver.pid) == (os.SCHED_OTHER, 0, 10)
        assert sum(len(solvers(k)) for k in kids) == 3
        _, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def test_rt_priority_the_os_refuses_is_one_line_before_any_process_starts(tmp_path):
    r = subprocess.run(["setpriv", "--bounding-set", "-sys_nice", *EXE, "run", str(PAPER), "--out",
                        str(tmp_path / "o"), "--rerun", "off", "--rt-priority", "3"], cwd=ROOT, env=ENV,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "--rt-priority 3: the OS refused SCHED_FIFO" in r.stderr
    assert not (tmp_path / "o" / "trajectory.csv").exists()
    r = subprocess.run(EXE + ["plant", "--scenario", str(PAPER), "--out", str(tmp_path / "p"), "--rt-priority", "100"],
                       cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "priorities are 1 to 99" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_agents_per_process_auto_puts_about_two_agent_processes_on_a_core():
    from tubempc.launcher import auto_per_process, groups
    assert [auto_per_process(n, 2) for n in (1, 3, 12, 30, 100)] == [1, 1, 3, 8, 25]
    assert auto_per_process(30, 8) == 2 and auto_per_process(5, None) == 3
    for n in range(1, 60):
        for cores in (1, 2, 4, 16):
            k = auto_per_process(n, cores)
            assert len(groups(range(1, n + 1), k)) <= max(1, min(n, 2 * cores))
    r = subprocess.run(EXE + ["run", str(PAPER), "--agents-per-process", "many"], cwd=ROOT, env=ENV,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "expected a positive integer or auto, got 'many'" in r.stderr
