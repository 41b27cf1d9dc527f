"""Tests for tubempc.scenario: every malformed scenario is one line on stderr naming the field, exit 2.

Each malformed file is scenarios/paper.toml with a small text edit, run through `tubempc design FILE`
and `tubempc sim FILE` in this process (and the ones that used to hang or crash also as real
processes); a few cases also go through `parse` / `load` directly to pin `ScenarioError.where`.
"""
from __future__ import annotations

import json
import os
import subprocess
import tomllib
from pathlib import Path

import numpy as np
import pytest

from tubempc.problem.checks import MAX_FEEDBACK_RATE, MAX_N, MAX_SUBSTEPS, MAX_TICKS, unknown_key
from tubempc.problem.dynamics import agent_dynamics
from tubempc.problem.scenario import ScenarioError, load, neighbours, parse

from harness.cli import ENV, EXE, PAPER, ROOT, reap, run_cli, run_main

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


# (id, text of the scenario file, substring of the one stderr line naming the field); every case is
# scenarios/paper.toml with a small edit. The models of USER_MODELS are importable as `malformed_models`.
MODEL = 'model = { name = "paper_nonaffine" }'
DIST = 'disturbance = { name = "paper_sinusoid" }'
WS = "workspace = [[-5.0, 5.0], [-5.0, 5.0]]"
BOX = "input_box = [[-2.125, 2.125], [-2.125, 2.125]]"


def model(spec: str) -> str:
    return edited((MODEL, f"model = {spec}"))


def dist(spec: str) -> str:
    return edited((DIST, f"disturbance = {spec}"))


def more_agents(count: int, text: str = PAPER_TEXT) -> str:
    """`text` with agents 4 .. 3 + count appended."""
    return text + "".join(f"\n[[agent]]\nid = {i}\nx0 = [0.0, 0.0]\nx_des = [0.0, 0.0]\n" for i in range(4, 4 + count))


USER_MODELS = '''
import casadi as ca


def recip(x, u, params):
    return 1 / x + u


def root(x, u, params):
    return ca.sqrt(x) + u


def expo(x, u, params):
    return ca.exp(x) + u


def declared(x, u, params):
    return params["alpha"] * u


declared.params = {"alpha": 1.0}


def bad_declaration(x, u, params):
    return u


bad_declaration.params = 3
'''

