"""The message cost of one feedback tick at N agents: CPU time of the plant and of the hosts per tick.

    .venv/bin/python bench/bench_tick_cost.py [--agents 100] [--hosts 4] [--ticks 300]

A stand-in plant process and `--hosts` host processes over Zenoh on loopback, with the codec and the
Inbox the real processes use, and no control: per tick the plant sends the states and waits for every
command.  Two layouts, measured one after the other in the same processes:
  per-agent  (what tubempc does) one State per agent on agent/<i>/state, one Command per agent back;
  batched    one message with every state on one key, one message per host with its agents' commands.
Prints the median and p95 wall time of a tick and the CPU seconds per tick of the plant and of a host.
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tubempc.protocol.net import Inbox, config, free_ports, open_session, publisher  # noqa: E402
from tubempc.protocol.codec import decode, encode  # noqa: E402
from tubempc.protocol.messages import Command, State  # noqa: E402


def host(ids: list[int], layout: str, endpoint: str) -> None:
    s = open_session(config([], [endpoint]))
    inbox = Inbox()
    if layout == "per-agent":
        subs = [s.declare_subscriber(f"b/agent/{i}/state", inbox.message_sink) for i in ids]
        pubs = {i: publisher(s, f"b/agent/{i}/cmd", True) for i in ids}
    else:
        subs = [s.declare_subscriber("b/states", inbox.message_sink)]
        pub = publisher(s, f"b/host/{ids[0]}/cmds", True)
    subs.append(s.declare_subscriber("b/stop", inbox.message_sink))
    ready = publisher(s, f"b/ready/{ids[0]}")
    ready.put(b"1")
    u = np.zeros(2)
    c0 = None
    while True:
        ev = inbox.get(0.5)
        if ev is None:
            ready.put(b"1")
            continue
        if ev[1] == "b/stop":
            break
        if c0 is None:
            c0 = os.times()
        if layout == "per-agent":
            st = decode(ev[2])
            pubs[st.agent_id].put(encode(Command(agent_id=st.agent_id, tick=st.tick, u=u, x_bar=st.x, u_bar=u)))
        else:
            m = msgpack.unpackb(ev[2])
            X = np.frombuffer(m["x"]).reshape(-1, 2)
            pub.put(msgpack.packb({"tick": m["tick"], "ids": ids, "u": np.zeros((len(ids), 2)).tobytes(),
                                   "x_bar": X[[i - 1 for i in ids]].tobytes()}))
    t = os.times()
    print(t.user + t.system - c0.user - c0.system, flush=True)
    for d in subs:
        d.undeclare()
    s.close()


def plant(n: int, n_hosts: int, ticks: int) -> None:
    port, = free_ports(1)
    ep = f"tcp/127.0.0.1:{port}"
    s = open_session(config([ep], []))
    groups = [list(g) for g in np.array_split(np.arange(1, n + 1), n_hosts)]
    for layout in ("per-agent", "batched"):
        inbox = Inbox()
        subs = [s.declare_subscriber("b/ready/*", inbox.message_sink),
                s.declare_subscriber("b/agent/*/cmd" if layout == "per-agent" else "b/host/*/cmds",
                                     inbox.message_sink)]
        procs = [subprocess.Popen([sys.executable, __file__, "--host", ",".join(map(str, map(int, g))),
                                   "--layout", layout, "--endpoint", ep], stdout=subprocess.PIPE, text=True)
                 for g in groups]
        seen = set()
        while len(seen) < n_hosts:
            ev = inbox.get(0.5)
            if ev is not None and "/ready/" in ev[1]:
                seen.add(ev[1])
        time.sleep(1.0)  # the hosts' subscriptions propagate
        while inbox.get(None) is not None:
            pass
        pubs = [publisher(s, f"b/agent/{i}/state", True) for i in range(1, n + 1)]
        one = publisher(s, "b/states", True)
        X = np.random.default_rng(0).random((n, 2))
        walls, c0 = [], os.times()
        for tick in range(ticks):
            t0 = time.perf_counter()
            if layout == "per-agent":
                for i in range(1, n + 1):
                    pubs[i - 1].put(encode(State(agent_id=i, tick=tick, t=0.1 * tick, x=X[i - 1])))
                need = n
            else:
                one.put(msgpack.packb({"tick": tick, "x": X.tobytes()}))
                need = n_hosts
            got = 0
            while got < need:
                ev = inbox.get(2.0)
                if ev is None:
                    raise SystemExit(f"{layout}: tick {tick}: {got} of {need} answers")
                if "/ready/" in ev[1]:
                    continue
                if layout == "per-agent":
                    decode(ev[2])
                else:
                    m = msgpack.unpackb(ev[2])
                    np.frombuffer(m["u"]).reshape(-1, 2)
                got += 1
            walls.append(time.perf_counter() - t0)
        c1 = os.times()
        s.put("b/stop", b"")
        host_cpu = [float(p.communicate(timeout=30)[0].split()[-1]) for p in procs]
        for d in subs + pubs + [one]:
            d.undeclare()
        walls.sort()
        plant_cpu = (c1.user + c1.system - c0.user - c0.system) / ticks
        print(f"| {layout} | {n} | {n_hosts} | {1e3 * statistics.median(walls):.2f} ms | "
              f"{1e3 * walls[int(0.95 * len(walls))]:.2f} ms | {1e3 * plant_cpu:.2f} ms | "
              f"{1e3 * max(host_cpu) / ticks:.2f} ms |", flush=True)
    s.close()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--agents", type=int, default=100)
    ap.add_argument("--hosts", type=int, default=4)
    ap.add_argument("--ticks", type=int, default=300)
    ap.add_argument("--host", help=argparse.SUPPRESS)
    ap.add_argument("--layout", help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.host:
        host([int(i) for i in a.host.split(",")], a.layout, a.endpoint)
        return
    print(f"load average before: {os.getloadavg()[0]:.2f}")
    print("| layout | agents | hosts | tick median | tick p95 | plant CPU per tick | host CPU per tick (max over hosts) |")
    print("|---|---|---|---|---|---|---|")
    plant(a.agents, a.hosts, a.ticks)


if __name__ == "__main__":
    main()
