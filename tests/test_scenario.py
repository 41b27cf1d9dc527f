"""Tests for tubempc.scenario: every malformed scenario is one line on stderr naming the field, exit 2.

Each malformed file is scenarios/paper.toml with a small text edit, run through `tubempc design FILE`
in a subprocess; a few cases also go through `parse` / `load` directly to pin `ScenarioError.where`.
"""
from __future__ import annotations

import json
import os
import tomllib

import numpy as np
import pytest

from tubempc.problem.scenario import ScenarioError, load, neighbours, parse

from common import PAPER, run_cli

PAPER_TEXT = PAPER.read_text()

AGENT3 = "id = 3\nx0 = [-2.9, -4.0]\n"
AGENT1 = "id = 1\nx0 = [-3.0, 2.9]\n"




def edited(*edits: tuple[str, str]) -> str:
    """The text of paper.toml with each (old, new) replaced; old must occur exactly once."""
    text = PAPER_TEXT
    for old, new in edits:
        assert text.count(old) == 1, f"{old!r} occurs {text.count(old)} times in paper.toml"
        text = text.replace(old, new)
    return text


def test_paper_is_valid():
    scn = parse(tomllib.loads(PAPER_TEXT), str(PAPER))
    assert scn.ids == (1, 2, 3) and scn.N == 20 and scn.steps == 100
    assert scn.constants == "declared" and scn.cost == "tracking"
    a = scn.agent(2)
    assert a.n == a.m == 2 and a.P is None
    np.testing.assert_allclose(a.Q, 0.5 * np.eye(2))
    assert (a.L, a.J_lower, a.w_bound) == (2.5, 1.0, 0.3)


def test_far_agent3_has_no_neighbour():
    """The x0 used by the no-neighbour case really has none of the others within d = 5."""
    pos = {1: np.array([-3.0, 2.9]), 2: np.array([-2.5, -0.2]), 3: np.array([4.9, -4.9])}
    assert all(np.linalg.norm(pos[3] - pos[j]) >= 5.0 for j in (1, 2))
    assert neighbours(3, pos, 5.0) == ()
    assert neighbours(2, pos, 5.0) == (1,)


# (id, text of the scenario file, substring of the one stderr line naming the field)
MALFORMED = [
    ("not_toml", "this is [not toml\n", "not valid TOML"),
    ("missing_problem", edited(("[problem]\n", "[problems]\n")), "problem: missing [problem] table"),
    ("wrong_type", edited(("delta = 0.1 ", 'delta = "a" ')), "problem.delta"),
    ("wrong_shape", edited(("x0 = [-3.0, 2.9]", "x0 = [-3.0, 2.9, 0.0]")), "agent[id=1].x0"),
    ("x0_outside_D", edited(("x0 = [-3.0, 2.9]", "x0 = [-5.5, 2.9]")), "agent[id=1].x0"),
    ("x_des_outside_D", edited(("x_des = [2.0, 0.0]", "x_des = [2.0, 5.01]")), "agent[id=2].x_des"),
    ("sensing_range_eq6", edited(("sensing_range = 5.0", "sensing_range = 1.5")), "sensing_range"),
    ("no_neighbour", edited((AGENT3, "id = 3\nx0 = [4.9, -4.9]\n")), "agent[id=3].x0"),
    ("infeasible_desired", edited(("x_des = [0.1206, 1.1155]", "x_des = [-4.0, 1.1155]")), "agent[id=1].x_des"),
    ("Q_not_pd", edited(("Q = 0.5", "Q = [[1.0, 0.0], [0.0, -1.0]]")), "agent[id=1].Q"),
    ("R_not_symmetric", edited(("R = 0.5", "R = [[1.0, 0.5], [0.0, 1.0]]")), "agent[id=1].R"),
    ("unknown_model", edited(('model = { name = "paper_nonaffine" }', 'model = { name = "nosuch" }')),
     "agent[id=1].model"),
    ("unknown_disturbance", edited(('disturbance = { name = "paper_sinusoid" }', 'disturbance = { name = "gale" }')),
     "agent[id=1].disturbance.name"),
    ("duplicate_id", edited((AGENT3, "id = 1\nx0 = [-2.9, -4.0]\n")), "agent[id=1].id"),
    ("horizon_not_multiple", edited(("horizon = 2.0", "horizon = 2.05")), "problem.horizon"),
    ("unknown_agent_key", edited((AGENT1, AGENT1 + "colour = 1\n")), "agent[0].colour"),
    ("user_model_no_module", edited(('model = { name = "paper_nonaffine" }', 'model = { name = "nosuchmodule:f" }')),
     "agent[id=1].model"),
    ("input_box_lo_ge_hi", edited(("input_box = [[-2.125, 2.125], [-2.125, 2.125]]",
                                   "input_box = [[-2.125, 2.125], [2.125, 2.125]]")), "agent[id=1].input_box[1]"),
    ("unknown_problem_key", edited(("epsilon = 0.01", "epsilon = 0.01\nepsilom = 0.02")), "problem.epsilom"),
    ("missing_x_des", edited(("x_des = [2.0, 0.0]\n", "")), "agent[1].x_des"),
]


