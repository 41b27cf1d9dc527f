"""Agents on separate hosts: four Linux network namespaces on a bridge, one process each.

Every process listens on 0.0.0.0 as in the README's commands for separate hosts; every agent knows only the
plant's address (as on separate machines); Zenoh gossip links the agents to each other. Plain tcp, and secured
(`tubempc secure --host ADDR` for every host, then tls/ endpoints and --secure). Needs root and iproute2, as on CI;
elsewhere the test says why it cannot run.
"""
from __future__ import annotations

import os
import shutil
import subprocess

import pytest

from harness.cli import EXE, PAPER, reap, run_cli, start, stderr_of, wait_all
from harness.cluster import wait_for_t
from harness.equal import assert_equals_sim


def ip(*args: str, ns: str | None = None) -> None:
    cmd = (["ip", "netns", "exec", ns, "ip"] if ns else ["ip"]) + list(args)
    subprocess.run(cmd, check=True, capture_output=True)


@pytest.fixture
def hosts():
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("network namespaces need root and iproute2")
    tag = f"{os.getpid() % 10000}"
    subnet = f"10.231.{os.getpid() % 250}"
    names = [f"tm{tag}h{k}" for k in range(4)]
    bridge = f"tm{tag}br"
    made_ns, made_links = [], []
    try:
        ip("link", "add", bridge, "type", "bridge")
        made_links.append(bridge)
        ip("link", "set", bridge, "up")
        addrs = []
        for k, ns in enumerate(names):
            subprocess.run(["ip", "netns", "add", ns], check=True, capture_output=True)
            made_ns.append(ns)
            veth, peer = f"tm{tag}v{k}", f"tm{tag}p{k}"
            ip("link", "add", veth, "type", "veth", "peer", "name", peer)
            made_links.append(veth)
            ip("link", "set", peer, "netns", ns)
            ip("link", "set", veth, "master", bridge)
            ip("link", "set", veth, "up")
            addr = f"{subnet}.{k + 1}"
            ip("addr", "add", f"{addr}/24", "dev", peer, ns=ns)
            ip("link", "set", peer, "up", ns=ns)
            ip("link", "set", "lo", "up", ns=ns)
            addrs.append(addr)
    except subprocess.CalledProcessError as exc:
        for ns in made_ns:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        for link in made_links:
            subprocess.run(["ip", "link", "del", link], capture_output=True)
        pytest.skip(f"cannot build network namespaces here: {exc.stderr.decode().strip()}")
    yield list(zip(names, addrs))
    for ns in made_ns:
        subprocess.run(["ip", "netns", "del", ns], capture_output=True)
    for link in made_links:
        subprocess.run(["ip", "link", "del", link], capture_output=True)


@pytest.mark.parametrize("secured", [False, True], ids=["tcp", "secure"])
def test_plant_and_agents_on_four_hosts(hosts, tmp_path, secured, sim_out):
    (ns0, plant_addr), *agents = hosts
    run, out = f"hosts{os.getpid()}", tmp_path / "out"
    proto, sec = "tcp", []
    if secured:
        hosts_args = [a for _, addr in hosts for a in ("--host", addr)]
        r = run_cli("secure", PAPER, "--out", tmp_path / "secure", *hosts_args)
        assert r.returncode == 0, r.stderr
        proto, sec = "tls", ["--secure", str(tmp_path / "secure")]
    plant_ep = f"{proto}/{plant_addr}:7447"
    procs = []
    try:
        procs.append(start(["ip", "netns", "exec", ns0] + EXE + [
            "plant", "--scenario", PAPER, "--out", out, "--run", run, "--rerun", "off",
            "--listen", f"{proto}/0.0.0.0:7447", "--join-timeout", "60", *sec], tmp_path / "plant.stderr"))
        for i, (ns, addr) in enumerate(agents, start=1):
            procs.append(start(["ip", "netns", "exec", ns] + EXE + [
                "agent", "--scenario", PAPER, "--id", i, "--run", run, "--listen", f"{proto}/0.0.0.0:7448",
                "--connect", plant_ep, "--join-timeout", "60", *sec], tmp_path / f"agent{i}.stderr"))
        wait_all(procs)
    finally:
        reap(procs)
    assert_equals_sim(out, sim_out)


def test_a_two_second_partition_of_one_host_recovers(hosts, tmp_path):
    """realtime: agent 3's host is cut off for 2 s from t = 3 s (its link to the bridge down). The others go on,
    agent 2 replaces agent 3's missing plans by its candidates, agent 3's missed commands are counted and after
    a sampling period its body gets the safe input; after the partition agent 3 restarts its nominal state from
    the measurement and rejoins, and every agent reaches its target."""
    import json
    import threading
    import time
    (ns0, plant_addr), *agents = hosts
    run, out = f"part{os.getpid()}", tmp_path / "out"
    scn = tmp_path / "s.toml"  # 15 s: time to settle after the restart
    scn.write_text(PAPER.read_text().replace("duration = 10.0", "duration = 15.0"))
    procs = []
    veth3 = f"tm{os.getpid() % 10000}v3"
    try:
        procs.append(start(["ip", "netns", "exec", ns0] + EXE + [
            "plant", "--scenario", scn, "--out", out, "--run", run, "--rerun", "off", "--clock",
            "realtime", "--listen", "tcp/0.0.0.0:7447", "--join-timeout", "60", "-v"], tmp_path / "plant.stderr"))
        for i, (ns, addr) in enumerate(agents, start=1):
            procs.append(start(["ip", "netns", "exec", ns] + EXE + [
                "agent", "--scenario", scn, "--id", i, "--run", run, "--listen", "tcp/0.0.0.0:7448",
                "--connect", f"tcp/{plant_addr}:7447", "--join-timeout", "60", "-v"], tmp_path / f"agent{i}.stderr"))
        wait_for_t(out, 3.0)
        ip("link", "set", veth3, "down")
        time.sleep(2.0)
        ip("link", "set", veth3, "up")
        try:
            wait_all(procs, timeout=60)
        except Exception:
            for p in procs:
                if p.poll() is None:
                    p.kill()
            raise AssertionError("\n".join(stderr_of(p)[-3000:] for p in procs))
    finally:
        subprocess.run(["ip", "link", "set", veth3, "up"], capture_output=True)
        reap(procs)
    s = json.loads((out / "summary.json").read_text())
    assert s["run"]["status"] == "completed", s["run"]
    texts = [e["text"] for e in s["events"]]
    assert s["run"]["missed_commands"] > 0 and s["run"]["unreachable"] >= 1, texts  # the partition was felt:
    assert any("agent 3 rejoined" in t for t in texts), texts  # agent 3 was driven by the safe input, then back
    # (how soon after the partition the misses stop is timing, measured in RELIABILITY.md, not asserted)
    for i in (1, 2, 3):
        assert s["agents"][str(i)]["final_error"] < 0.1, s["agents"][str(i)]
    print(f"\npartition: missed {s['run']['missed_commands']}, candidates {s['run']['candidates']}, "
          f"tube violated {[i for i, a in s['agents'].items() if a['tube_violated']]}; " + "; ".join(
              t for t in texts if "missed the deadline" not in t))