MALFORMED = [
    # syntax and structure
    ("not_toml", "this is [not toml\n", "not valid TOML"),
    ("missing_problem", edited(("[problem]\n", "[problems]\n")), "problem: missing [problem] table"),
    ("missing_x_des", edited(("x_des = [2.0, 0.0]\n", "")), "agent[1].x_des"),
    ("one_agent", PAPER_TEXT.split("\n[[agent]]\nid = 2")[0], "agent: a multi-agent scenario needs at least two agents"),
    # unknown keys and tables, with "did you mean" for near misses
    ("top_key_typo", edited(('name = "paper"', 'nmae = "paper"')), "nmae: unknown key; did you mean 'name'?"),
    ("top_unknown_table", PAPER_TEXT + "\n[plant]\nrate = 3\n", "plant: unknown key (known: agent, defaults"),
    ("agent_table_typo", PAPER_TEXT + "\n[[agents]]\nid = 4\n", "agents: unknown key; did you mean 'agent'?"),
    ("problem_key_typo", edited(("horizon = 2.0", "horizn = 2.0")), "problem.horizn: unknown key; did you mean 'horizon'?"),
    ("unknown_problem_key", edited(("epsilon = 0.01", "epsilon = 0.01\nepsilom = 0.02")),
     "problem.epsilom: unknown key; did you mean 'epsilon'?"),
    ("problem_key_far", edited(("epsilon = 0.01", "epsilon = 0.01\ncolour = 1")), "problem.colour: unknown key (known:"),
    ("defaults_key_typo", edited(("sensing_range = 5.0", "sensing_rnage = 5.0")),
     "defaults.sensing_rnage: unknown key; did you mean 'sensing_range'?"),
    ("defaults_id", edited(("radius = 1.0", "radius = 1.0\nid = 7")), "defaults.id"),
    ("agent_key_typo", edited(("x_des = [2.0, 0.0]", "x_dse = [2.0, 0.0]")),
     "agent[1].x_dse: unknown key; did you mean 'x_des'?"),
    ("unknown_agent_key", edited((AGENT1, AGENT1 + "colour = 1\n")), "agent[0].colour"),
    ("model_param_typo", model('{ name = "single_integrator", gian = 2.0 }'),
     "agent[id=1].model.gian: unknown parameter of model 'single_integrator'; did you mean 'gain'?"),
    ("model_param_paper", model('{ name = "paper_nonaffine", gain = 2.0 }'), "agent[id=1].model.gain: unknown parameter"),
    ("model_param_damped", model('{ name = "damped_integrator", bb = 2.0 }'),
     "agent[id=1].model.bb: unknown parameter of model 'damped_integrator'; did you mean 'b'?"),
    ("user_model_param_typo", model('{ name = "malformed_models:declared", alpa = 2.0 }'),
     "agent[id=1].model.alpa: unknown parameter of model 'malformed_models:declared'; did you mean 'alpha'?"),
    ("user_model_bad_declaration", model('{ name = "malformed_models:bad_declaration" }'),
     "agent[id=1].model: the model's 'params'"),
    ("paper_sinusoid_ignores", dist('{ name = "paper_sinusoid", amplitude = [1.0, 1.0] }'),
     "agent[id=1].disturbance.amplitude: 'paper_sinusoid' ignores this parameter"),
    ("constant_ignores_bound", dist('{ name = "constant", value = [0.1, 0.1], bound = 0.2 }'),
     "agent[id=1].disturbance.bound: 'constant' ignores"),
    ("zero_ignores_seed", dist('{ name = "zero", seed = 3 }'), "agent[id=1].disturbance.seed: 'zero' ignores"),
    ("ball_ignores_value", dist('{ name = "uniform_ball", bound = 0.3, value = [0.1, 0.1] }'),
     "agent[id=1].disturbance.value: 'uniform_ball' ignores"),
    ("sinusoid_ignores_seed", dist('{ name = "sinusoid", amplitude = [0.1, 0.1], frequency = [1.0, 2.0], seed = 1 }'),
     "agent[id=1].disturbance.seed: 'sinusoid' ignores"),
    ("disturbance_param_typo",
     dist('{ name = "sinusoid", amplitude = [0.1, 0.1], frequency = [1.0, 2.0], phse = [0.0, 0.0] }'),
     "agent[id=1].disturbance.phse: unknown parameter; did you mean 'phase'?"),
    ("disturbance_param_far", dist('{ name = "uniform_ball", bound = 0.3, colour = 1 }'),
     "agent[id=1].disturbance.colour: unknown parameter"),
    ("unknown_model", model('{ name = "nosuch" }'), "agent[id=1].model"),
    ("user_model_no_module", model('{ name = "nosuchmodule:f" }'), "agent[id=1].model"),
    ("unknown_disturbance", dist('{ name = "gale" }'), "agent[id=1].disturbance.name"),
    ("disturbance_missing_param", dist('{ name = "uniform_ball" }'), "agent[id=1].disturbance.bound: missing"),
    # types
    ("name_int", edited(('name = "paper"', "name = 123")), "name: expected a string, got 123"),
    ("name_bool", edited(('name = "paper"', "name = true")), "name: expected a string"),
    ("name_float", edited(('name = "paper"', "name = 1.5")), "name: expected a string"),
    ("wrong_type", edited(("delta = 0.1 ", 'delta = "a" ')), "problem.delta"),
    ("epsilon_string", edited(("epsilon = 0.01", 'epsilon = "0.01"')), "problem.epsilon"),
    ("feedback_rate_float", edited(("feedback_rate = 10 ", "feedback_rate = 10.5 ")), "problem.feedback_rate"),
    ("feedback_rate_bool", edited(("feedback_rate = 10 ", "feedback_rate = true ")), "problem.feedback_rate"),
    ("world_substeps_zero", edited(("world_substeps = 4 ", "world_substeps = 0 ")), "problem.world_substeps"),
    ("world_substeps_string", edited(("world_substeps = 4 ", 'world_substeps = "4" ')), "problem.world_substeps"),
    ("constants_unknown", edited(('constants = "declared"', 'constants = "guessed"')), "problem.constants"),
    ("cost_unknown", edited(('cost = "tracking"', 'cost = "quadratic"')), "problem.cost"),
    ("solver_unknown", edited(("[defaults]\n", 'solver = "osqp"\n\n[defaults]\n')), "problem.solver"),
    ("agent_timeout_negative", edited(("[defaults]\n", "agent_timeout = -1.0\n\n[defaults]\n")), "problem.agent_timeout"),
    ("horizon_negative", edited(("horizon = 2.0", "horizon = -2.0")), "problem.horizon"),
    ("horizon_not_multiple", edited(("horizon = 2.0", "horizon = 2.05")), "problem.horizon"),
    ("duration_not_multiple", edited(("duration = 10.0", "duration = 10.05")), "problem.duration"),
    ("wrong_shape", edited(("x0 = [-3.0, 2.9]", "x0 = [-3.0, 2.9, 0.0]")), "agent[id=1].x0"),
    ("x0_string_entry", edited(("x0 = [-3.0, 2.9]", 'x0 = [-3.0, "b"]')), "agent[id=1].x0[1]"),
    ("id_zero", edited((AGENT1, "id = 0\nx0 = [-3.0, 2.9]\n")), "agent[0].id"),
    ("id_string", edited((AGENT1, 'id = "1"\nx0 = [-3.0, 2.9]\n')), "agent[0].id"),
    ("radius_string", edited(("radius = 1.0", 'radius = "1"')), "agent[id=1].radius"),
    ("input_box_not_pairs", edited((BOX, "input_box = [[-2.125], [-2.125, 2.125]]")), "agent[id=1].input_box[0]"),
    ("input_box_lo_ge_hi", edited((BOX, "input_box = [[-2.125, 2.125], [2.125, 2.125]]")), "agent[id=1].input_box[1]"),
    ("Q_wrong_shape", edited(("Q = 0.5", "Q = [[1.0, 0.0]]")), "agent[id=1].Q"),
    ("Q_not_pd", edited(("Q = 0.5", "Q = [[1.0, 0.0], [0.0, -1.0]]")), "agent[id=1].Q"),
    ("R_not_symmetric", edited(("R = 0.5", "R = [[1.0, 0.5], [0.0, 1.0]]")), "agent[id=1].R"),
    ("P_unknown_word", edited(('P = "auto"', 'P = "manual"')), "agent[id=1].P"),
    ("model_int", edited((MODEL, "model = 3")), "agent[id=1].model"),
    ("disturbance_string", edited((DIST, 'disturbance = "zero"')), "agent[id=1].disturbance"),
    ("model_param_string", model('{ name = "single_integrator", gain = "fast" }'), "agent[id=1].model.gain"),
    ("model_param_nan", model('{ name = "single_integrator", gain = nan }'), "agent[id=1].model.gain"),
    ("seed_negative", dist('{ name = "uniform_ball", bound = 0.3, seed = -1 }'), "agent[id=1].disturbance.seed"),
    ("seed_float", dist('{ name = "uniform_ball", bound = 0.3, seed = 1.5 }'), "agent[id=1].disturbance.seed"),
    ("duplicate_id", edited((AGENT3, "id = 1\nx0 = [-2.9, -4.0]\n")), "agent[id=1].id"),
    # geometry (eq. 6, Section 3.2, Definition 6)
    ("x0_outside_D", edited(("x0 = [-3.0, 2.9]", "x0 = [-5.5, 2.9]")), "agent[id=1].x0"),
    ("x_des_outside_D", edited(("x_des = [2.0, 0.0]", "x_des = [2.0, 5.01]")), "agent[id=2].x_des"),
    ("sensing_range_eq6", edited(("sensing_range = 5.0", "sensing_range = 1.5")), "sensing_range"),
    ("no_neighbour", edited((AGENT3, "id = 3\nx0 = [4.9, -4.9]\n")), "agent[id=3].x0"),
    ("infeasible_desired", edited(("x_des = [0.1206, 1.1155]", "x_des = [-4.0, 1.1155]")), "agent[id=1].x_des"),
    # epsilon against d_i: eq. (7) and the tightened limit of (19)
    ("epsilon_above_d", edited(("epsilon = 0.01", "epsilon = 6.0")), "problem.epsilon: epsilon = 6.0 must be below"),
    ("epsilon_equals_d", edited(("epsilon = 0.01", "epsilon = 5.0")), "problem.epsilon"),
    ("tightened_limit_not_positive", edited(("epsilon = 0.01", "epsilon = 4.5")), "= -0.1 is not positive (problem.epsilon"),
    # bounds: sizes and work (these used to hang or raise MemoryError)
    ("duration_1e12", edited(("duration = 10.0", "duration = 1e12")), "problem.duration: |1e+12| exceeds the bound 1e+06"),
    ("delta_1e-300", edited(("delta = 0.1 ", "delta = 1e-300 ")), "problem.horizon: N = horizon / delta"),
    ("horizon_1e12", edited(("horizon = 2.0", "horizon = 1e12")), "problem.horizon: |1e+12| exceeds"),
    ("horizon_N_501", edited(("horizon = 2.0", "horizon = 50.1")), "problem.horizon: N = horizon / delta = 50.1 / 0.1"),
    ("feedback_rate_1e9", edited(("feedback_rate = 10 ", "feedback_rate = 1000000000 ")),
     "problem.feedback_rate: 1000000000 exceeds the bound 1000"),
    ("world_substeps_1e8", edited(("world_substeps = 4 ", "world_substeps = 100000000 ")),
     "problem.world_substeps: 100000000 exceeds the bound 100"),
    ("steps_over_cap", edited(("duration = 10.0", "duration = 200000.0")), "problem.duration: steps = duration / delta"),
    ("ticks_over_cap", edited(("duration = 10.0", "duration = 10010.0")), "problem.duration: ticks = steps x feedback_rate"),
    ("world_work_over_cap", edited(("duration = 10.0", "duration = 5000.0"), ("world_substeps = 4 ", "world_substeps = 100 ")),
     "problem.world_substeps: world work = ticks x world_substeps x agents"),
    ("record_over_cap",
     more_agents(3, edited(("duration = 10.0", "duration = 100000.0"), ("feedback_rate = 10 ", "feedback_rate = 1 "))),
     "problem.duration: recorded numbers"),
    ("agents_1001", more_agents(998), "agent: the number of [[agent]] tables = 1001 exceeds the bound 1000"),
    ("state_dimension_7", edited((WS, "workspace = " + str([[-5.0, 5.0]] * 7))),
     "problem.workspace: 7 dimensions exceed the bound 6"),
    ("input_dimension_7", edited((BOX, "input_box = " + str([[-2.125, 2.125]] * 7))), "agent[id=1].input_box: 7 dimensions"),
    # bounds: magnitudes
    ("workspace_1e308", edited((WS, "workspace = [[-1e308, 1e308], [-1e308, 1e308]]")),
     "problem.workspace[0][0]: |-1e+308| exceeds"),
    ("workspace_1e7", edited((WS, "workspace = [[-1e7, 1e7], [-5.0, 5.0]]")), "problem.workspace[0][0]"),
    ("x0_1e7", edited(("x0 = [-3.0, 2.9]", "x0 = [-1e7, 2.9]")), "agent[id=1].x0[0]: |-1e+07| exceeds"),
    ("x_des_1e300", edited(("x_des = [2.0, 0.0]", "x_des = [2.0, 1e300]")), "agent[id=2].x_des[1]"),
    ("input_box_1e300", edited((BOX, "input_box = [[-1e300, 1e300], [-2.125, 2.125]]")), "agent[id=1].input_box[0][0]"),
    ("bound_1e300", dist('{ name = "uniform_ball", bound = 1e300 }'), "agent[id=1].disturbance.bound: |1e+300| exceeds"),
    ("constant_1e300", dist('{ name = "constant", value = [1e300, 0.0] }'), "agent[id=1].disturbance.value[0]"),
    ("amplitude_1e7", dist('{ name = "sinusoid", amplitude = [1e7, 0.1], frequency = [1.0, 2.0] }'),
     "agent[id=1].disturbance.amplitude[0]"),
    ("frequency_1e300", dist('{ name = "sinusoid", amplitude = [0.1, 0.1], frequency = [1e300, 2.0] }'),
     "agent[id=1].disturbance.frequency[0]"),
    ("Q_1e7", edited(("Q = 0.5", "Q = 1e7")), "agent[id=1].Q: |1e+07| exceeds"),
    ("R_entry_1e300", edited(("R = 0.5", "R = [[1e300, 0.0], [0.0, 1.0]]")), "agent[id=1].R[0][0]"),
    ("P_entry_1e7", edited(('P = "auto"', "P = [[1e7, 0.0], [0.0, 1.0]]")), "agent[id=1].P[0][0]"),
    ("radius_1e7", edited(("radius = 1.0", "radius = 1e7")), "agent[id=1].radius"),
    ("sensing_range_1e300", edited(("sensing_range = 5.0", "sensing_range = 1e300")), "agent[id=1].sensing_range"),
    ("rho_1e7", edited(("rho = 1.0", "rho = 1e7")), "agent[id=1].rho"),
    ("k_under_1e300", edited(("k_under = 1.0", "k_under = 1e300")), "agent[id=1].k_under"),
    ("L_1e7", edited(("L = 2.5\n", "L = 1e7\n")), "agent[id=1].L"),
    ("w_bound_1e300", edited(("w_bound = 0.3\n", "w_bound = 1e300\n")), "agent[id=1].w_bound"),
    ("epsilon_1e300", edited(("epsilon = 0.01", "epsilon = 1e300")), "problem.epsilon"),
    ("agent_timeout_1e7", edited(("[defaults]\n", "agent_timeout = 1e7\n\n[defaults]\n")), "problem.agent_timeout"),
    ("model_gain_1e300", model('{ name = "single_integrator", gain = 1e300 }'), "agent[id=1].model.gain"),
    # the design's numerics: a model that is NaN or infinite somewhere in D x U
    ("model_nan_workspace", edited((WS, "workspace = [[-1000.0, 1000.0], [-1000.0, 1000.0]]")),
     "agent[id=1].model): f(x, u) is not finite"),
    ("model_reciprocal", model('{ name = "malformed_models:recip" }'), "agent[id=1].model): f(x, u) is not finite"),
    ("model_sqrt", model('{ name = "malformed_models:root" }'), "agent[id=1].model): f(x, u) is not finite"),
    ("model_exp_overflow", edited((MODEL, 'model = { name = "malformed_models:expo" }'),
                                  (WS, "workspace = [[-1000.0, 1000.0], [-5.0, 5.0]]")),
     "agent[id=1].model): f(x, u) is not finite"),
    ("assumption3_fails", model('{ name = "damped_integrator", b = -1.0 }'),
     "Assumption 3 fails: lambda_min(sym df/du) = -1"),
    ("declared_L_missing", edited(("L = 2.5\n", "")), "agent[id=1].L"),
]


