"""`tubempc sim`'s batched loop: the batched feedback and the counted plan sizes equal the per-agent ones."""
from __future__ import annotations

import dataclasses

import numpy as np

from tubempc import sim
from tubempc.agents.controller import Feedback, in_process
from tubempc.plant.recorder import Recorder
from tubempc.plant.world import World
from tubempc.problem import scenario
from tubempc.problem.tube import design

from harness.cli import PAPER


def _short(text: str, tmp_path, steps: int):
    path = tmp_path / "s.toml"
    path.write_text(text)
    scn = scenario.load(path)
    return dataclasses.replace(scn, duration=steps * scn.delta)


def test_batched_feedback_is_each_controllers_to_the_bit():
    scn = scenario.load(PAPER)
    scn = dataclasses.replace(scn, duration=3 * scn.delta)
    d = design(scn)
    ctrls = in_process(scn, d)
    world, rec = World(scn), Recorder(scn, d)
    sim.closed_loop(scn, d, ctrls, world, rec)  # the plans of steps 2 and 3 stay in the controllers
    ids = world.ids
    fb = Feedback([ctrls[i] for i in ids])
    rng = np.random.default_rng(3)
    for tick in range(2 * scn.feedback_rate, 4 * scn.feedback_rate):
        X = world.X + rng.normal(scale=0.3, size=world.X.size)
        u, x_bar, u_bar = fb(tick, X)
        for i in ids:
            s = world.state_slice(i)
            one = ctrls[i].feedback(tick, X[s])
            assert u[s].tobytes() == one.u.tobytes(), (tick, i)
            assert x_bar[s].tobytes() == one.x_bar.tobytes() and u_bar[s].tobytes() == one.u_bar.tobytes()
    # and the loop recorded the same: u of every recorded tick from the plans it kept (step 2 on)
    t = 2 * scn.feedback_rate
    for k, i in enumerate(ids):
        s = world.state_slice(i)
        x = rec.data[t, k, :s.stop - s.start]
        assert rec.data[t, k, 2 * 2 + 2:2 * 2 + 4].tobytes() == ctrls[i].feedback(t, x).u.tobytes()


def test_counted_plan_sizes_are_the_encoded_ones(tmp_path, monkeypatch):
    """Full plans and "unchanged" notices (triggered exchange): every size SendSize counts is len(encode(...))."""
    text = PAPER.read_text().replace('# exchange = "triggered"', 'exchange = "triggered"')
    text = text.replace("# trigger = 0.28", "trigger = 0.28")
    scn = _short(text, tmp_path, 30)
    assert scn.exchange == "triggered"
    d = design(scn)
    seen = {"plan": 0, "notice": 0}

    class Checked(sim.SendSize):
        def __call__(self, msg, solve):
            got = super().__call__(msg, solve)
            assert got == sim.send_size(msg, solve), (msg.agent_id, msg.step)
            seen[got[0]] += 1
            return got

    monkeypatch.setattr(sim, "SendSize", Checked)
    rec = Recorder(scn, d)
    sim.closed_loop(scn, d, in_process(scn, d), World(scn), rec)
    assert seen["plan"] > 3 and seen["notice"] > 3, seen  # both kinds, beyond each agent's first
    assert sum(e["plans_sent"] + e["notices_sent"] for e in rec.exchange.values()) == 3 * 31
