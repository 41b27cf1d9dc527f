"""Round-trip latency over Zenoh on loopback between two processes (peers, explicit endpoints).

    .venv/bin/python bench/bench_transport.py [--n 2000]

Modes: `raw`    - a 2 KB payload echoed by a callback (the transport floor);
       `plan`   - an encoded 2 KB Plan, decoded and re-encoded by the echo through the same
                  Inbox/queue path the agent and plant processes use;
       `fanout` - one lockstep tick without control: a State to each of 3 echo processes, each
                  answering with a Command, all decoded (the floor of a multi-process tick).
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from tubempc.protocol.codec import decode, encode  # noqa: E402
from tubempc.protocol.messages import Command, Plan, State  # noqa: E402
from tubempc.protocol.net import Inbox, config, free_ports, open_session  # noqa: E402


def plan_msg(step: int) -> Plan:
    H = 60  # 61 x 2 + 60 x 2 floats: about 2 KB on the wire
    return Plan(agent_id=1, step=step, t=0.1 * step, z_tilde=0.3, x_bar=np.random.rand(H + 1, 2),
                u_bar=np.random.rand(H, 2))


def echo(listen: str, mode: str, me: int = 0) -> None:
    s = open_session(config([listen], [], None, None))
    inbox = Inbox()
    sub = s.declare_subscriber(f"bench/ping/{me}", inbox.sink("ping"))
    pub = s.declare_publisher(f"bench/pong/{me}")
    token = s.liveliness().declare_token(f"bench/echo/{me}")
    try:
        while True:
            ev = inbox.get(5.0)
            if ev is None:
                break
            data = ev[2]
            if data == b"stop":
                break
            if mode == "plan":
                data = encode(decode(data, expect=Plan))
            elif mode == "fanout":
                st = decode(data, expect=State)
                data = encode(Command(agent_id=st.agent_id, tick=st.tick, u=st.x, x_bar=st.x, u_bar=st.x))
            pub.put(data)
    finally:
        token.undeclare()
        sub.undeclare()
        s.close()


def measure(mode: str, n: int) -> dict:
    k_echo = 3 if mode == "fanout" else 1
    ports = free_ports(k_echo + 1)
    children = [subprocess.Popen([sys.executable, __file__, "--echo", f"tcp/127.0.0.1:{p}", "--mode", mode,
                                  "--me", str(e)]) for e, p in enumerate(ports[1:])]
    s = open_session(config([f"tcp/127.0.0.1:{ports[0]}"], [f"tcp/127.0.0.1:{p}" for p in ports[1:]], None, None))
    inbox = Inbox()
    sub = s.declare_subscriber("bench/pong/*", inbox.sink("pong"))
    alive = s.liveliness().declare_subscriber("bench/echo/*", inbox.sink("alive"), history=True)
    pubs = [s.declare_publisher(f"bench/ping/{e}") for e in range(k_echo)]
    try:
        seen = 0
        while seen < k_echo and (ev := inbox.get(10.0)) is not None:
            seen += ev[0] == "alive"
        time.sleep(0.5)
        rtts = []
        raw = encode(plan_msg(0)) if mode == "raw" else None
        for k in range(n + 100):
            t0 = time.perf_counter()
            for e, pub in enumerate(pubs):
                if mode == "fanout":
                    pub.put(encode(State(agent_id=e + 1, tick=k, t=0.01 * k, x=np.array([0.1, 0.2]))))
                else:
                    pub.put(raw if mode == "raw" else encode(plan_msg(k)))
            got = 0
            while got < k_echo:
                ev = inbox.get(5.0)
                if ev is None:
                    raise SystemExit("echo did not answer")
                if ev[0] != "pong":
                    continue
                got += 1
                if mode == "plan":
                    decode(ev[2], expect=Plan)
                elif mode == "fanout":
                    decode(ev[2], expect=Command)
            if k >= 100:  # warm-up excluded
                rtts.append(time.perf_counter() - t0)
        rtts.sort()
        return {"mode": mode, "payload_bytes": len(encode(plan_msg(0))) if mode != "fanout" else None, "n": n,
                "rtt_median_ms": 1e3 * statistics.median(rtts), "rtt_p95_ms": 1e3 * rtts[int(0.95 * (n - 1))],
                "one_way_median_ms": 0.5e3 * statistics.median(rtts)}
    finally:
        for pub in pubs:
            pub.put(b"stop")
        for child in children:
            child.wait(timeout=10)
        alive.undeclare()
        sub.undeclare()
        s.close()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--echo")
    ap.add_argument("--mode", default="plan")
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--me", type=int, default=0)
    args = ap.parse_args()
    if args.echo:
        echo(args.echo, args.mode, args.me)
        return
    for mode in ("raw", "plan", "fanout"):
        print(json.dumps(measure(mode, args.n)))


if __name__ == "__main__":
    main()