CASES = {c[0]: c[1:] for c in MALFORMED}
assert len(CASES) == len(MALFORMED) >= 74


@pytest.fixture(scope="module")
def user_models(tmp_path_factory) -> Path:
    """A folder holding malformed_models.py, for the cases that name a user's model."""
    d = tmp_path_factory.mktemp("models")
    (d / "malformed_models.py").write_text(USER_MODELS)
    return d


def _commands(path: Path, out: Path) -> list[tuple[str, ...]]:
    return [("design", str(path)), ("sim", str(path), "--rerun", "off", "--out", str(out))]


def _check_one_line(cmd: str, code: int, stdout: str, stderr: str, path: Path, field: str) -> None:
    assert code == 2, (cmd, stdout, stderr)
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith(f"tubempc {cmd}: error: {path}: "), lines[0]
    assert field in lines[0], lines[0]
    assert stdout == ""


@pytest.mark.timeout(60)
@pytest.mark.parametrize("text,field", [c[1:] for c in MALFORMED], ids=[c[0] for c in MALFORMED])
def test_cli_malformed(tmp_path, user_models, monkeypatch, text, field):
    """`design` and `sim` (in this process): exit 2 and one stderr line naming the field."""
    monkeypatch.syspath_prepend(str(user_models))
    p = tmp_path / "bad.toml"
    p.write_text(text)
    for cmd in _commands(p, tmp_path / "out"):
        _check_one_line(cmd[0], *run_main(*cmd), p, field)


