"""A wire fuzzer (issue 23): noise on every kind of input a session takes from the network, during a run.

Hypothesis draws keys under the run's prefix (well-formed and not, ids in and out of the roster, crafted
commands ranges), liveliness tokens coming and going, extra replies to the announcement queries and
payloads (bytes, msgpack of any shape, the protocol's messages with fields of any value, real messages
with a byte flipped).  They are fed to the sans-I/O plant and agents on the in-memory bus of test_sessions
(no Zenoh) while the run goes on, in both clocks.  Asserted: no exception escapes a session, no event makes
a session return more than a few actions (no unbounded work), and once the noise stops the run finishes and
equals `sim` to the last bit, no agent lost.

Not noise here: forgeries an unsecured run is open to by design (a valid message needs the plant's random
62-bit run id, which the fuzzer never draws; a token's DELETE on a live roster agent's own key looks like
that agent leaving; a `start` to an agent that has not joined yet binds it to whoever sent it).
"""
from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from tubempc.plant.session import PlantSession
from tubempc.protocol.codec import encode
from tubempc.protocol.messages import Announce, Command, Commands, Control, Plan, Ready, States

from harness.bus import RUN, Bus, Peer, agent, match, short, sim_rows

RUN_ID = 0x2C3E_5A7F_1B2D_4E6F  # the plant's; never drawn below (run ids are drawn from 0..2**16)
PREFIX = f"tubempc/{RUN}/"
MAX_ACTIONS = 64  # actions one event may cause: a bounded reaction (the roster has 3 agents)

ids = st.one_of(st.integers(1, 5), st.integers(0, 2**64), st.integers(-5, -1),
                st.sampled_from(["01", "x", "", "9" * 25, "1e3", "*", " 1"]))
ranges = st.lists(st.tuples(st.integers(1, 10**6), st.integers(0, 10**6)), min_size=1, max_size=8).map(
    lambda rs: "_".join(f"{a}-{a + d}" if d else str(a) for a, d in rs))
crafted = st.just("_".join(f"{200002 * k + 1}-{200002 * k + 100001}" for k in range(100)))
suffix = st.one_of(
    st.builds("alive/agent/{}".format, ids), st.just("alive/plant"), st.builds("alive/sub/{}/{}".format, ids, ids),
    st.builds("agent/{}/announce".format, ids), st.builds("agent/{}/plan".format, ids),
    st.builds("agent/{}/ready".format, ids), st.just("states"), st.just("control"),
    st.builds("cmds/{}".format, st.one_of(ids, ranges, crafted)), st.just("cmds/1-3"),
    st.builds("near/{}/{}/{}".format, ids, ids, ids), st.text(max_size=40))
keys_st = st.one_of(suffix.map(PREFIX.__add__), st.builds("tubempc/{}/{}".format, st.text(max_size=8), suffix),
                    st.text(max_size=60))

leaves = st.one_of(st.none(), st.booleans(), st.integers(-2**63, 2**64 - 1), st.floats(), st.text(max_size=20),
                   st.binary(max_size=20))
shapes = st.recursive(leaves, lambda c: st.one_of(st.lists(c, max_size=5), st.dictionaries(st.text(max_size=8), c,
                                                                                           max_size=5)),
                      max_leaves=20)
small_ids = st.integers(1, 4)
arr = st.integers(0, 6).flatmap(lambda n: st.lists(st.floats(allow_nan=True), min_size=n, max_size=n)).map(np.array)
mat = st.tuples(st.integers(0, 6), st.integers(0, 3)).map(lambda s: np.zeros(s))


def safe(make):
    """The encoded message `make` builds, or the bytes of its arguments when the constructor refuses them."""
    def build(*args):
        try:
            return encode(make(*args))
        except Exception:  # noqa: BLE001 - a message the constructor or encoder refuses
            return repr(args).encode()[:200]
    return build


