"""Nothing from outside crashes, stalls or corrupts a run (issue 23): tokens, keys and replies from anyone.

Driven through the sans-I/O sessions on the in-memory bus of test_sessions (no Zenoh): a faked
liveliness token (B11), crafted commands keys (B12), a token that goes before the start (B10).
"""
from __future__ import annotations

import numpy as np
import pytest

from tubempc.agents.controller import AgentController
from tubempc.agents.session import REQUERY_INTERVAL, AgentSession
from tubempc.plant.session import PlantSession
from tubempc.protocol import keys
from tubempc.protocol.actions import Token
from tubempc.protocol.codec import ProtocolError

from common import PAPER
from test_sessions import RUN, Bus, Peer, des, scn, short, sim_rows  # noqa: F401 - des, scn: fixtures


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
        if b.now >= 3.0 and not real:  # the real agent comes 3 s later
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
    assert plant.s.rejected == 3
    for i in s3.ids:
        assert np.array_equal(plant.s.rec.rows[i], ref.rows[i])