# the cases that used to hang, raise MemoryError or print a traceback, as real processes
SUBPROCESS = ["duration_1e12", "delta_1e-300", "horizon_1e12", "feedback_rate_1e9", "world_substeps_1e8",
              "workspace_1e308", "bound_1e300", "model_reciprocal"]


@pytest.mark.parametrize("cid", SUBPROCESS)
def test_cli_malformed_subprocess(tmp_path, user_models, cid):
    text, field = CASES[cid]
    p = tmp_path / "bad.toml"
    p.write_text(text)
    env = {**ENV, "PYTHONPATH": os.pathsep.join([str(user_models), str(ROOT)])}
    procs = [subprocess.Popen([*EXE, *cmd], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for cmd in _commands(p, tmp_path / "out")]
    try:
        for cmd, proc in zip(_commands(p, tmp_path / "out"), procs):
            stdout, stderr = proc.communicate(timeout=60)
            _check_one_line(cmd[0], proc.returncode, stdout, stderr, p, field)
    finally:
        reap(procs)


def test_did_you_mean_only_for_near_misses():
    assert unknown_key("gian", {"gain"}) == "unknown key; did you mean 'gain'?"
    assert unknown_key("colour", {"gain", "a"}) == "unknown key (known: a, gain)"


def test_caps_are_inclusive():
    """The largest allowed figures parse: N = 500, feedback_rate = 1000, world_substeps = 100."""
    scn = parse(tomllib.loads(edited(("horizon = 2.0", "horizon = 50.0"), ("feedback_rate = 10 ", "feedback_rate = 1000 "),
                                     ("world_substeps = 4 ", "world_substeps = 100 "))))
    assert (scn.N, scn.feedback_rate, scn.world_substeps) == (MAX_N, MAX_FEEDBACK_RATE, MAX_SUBSTEPS)
    scn = parse(tomllib.loads(edited(("duration = 10.0", "duration = 10000.0"))))
    assert scn.steps * scn.feedback_rate == MAX_TICKS


def test_declared_defaults_reach_the_model():
    """A declared parameter left out takes its default: single_integrator's gain = 1 gives df/du = I."""
    scn = parse(tomllib.loads(model('"single_integrator"')))
    a = scn.agent(1)
    assert a.model_params == {}
    f = agent_dynamics(a)
    np.testing.assert_allclose(np.asarray(f([0.0, 0.0], [0.5, -0.25])).ravel(), [0.5, -0.25])


def test_user_model_without_declaration_accepts_any_parameter(user_models, monkeypatch):
    monkeypatch.syspath_prepend(str(user_models))
    scn = parse(tomllib.loads(model('{ name = "malformed_models:recip", anything = "goes", k = 3 }')))
    assert scn.agent(1).model_params == {"anything": "goes", "k": 3}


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
    from tubempc.problem.tube import design
    d = design(parse(tomllib.loads(ONE_D), "1d.toml"))
    assert all(a.terminal.eta > 0 for a in d.agents.values())


@pytest.mark.parametrize("dist", ['{ name = "constant", value = [0.4, 0.0] }',
                                  '{ name = "uniform_ball", bound = 0.4, seed = 3 }'])
def test_declared_bound_below_other_disturbances_is_a_warning(dist):
    from tubempc.problem.tube import design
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
