"""An unsecured run against an intruder who can reach every key (real processes, real Zenoh on loopback).

Without TLS and ACL nothing stops an outsider from publishing; what the protocol guarantees is that
no message beyond its sender's role can stall, crash or steer the run: codec-valid messages from
the future, of the wrong size, outside the input box, or of another run are rejected and counted."""
from __future__ import annotations

import json
import threading

import numpy as np
import zenoh

from tubempc.protocol.net import free_ports
from tubempc.protocol.codec import decode, encode
from tubempc.protocol.messages import Command, Control, Plan, States

from harness.bus import cmds
from harness.cli import EXE
from harness.cluster import scenario_file, wait_for_t
from harness.equal import assert_equals_sim


def intruder(c) -> zenoh.Session:
    """A peer that every process of the cluster connects to (so it is there from the first tick)."""
    ep = f"tcp/127.0.0.1:{free_ports(1)[0]}"
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([ep]))
    s = zenoh.open(conf)
    c.eps["intruder"] = ep
    return s


def test_codec_valid_messages_beyond_their_role_are_rejected_and_the_run_equals_sim(cluster, sim_out):
    c = cluster()
    s = intruder(c)

    def watch(sample):  # the run id and the tick are in the clear in an unsecured run
        try:
            st = decode(sample.payload.to_bytes(), expect=States)
            seen["run_id"], seen["tick"] = st.run_id, st.tick
        except Exception:  # noqa: BLE001
            pass
    seen = {"run_id": None, "tick": 0}
    subs = [s.declare_subscriber(f"tubempc/{c.run}/states", watch)]
    for who in ("plant", 1, 2, 3):
        c.start(who)
    done, sent = threading.Event(), [0]

    def inject():
        while not done.wait(0.02):
            rid, tick = seen["run_id"], seen["tick"]
            if rid is None:
                continue
            N = 20
            for key, msg in [
                ("states", States(run_id=rid, tick=tick + 50, t=0.0, x=np.zeros(6))),  # future
                ("states", States(run_id=rid, tick=tick + 1, t=0.0, x=np.zeros(7))),  # size
                ("agent/1/plan", Plan(run_id=rid, agent_id=1, step=tick // 10 + 40, t=0.0, z_tilde=0.3,
                                      x_bar=np.zeros((N + 1, 2)), u_bar=np.zeros((N, 2)))),
                ("agent/1/plan", Plan(run_id=rid, agent_id=1, step=tick // 10 + 1, t=0.0, z_tilde=0.3,
                                      x_bar=np.zeros((N + 1, 3)), u_bar=np.zeros((N, 2)))),
                ("cmds/2", cmds(Command(run_id=rid, agent_id=2, tick=tick, u=np.array([40.0, 0.0]),
                                        x_bar=np.zeros(2), u_bar=np.zeros(2)))),  # outside U
                ("cmds/2", cmds(Command(run_id=rid, agent_id=2, tick=tick + 30, u=np.zeros(2), x_bar=np.zeros(2),
                                        u_bar=np.zeros(2)))),  # future
                ("cmds/2", cmds(Command(run_id=rid, agent_id=1, tick=tick, u=np.zeros(2), x_bar=np.zeros(2),
                                        u_bar=np.zeros(2)))),  # agent 1's command on agent 2's key
                ("control", Control(kind="stop", roster=(1, 2, 3), run_id=rid + 1)),  # another run
                ("states", States(run_id=rid + 1, tick=tick + 1, t=0.0, x=np.zeros(6))),
            ]:
                s.put(f"tubempc/{c.run}/{key}", msg if isinstance(msg, bytes) else encode(msg))
                sent[0] += 1
            s.put(f"tubempc/{c.run}/states", b"\x81\xa1v\x01" + b"\x00" * 8)  # not a message
            sent[0] += 1
    t = threading.Thread(target=inject)
    t.start()
    try:
        summary = c.wait()
    finally:
        done.set()
        t.join()
        for sub in subs:
            sub.undeclare()
        s.close()
    assert sent[0] > 100
    assert summary["run"]["rejected_messages"] >= sent[0] // 2  # each reaches the plant or an agent, or both
    assert_equals_sim(c.out, sim_out)


def test_a_second_plant_with_the_same_run_name_is_refused_by_name(cluster, tmp_path):
    longer = scenario_file(tmp_path, 30.0)  # the first run must outlast the second plant's start
    ref = tmp_path / "sim"
    c = cluster(scenario=longer)
    c.spawn("sim", EXE + ["sim", str(longer), "--out", str(ref), "--rerun", "off"])  # beside the run; waited for
    # (exit 0) with it, killed with it
    for who in ("plant", 1, 2, 3):
        c.start(who)
    wait_for_t(c.out, 0.5)
    c2 = cluster(run=c.run)  # same name, its own ports, connected to the first run's peers
    c2.eps = {**c2.eps, **{k: v for k, v in c.eps.items() if k != "plant"}}
    c2.start("plant")
    p2 = c2.procs["plant"]
    p2.wait(timeout=60)
    err = c2.stderr("plant")
    assert p2.returncode == 1 and f"another plant is already running run '{c.run}'" in err, err
    c.wait()
    assert_equals_sim(c.out, ref)