@pytest.mark.parametrize("text,field", [c[1:] for c in MALFORMED], ids=[c[0] for c in MALFORMED])
def test_cli_malformed(tmp_path, text, field):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    r = run_cli("design", str(p))
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("tubempc design: error: ")
    assert str(p) in lines[0]
    assert field in lines[0], lines[0]
    assert r.stdout == ""


def test_cli_missing_file(tmp_path):
    p = tmp_path / "nope.toml"
    r = run_cli("design", str(p))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and str(p) in lines[0] and "cannot read file" in lines[0]


def test_cli_user_model(tmp_path):
    (tmp_path / "mymodel.py").write_text(
        "def f(x, u, params):\n    return params.get('a', 1.0) * u\n")
    p = tmp_path / "user.toml"
    p.write_text(edited(('model = { name = "paper_nonaffine" }', 'model = { name = "mymodel:f", a = 2.0 }')))
    path = os.pathsep.join(filter(None, [str(tmp_path), os.environ.get("PYTHONPATH")]))
    r = run_cli("design", str(p), "--json", env={"PYTHONPATH": path})
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    for a in doc["agents"]:
        np.testing.assert_allclose(a["u_ss"], [0.0, 0.0], atol=1e-9)
        assert a["j_lower"]["computed"] == pytest.approx(2.0)  # df/du = a I
        assert a["lipschitz"]["computed"] == pytest.approx(0.0, abs=1e-9)
        assert a["terminal"]["eta"] > 0


# ------------------------------------------------------------------ parse / load directly

def _where(text: str) -> str:
    with pytest.raises(ScenarioError) as exc:
        parse(tomllib.loads(text))
    assert str(exc.value) == f"{exc.value.where}: {exc.value.what}"
    return exc.value.where


@pytest.mark.parametrize("cid", ["missing_problem", "wrong_type", "wrong_shape", "x_des_outside_D",
                                 "no_neighbour", "infeasible_desired", "Q_not_pd", "duplicate_id",
                                 "unknown_agent_key", "input_box_lo_ge_hi", "unknown_disturbance"])
def test_parse_where(cid):
    text, field = next(c[1:] for c in MALFORMED if c[0] == cid)
    where = _where(text)
    assert where == field.split(":")[0]


