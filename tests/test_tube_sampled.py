"""The tube of the sampled feedback and rho / k_under = "auto" (docs/tube.md, issue 21).

Under the worst-case disturbance (||w|| at the bound along x - x_bar), `sim` of every shipped scenario keeps
max ||x - x_bar|| <= z_s <= z_tilde; for a single integrator the bound z_s = w / k is attained; "auto" certifies
the paper's scenario with its own input box; a gain whose sampled loop does not contract is refused.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib

import numpy as np
import pytest

from tubempc import sim
from tubempc.plant.report import write_report
from tubempc.problem.checks import ScenarioError
from tubempc.problem.disturbances import Disturbance
from tubempc.problem.scenario import load, parse
from tubempc.problem.tube import DesignError, design, sampled_tube

from harness.cli import CERTIFIED, ROOT

# the swarms (chain12, grid30, grid100) take minutes to design and simulate: bench/tube_worst_case.py checks them
# the same way (figures in docs/tube.md)
SWARMS = {"chain12", "grid30", "grid100"}
SHIPPED = sorted(p for p in (ROOT / "scenarios").glob("*.toml") if p.stem not in SWARMS)
AUTO = ROOT / "scenarios" / "paper-auto.toml"
# simulated seconds: long enough for ||z|| to settle near its bound (time constant 1 / (k J - L) < 1 s)
DURATION = 2.0


def worst_case(scn, d, duration: float):
    """scn with every agent's disturbance at the design's w, along x - x_bar (the design is unchanged: with
    computed constants sup ||w|| = bound = the w used; declared constants do not read the disturbance)."""
    agents = [dataclasses.replace(a, disturbance=Disturbance("worst_case", a.n, {"bound": d.agents[a.id].used["w"]}))
              for a in scn.agents]
    return dataclasses.replace(scn, agents=agents, duration=min(duration, scn.duration))


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_sampled_bound_holds_under_the_worst_case(path, tmp_path):
    scn = load(path)
    d = design(scn)
    ws = worst_case(scn, d, DURATION)
    s = sim.run(ws, d, tmp_path)
    assert s["run"]["status"] == "completed"
    for i, a in s["agents"].items():
        ad = d.agents[int(i)]
        assert ad.sampled["gamma"] < 1 and ad.z_sampled <= ad.z_tilde
        assert a["tube_radius_sampled"] == ad.z_sampled
        assert a["max_tube_deviation"] <= ad.z_sampled, (i, a["max_tube_deviation"], ad.z_sampled)
        assert a["tube_ratio_sampled"] == pytest.approx(a["max_tube_deviation"] / ad.z_sampled)
        assert a["max_tube_deviation"] > 0.1 * ad.z_sampled  # the disturbance does push the error out


SINGLE = """
name = "single"
[problem]
workspace = [[-5.0, 5.0], [-5.0, 5.0]]
delta = 0.1
horizon = 0.5
duration = 1.5
epsilon = 0.01
constants = "computed"
feedback_rate = 10
[defaults]
radius = 0.5
sensing_range = 5.0
model = { name = "single_integrator" }
input_box = [[-2.0, 2.0], [-2.0, 2.0]]
disturbance = { name = "worst_case", bound = 0.2 }
Q = 1.0
R = 1.0
P = "auto"
rho = 0.25
k_under = 49.0
[[agent]]
id = 1
x0 = [1.0, 1.0]
x_des = [1.0, 1.0]
[[agent]]
id = 2
x0 = [-1.0, -1.0]
x_des = [-1.0, -1.0]
"""


def test_single_integrator_attains_the_sampled_bound(tmp_path):
    """x' = u + w, k = 50, h = 0.01 (hk = 0.5): beta = 0.5, z_s = w h / (1 - beta) = w / k, attained."""
    scn = parse(tomllib.loads(SINGLE), "single.toml")
    d = design(scn)
    a = d.agents[1]
    assert a.k == pytest.approx(50.0) and a.sampled["beta"] == pytest.approx(0.5)
    assert a.z_sampled == pytest.approx(0.2 / 50.0) and a.z_sampled <= a.z_tilde
    s = sim.run(scn, d, tmp_path)
    for i in ("1", "2"):
        dev = s["agents"][i]["max_tube_deviation"]
        assert 0.999 * a.z_sampled <= dev <= a.z_sampled * (1 + 1e-9)
    paths = {p.name for p in write_report(tmp_path)}  # a bar per agent: the tube the run used
    assert "tube_ratio.png" in paths
    assert "max‖x−x̄‖/z_s" in (tmp_path / "report" / "report.md").read_text()


