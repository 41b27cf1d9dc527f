"""Agents on separate hosts: four Linux network namespaces on a bridge, one process each.

Every process listens on 0.0.0.0 as in the README's commands for separate hosts; every agent knows only the
plant's address (as on separate machines); Zenoh gossip links the agents to each other. Plain tcp, and secured
(`tubempc secure --host ADDR` for every host, then tls/ endpoints and --secure). Needs root and iproute2, as on CI;
elsewhere the test says why it cannot run.
"""
from __future__ import annotations

import csv
import os
import shutil
import subprocess

import numpy as np
import pytest

from common import ENV, EXE, PAPER, ROOT, reap, run_cli, wait_all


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
def test_plant_and_agents_on_four_hosts(hosts, tmp_path, secured):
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
        procs.append(subprocess.Popen(["ip", "netns", "exec", ns0] + EXE + [
            "plant", "--scenario", str(PAPER), "--out", str(out), "--run", run, "--rerun", "off",
            "--listen", f"{proto}/0.0.0.0:7447", "--join-timeout", "60", *sec], cwd=ROOT, env=ENV, stderr=subprocess.PIPE, text=True))
        for i, (ns, addr) in enumerate(agents, start=1):
            procs.append(subprocess.Popen(["ip", "netns", "exec", ns] + EXE + [
                "agent", "--scenario", str(PAPER), "--id", str(i), "--run", run, "--listen", f"{proto}/0.0.0.0:7448",
                "--connect", plant_ep, "--join-timeout", "60", *sec], cwd=ROOT, env=ENV, stderr=subprocess.PIPE,
                text=True))
        wait_all(procs)
    finally:
        reap(procs)
    sim_out = tmp_path / "sim"
    subprocess.run(EXE + ["sim", str(PAPER), "--out", str(sim_out), "--rerun", "off"], cwd=ROOT, env=ENV,
                   check=True, capture_output=True)

    def read(d):
        with open(d / "trajectory.csv") as fh:
            return np.array(list(csv.reader(fh))[1:], dtype=float)
    assert np.abs(read(out) - read(sim_out)).max() <= 1e-9