messages = st.one_of(
    st.builds(safe(lambda r, k, x: States(run_id=r, tick=k, t=0.0, x=x)), st.integers(0, 2**16),
              st.integers(-2, 10**9), arr),
    st.builds(safe(lambda r, i, k, x, u: Plan(run_id=r, agent_id=i, step=k, t=0.0, z_tilde=0.3, x_bar=x, u_bar=u)),
              st.integers(0, 2**16), small_ids, st.integers(-2, 10**9), mat, mat),
    st.builds(safe(lambda r, kind: Control(kind=kind, roster=(1, 2, 3), run_id=r)), st.integers(0, 2**16),
              st.sampled_from(["stop", "abort"])),
    st.builds(safe(lambda r, i: Ready(agent_id=i, neighbours=(1, 2), run_id=r, from_step=0)), st.integers(0, 2**16),
              small_ids),
    st.builds(safe(lambda r, i, k, u: Commands.pack([Command(agent_id=i, tick=k, u=u, x_bar=np.zeros(2),
                                                             u_bar=np.zeros(u.size), run_id=r)])),
              st.integers(0, 2**16), small_ids, st.integers(-2, 10**6), arr),
    st.builds(safe(lambda i, r: Announce(agent_id=i, x0=np.zeros(2), radius=r, sensing_range=r, z_tilde=r,
                                         trigger=0.0, speed=0.0)), small_ids, st.floats()),
)


payloads = st.one_of(st.binary(max_size=300), shapes.map(lambda v: msgpack.packb(v, use_bin_type=True)),
                     messages)
events = st.lists(st.one_of(
    st.tuples(st.just("msg"), keys_st, payloads),
    st.tuples(st.just("live"), keys_st, st.booleans()),
    st.tuples(st.just("reply"), keys_st, payloads),
    st.tuples(st.just("flip"), st.integers(0, 10**6), st.integers(0, 255)),
), min_size=1, max_size=6)


class NoisyBus(Bus):
    """The bus, with extra replies to every announcement query, every event's reaction bounded, and the
    last real message kept (the fuzzer re-sends it with a byte flipped)."""

    def __init__(self):
        super().__init__()
        self.extra_replies: list[tuple[str, bytes]] = []
        self.last_real: tuple[str, bytes] | None = None

    def perform(self, p, actions):
        actions = list(actions)
        assert len(actions) <= MAX_ACTIONS, (p.name, actions[:5])
        for a in actions:
            if type(a).__name__ == "Query" and not a.liveliness and self.extra_replies:
                pool = [(k, d) for k, d in self.served.items() if match(a.selector, k)] + self.extra_replies
                self.perform(p, p.s.receive_replies(pool, self.now))
                continue
            if type(a).__name__ == "Publish" and p.name != "intruder":
                self.last_real = (a.key, a.data)
            super().perform(p, [a])


def live_roster_key(bus: Bus, key: str) -> bool:
    return key in bus.tokens and bus.tokens[key].name != "intruder"


def feed(bus: NoisyBus, evs) -> None:
    for kind, key, value in evs:
        if kind == "msg":
            bus.inject(key, value)
        elif kind == "reply":
            bus.extra_replies = (bus.extra_replies + [(key, value)])[-8:]
        elif kind == "flip" and bus.last_real is not None:
            k, data = bus.last_real
            if data:
                b = bytearray(data)
                b[key % len(b)] ^= value or 1
                bus.inject(k, bytes(b))
        elif kind == "live" and not (live_roster_key(bus, key)):  # not a forged DELETE of a live agent's token
            for q in bus.peers:
                if any(match(w, key) for w in q.watches):
                    q.inbox.append(("live", key, value))


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_noise_on_every_input_crashes_nothing_and_the_run_still_equals_sim(scn, des, clock):
    s3 = short(scn, 3)
    ref = sim_rows(s3, des)
    bus = NoisyBus()
    plant = bus.add("plant", PlantSession(s3, des, RUN, clock=clock, run_id=RUN_ID))
    for i in s3.ids:
        bus.add(i, agent(s3, des, i))
    seen = []

    @settings(max_examples=80, deadline=None, database=None, derandomize=True, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(evs=events, advance=st.booleans())
    def noise(evs, advance):
        feed(bus, evs)
        seen.append(plant.s.phase)
        if advance and plant.finished is None and not bus.step():
            bus.now += 0.001

    noise()
    bus.extra_replies = []
    bus.run(plant)
    assert plant.finished.status == "completed", plant.logs[-5:]
    assert not plant.s.lost
    for i in s3.ids:
        assert np.array_equal(plant.s.rec.rows[i], ref.rows[i]), i
    assert plant.s.stats.rejected > 0 and {"joining", "running"} <= set(seen), set(seen)
    print(f"{clock}: {plant.s.stats.rejected} rejected by the plant, "
          f"{sum(p.s.counters['rejected'] for p in bus.peers if p.name != 'plant')} by the agents; phases {set(seen)}")