def test_sampled_tube_reduces_to_the_norm_form_of_lemma_2():
    """h -> 0 with beta = 1 - h k J: z_s -> w / (k J - L) <= z_tilde of eq. (17), equal at 4 rho k_under J = 1."""
    L, J, w, ku = 3.5, 1.0, 0.3, 2.0
    for rho in (0.1, 1.0 / (4 * ku * J), 1.0):
        k = ku + (L + 1 / (4 * rho)) / J
        z_tilde = math.sqrt(rho) * w / math.sqrt(ku * J)
        h = 1e-7
        z_s = sampled_tube(L, w, 1 - h * k * J, h)[1]
        assert z_s == pytest.approx(w / (k * J - L), rel=1e-5)
        assert z_s <= z_tilde * (1 + 1e-5)
        if 4 * rho * ku * J == 1:
            assert z_s == pytest.approx(z_tilde, rel=1e-5)
    assert math.isinf(sampled_tube(L, w, 0.99, 0.01)[1])  # gamma = 0.99 + e^{0.035} - 1 >= 1


def test_auto_certifies_the_paper_with_its_own_input_box():
    d = design(load(AUTO))
    assert d.certified, d.text()
    for a in d.agents.values():
        assert a.auto is not None and a.auto["binds"] in a.margins
        assert min(a.margins.values()) > min(a.auto["before"]["margins"].values())
        assert a.sampled["k_range"][0] < a.k < a.sampled["k_range"][1]
        assert a.z_sampled <= a.z_tilde <= a.z_sampled * (1 + 1e-5)
        assert np.all(a.input_box_tightened[:, 0] < a.u_ss) and np.all(a.u_ss < a.input_box_tightened[:, 1])
    assert d.agents[2].auto["before"]["margins"]["input"] < 0  # at rho = k_under = 1 u_ss is outside U_bar
    text = d.text()
    assert "CERTIFIED:" in text and "auto: rho = " in text and "binds: input margin" in text


def _variant(path, *edits):
    text = path.read_text()
    for old, new in edits:
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    return parse(tomllib.loads(text), str(path))


def test_a_gain_that_does_not_contract_is_refused():
    scn = _variant(CERTIFIED, ("k_under = 1.0", "k_under = 100.0"))
    with pytest.raises(DesignError) as exc:
        design(scn)
    msg = str(exc.value)
    assert "agent 1" in msg and "does not contract" in msg and "k = 103.8" in msg and "h = 0.01 s" in msg
    assert "3.599 < k < 68.31" in msg and "\n" not in msg


def test_one_auto_keeps_the_other_fixed():
    d = design(_variant(AUTO, ('\nk_under = "auto"', "\nk_under = 5.0")))
    for a in d.agents.values():
        assert a.k_under == 5.0 and a.rho > 0 and a.z_sampled <= a.z_tilde


@pytest.mark.parametrize("value", ['"fast"', "-1.0", "true"])
def test_rho_must_be_positive_or_auto(value):
    with pytest.raises(ScenarioError, match=r"agent\[id=1\]\.rho"):
        _variant(CERTIFIED, ("rho = 1.0", f"rho = {value}"))


@pytest.mark.parametrize("seed,family", [(2, "damped_integrator"), (4, "single_integrator"), (6, "mixed")])
def test_sampled_bound_holds_on_generated_scenarios(seed, family, tmp_path):
    """The same property over the generator's certified scenarios (tubempc/generate.py), short runs."""
    from tubempc.generate import generate
    _, scn, d = generate(seed, 3, family, duration=2.0)
    s = sim.run(worst_case(scn, d, 2.0), d, tmp_path)
    assert s["run"]["status"] == "completed"
    for i, a in s["agents"].items():
        assert 0.1 * d.agents[int(i)].z_sampled < a["max_tube_deviation"] <= d.agents[int(i)].z_sampled