def test_parse_where_details():
    assert _where(edited(("sensing_range = 5.0", "sensing_range = 2.0"))) == "agent[id=1].sensing_range"
    assert _where(edited(("delta = 0.1 ", "delta = -0.1 "))) == "problem.delta"
    assert _where(edited(("x0 = [-3.0, 2.9]", 'x0 = [-3.0, "b"]'))) == "agent[id=1].x0[1]"
    assert _where(edited(('constants = "declared"', 'constants = "guessed"'))) == "problem.constants"
    assert _where(edited(("Q = 0.5", "Q = [[1.0, 0.0]]"))) == "agent[id=1].Q"
    with pytest.raises(ScenarioError) as exc:
        parse({"problem": {}})
    assert exc.value.where == "problem.workspace" and exc.value.what == "missing"


def test_sensing_range_exactly_max_radius_sum_is_rejected():
    """eq. (6) is strict: d_i = r_i + r_j is not enough."""
    assert _where(edited(("sensing_range = 5.0", "sensing_range = 2.0"))).endswith("sensing_range")
    scn = parse(tomllib.loads(edited(("sensing_range = 5.0", "sensing_range = 4.0"))))
    assert all(a.sensing_range == 4.0 for a in scn.agents)


def test_load_prefixes_path(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text(edited(("horizon = 2.0", "horizon = 2.05")))
    with pytest.raises(ScenarioError) as exc:
        load(p)
    assert exc.value.where == f"{p}: problem.horizon"
    assert "integer multiple" in exc.value.what


def test_load_missing_and_not_toml(tmp_path):
    with pytest.raises(ScenarioError) as exc:
        load(tmp_path / "nope.toml")
    assert exc.value.where == str(tmp_path / "nope.toml") and "cannot read file" in exc.value.what
    p = tmp_path / "x.toml"
    p.write_text("a = = 1\n")
    with pytest.raises(ScenarioError) as exc:
        load(p)
    assert exc.value.where == str(p) and exc.value.what.startswith("not valid TOML")


def test_load_paper():
    scn = load(PAPER)
    assert scn.name == "paper" and scn.path == str(PAPER)
    np.testing.assert_allclose(scn.workspace, [[-5, 5], [-5, 5]])


# ---------------------------------------------------------------- regressions found in review

ONE_D = """
[problem]
workspace = [[-5.0, 5.0]]
delta = 0.1
horizon = 1.0
duration = 1.0
epsilon = 0.01
[defaults]
radius = 0.5
sensing_range = 4.0
model = "single_integrator"
input_box = [[-1.0, 1.0]]
disturbance = { name = "zero" }
Q = 1.0
R = 1.0
[[agent]]
id = 1
x0 = [-1.0]
x_des = [0.5]
[[agent]]
id = 2
x0 = [1.0]
x_des = [1.5]
"""


def test_one_dimensional_scenario_designs():
    from tubempc.agents.tube import design
    d = design(parse(tomllib.loads(ONE_D), "1d.toml"))
    assert all(a.terminal.eta > 0 for a in d.agents.values())


@pytest.mark.parametrize("dist", ['{ name = "constant", value = [0.4, 0.0] }',
                                  '{ name = "uniform_ball", bound = 0.4, seed = 3 }'])
def test_declared_bound_below_other_disturbances_is_a_warning(dist):
    from tubempc.agents.tube import design
    text = edited(('disturbance = { name = "paper_sinusoid" }', f"disturbance = {dist}"))
    d = design(parse(tomllib.loads(text), "x.toml"))
    assert any("declared w_bound = 0.3 < computed" in w for w in d.agents[1].warnings)


@pytest.mark.parametrize("text,field", [
    (edited(("delta = 0.1 ", "delta = " + "9" * 400 + " ")), "problem.delta"),
    (edited(('disturbance = { name = "paper_sinusoid" }', 'disturbance = { name = "uniform_ball", bound = inf }')),
     "disturbance.bound"),
    (edited(('disturbance = { name = "paper_sinusoid" }',
             'disturbance = { name = "constant", value = [nan, 0.0] }')), "disturbance.value"),
])
def test_non_finite_numbers_are_rejected(text, field):
    with pytest.raises(ScenarioError) as exc:
        parse(tomllib.loads(text), "x.toml")
    assert field in exc.value.where
