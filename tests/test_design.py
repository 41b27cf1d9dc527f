"""Tests for agents.tube: the certified tube design of Section 4.2 / 4.3 on the paper's scenario.

Pins the declared constants of scenarios/paper.toml (k, z_tilde, E_bar, U_bar), the constants the
design computes over D x U (w_bound, L, J_lower), u_ss, neighbours, coupling limits, the terminal
ingredients (checked independently with agents.models), and the `tubempc design` CLI output.
"""
from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from tubempc.problem import models
from tubempc.problem.tube import DesignError, _care, _care_eig, care_residual, design
from tubempc.problem.scenario import load, parse

from harness.cli import CERTIFIED, PAPER, run_cli

TOL = 1e-3

X_DES = {1: [0.1206, 1.1155], 2: [2.0, 0.0], 3: [0.9, -2.8]}
U_SS = {1: [-0.0271, -0.0036], 2: [-0.500, -0.9217], 3: [-0.0570, -0.2017]}
E_BAR = {
    1: [[-4.8206, 4.5794], [-5.8155, 3.5845]],
    2: [[-6.7, 2.7], [-4.7, 4.7]],
    # The paper prints E_3's second interval as [-2.2, 2.2], a typo: D - x_3,des is [-2.2, 7.8].
    3: [[-5.6, 3.8], [-1.9, 7.5]],
}
NEIGHBOURS = {1: (2,), 2: (1, 3), 3: (2,)}




def _variant(path: Path, *edits: tuple[str, str]):
    """parse() of the text of `path` with each (old, new) replaced exactly once."""
    text = path.read_text()
    for old, new in edits:
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    return parse(tomllib.loads(text), str(path))


@pytest.fixture(scope="module")
def paper():
    return design(load(PAPER))


@pytest.fixture(scope="module")
def certified():
    return design(load(CERTIFIED))


@pytest.fixture(scope="module")
def f():
    return models.casadi_function(models.resolve("paper_nonaffine"), {}, 2, 2)


# ------------------------------------------------------------------ declared constants (paper.toml)

@pytest.mark.parametrize("i", [1, 2, 3])
def test_declared_tube(paper, i):
    a = paper.agents[i]
    assert a.used == {"w": 0.3, "L": 2.5, "J": 1.0}
    assert a.k == pytest.approx(3.75, abs=1e-12)  # eq. (16): 1 + (2.5 + 1/4) / 1
    assert a.z_tilde == pytest.approx(0.3, abs=1e-12)  # eq. (17): sqrt(1) 0.3 / sqrt(1 * 1)
    np.testing.assert_allclose(a.input_box, [[-2.125, 2.125]] * 2)
    np.testing.assert_allclose(a.input_box_tightened, [[-1.0, 1.0]] * 2, atol=1e-12)
    np.testing.assert_allclose(a.error_box_tightened, E_BAR[i], atol=TOL)
    np.testing.assert_allclose(a.error_box, np.array(E_BAR[i]) + [-0.3, 0.3], atol=TOL)


def test_error_box_agent3_is_workspace_minus_x_des(paper):
    np.testing.assert_allclose(paper.agents[3].error_box, [[-5.9, 4.1], [-2.2, 7.8]], atol=1e-12)


# ------------------------------------------------------------------ computed constants

@pytest.mark.parametrize("i", [1, 2, 3])
def test_computed_constants(paper, i):
    a = paper.agents[i]
    assert a.w_bound == {"declared": 0.3, "computed": pytest.approx(5 / 16, abs=1e-6)}
    assert a.lipschitz["declared"] == 2.5
    assert a.lipschitz["computed"] == pytest.approx(3.5357, abs=TOL)
    assert abs(a.attained["lipschitz"]["x"][0]) == pytest.approx(5.0, abs=1e-6)  # attained at x1 = +-5
    assert a.lipschitz["one_sided"] == pytest.approx(3.0355, abs=TOL)
    assert a.lipschitz["one_sided"] < a.lipschitz["computed"]
    assert a.j_lower == {"declared": 1.0, "computed": pytest.approx(1.0, abs=1e-6)}
    wc = a.with_computed
    assert wc["k"] == pytest.approx(4.786, abs=TOL)
    assert wc["z_tilde"] == pytest.approx(0.3125, abs=1e-6)
    np.testing.assert_allclose(wc["input_box_tightened"], [[-0.6295, 0.6295]] * 2, atol=TOL)
    assert wc["u_ss_in_input_box_tightened"] is (i != 2)


def test_paper_not_certified(paper):
    assert not paper.certified
    assert not any(a.certified for a in paper.agents.values())


@pytest.mark.parametrize("i", [1, 2, 3])
def test_paper_warnings_in_plain_words(paper, i):
    ws = paper.agents[i].warnings
    assert any("w_bound" in w and "0.3125" in w for w in ws), ws
    assert any("L = 2.5" in w and "3.5357" in w for w in ws), ws
    mentions_uss = any("u_ss" in w and "U_bar" in w for w in ws)
    assert mentions_uss is (i == 2), ws
    if i == 2:
        w = next(w for w in ws if "u_ss" in w)
        assert "does not contain" in w and "-0.9217" in w and "0.6295" in w


# ------------------------------------------------------------------ steady state, neighbours, coupling

@pytest.mark.parametrize("i", [1, 2, 3])
def test_u_ss(paper, f, i):
    a = paper.agents[i]
    np.testing.assert_allclose(a.u_ss, U_SS[i], atol=1e-4)
    np.testing.assert_allclose(np.asarray(f(X_DES[i], a.u_ss)).ravel(), 0.0, atol=1e-9)


def test_neighbours_and_coupling(paper):
    assert {i: a.neighbours for i, a in paper.agents.items()} == NEIGHBOURS
    pairs = {(c["i"], c["j"]) for c in paper.coupling}
    assert pairs == {(1, 2), (2, 1), (2, 3), (3, 2)}
    for c in paper.coupling:
        assert c["limit"] == pytest.approx(5 - 0.01 - 0.3 - 0.3, abs=1e-12)  # 4.39
    assert paper.warnings == []  # desired and initial distances are inside the limits


# ------------------------------------------------------------------ terminal ingredients

def _ellipse_boundary(P, eta, k=720):
    th = np.linspace(0, 2 * math.pi, k, endpoint=False)
    dirs = np.stack([np.cos(th), np.sin(th)], axis=1)
    return math.sqrt(eta) * dirs @ np.linalg.cholesky(np.linalg.inv(P)).T


@pytest.mark.parametrize("name", ["paper", "certified"])
@pytest.mark.parametrize("i", [1, 2, 3])
def test_terminal_admissible(request, name, i):
    a = request.getfixturevalue(name).agents[i]
    t = a.terminal
    P, K, eta = t.P, t.K, t.eta
    assert eta > 0 and t.decrease_verified
    np.testing.assert_allclose(P, P.T, atol=1e-12)
    assert np.linalg.eigvalsh(P).min() > 0
    E = _ellipse_boundary(P, eta)
    np.testing.assert_allclose(np.einsum("ij,jk,ik->i", E, P, E), eta, rtol=1e-9)
    Eb, Ub = a.error_box_tightened, a.input_box_tightened
    assert np.all(E >= Eb[:, 0] - 1e-9) and np.all(E <= Eb[:, 1] + 1e-9)
    U = a.u_ss - E @ K.T
    assert np.all(U >= Ub[:, 0] - 1e-9) and np.all(U <= Ub[:, 1] + 1e-9)
    if t.limited_by == "input box":  # eta is the largest admissible level: the input box is touched
        assert min((U - Ub[:, 0]).min(), (Ub[:, 1] - U).min()) < 1e-3


@pytest.mark.parametrize("name", ["paper", "certified"])
@pytest.mark.parametrize("i", [1, 2, 3])
def test_terminal_decrease(request, f, name, i):
    d = request.getfixturevalue(name)
    a, spec = d.agents[i], d.scenario.agent(i)
    P, K, eta = a.terminal.P, a.terminal.K, a.terminal.eta
    rng = np.random.default_rng(100 + i)
    r = np.sqrt(rng.random(4000))[:, None]
    ph = rng.random(4000) * 2 * math.pi
    S = math.sqrt(eta) * r * np.stack([np.cos(ph), np.sin(ph)], axis=1) @ np.linalg.cholesky(np.linalg.inv(P)).T
    S = np.vstack([S, _ellipse_boundary(P, eta)])
    assert np.all(np.einsum("ij,jk,ik->i", S, P, S) <= eta * (1 + 1e-9))
    u_loc = a.u_ss - S @ K.T
    fx = np.asarray(f.map(S.shape[0])((spec.x_des + S).T, u_loc.T)).T
    du = u_loc - a.u_ss
    phi = (2 * np.einsum("ij,jk,ik->i", S, P, fx) + np.einsum("ij,jk,ik->i", S, spec.Q, S)
           + np.einsum("ij,jk,ik->i", du, spec.R, du))
    assert phi.max() <= 1e-12, phi.max()


# ------------------------------------------------------------------ paper-certified.toml

def test_paper_certified(certified):
    assert certified.certified
    assert certified.warnings == []
    for i, a in certified.agents.items():
        assert a.certified and a.warnings == [], a.warnings
        assert a.used["w"] >= a.w_bound["computed"] and a.used["L"] >= a.lipschitz["computed"]
        Ub = a.input_box_tightened
        assert np.all(a.u_ss >= Ub[:, 0]) and np.all(a.u_ss <= Ub[:, 1])
        assert a.k == pytest.approx(4.786, abs=TOL) and a.z_tilde == pytest.approx(0.3125, abs=1e-6)


def test_one_sided_gives_smaller_k(certified):
    scn = _variant(CERTIFIED, ('constants = "computed"', 'constants = "one_sided"'))
    d = design(scn)
    for i, a in d.agents.items():
        assert a.used["L"] == pytest.approx(a.lipschitz["one_sided"])
        assert a.k < certified.agents[i].k
        assert a.k == pytest.approx(1 + 3.0355 + 0.25, abs=TOL)


def test_assumption3_failure_is_design_error():
    scn = _variant(PAPER, ('model = { name = "paper_nonaffine" }', 'model = { name = "damped_integrator", b = -1.0 }'))
    with pytest.raises(DesignError, match="Assumption 3") as exc:
        design(scn)
    assert "-1" in str(exc.value)


def test_declared_constants_missing_is_design_error():
    scn = _variant(PAPER, ("L = 2.5\n", ""))
    with pytest.raises(DesignError, match="L not declared"):
        design(scn)


# ------------------------------------------------------------------ CARE

def test_care_refinement_recovers_a_badly_scaled_system():
    """States scaled by 1e-3 .. 1e3 and weights over six decades: the Hamiltonian eigenvectors alone leave a
    relative residual of 6e-7 (measured), the Newton-Kleinman refinement brings it to round-off (8e-17)."""
    T = np.diag([1e-3, 1e-1, 1e3])
    A = T @ np.array([[1.4, -0.1, 0.7], [0.0, 1.6, 0.7], [0.0, 1.6, 1.3]]) @ np.linalg.inv(T)
    B = T @ np.array([[0.8, 1.4, 0.5], [0.1, 0.1, -2.4], [0.1, -0.4, -0.8]])
    Q, R = np.diag([1e-3, 1e-2, 1e3]), np.diag([1.0, 1e3, 10.0])
    raw = care_residual(A, B, Q, R, _care_eig(A, B, Q, R))
    P = _care(A, B, Q, R)
    assert raw > 1e-9
    assert care_residual(A, B, Q, R, P) < 1e-13
    np.testing.assert_allclose(P, P.T)
    assert np.linalg.eigvals(A - B @ np.linalg.solve(R, B.T @ P)).real.max() < 0  # the stabilising solution


def test_care_exact_for_a_single_integrator_with_extreme_weights():
    """A = 0, B = I, Q = q I, R = r I: P = sqrt(q r) I, here exactly I (scipy's balanced Schur solver: 4e-5 off)."""
    P = _care(np.zeros((2, 2)), np.eye(2), 1e-8 * np.eye(2), 1e8 * np.eye(2))
    np.testing.assert_allclose(P, np.eye(2), atol=1e-12)


# ------------------------------------------------------------------ CLI

AGENT_KEYS = {"id", "w_bound", "lipschitz", "j_lower", "k", "z_tilde", "error_box", "error_box_tightened",
              "input_box", "input_box_tightened", "u_ss", "terminal", "neighbours", "certified", "warnings"}


def test_cli_design_json():
    r = run_cli("design", "scenarios/paper.toml", "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["certified"] is False
    assert [a["id"] for a in doc["agents"]] == [1, 2, 3]
    for a in doc["agents"]:
        assert AGENT_KEYS <= set(a)
        assert set(a["w_bound"]) >= {"declared", "computed"}
        assert set(a["lipschitz"]) >= {"declared", "computed", "one_sided"}
        assert set(a["j_lower"]) >= {"declared", "computed"}
        assert set(a["terminal"]) >= {"P", "eta"}
        assert np.asarray(a["terminal"]["P"]).shape == (2, 2) and a["terminal"]["eta"] > 0
        for key in ("error_box", "error_box_tightened", "input_box", "input_box_tightened"):
            assert np.asarray(a[key]).shape == (2, 2)
        assert len(a["u_ss"]) == 2
        assert a["neighbours"] == list(NEIGHBOURS[a["id"]])
        assert a["certified"] is False and a["warnings"]
        assert a["k"] == pytest.approx(3.75) and a["z_tilde"] == pytest.approx(0.3)
        np.testing.assert_allclose(a["u_ss"], U_SS[a["id"]], atol=1e-4)
    assert {(c["i"], c["j"]) for c in doc["coupling"]} == {(1, 2), (2, 1), (2, 3), (3, 2)}
    for c in doc["coupling"]:
        assert set(c) == {"i", "j", "limit"} and c["limit"] == pytest.approx(4.39)


def test_cli_design_text_paper():
    r = run_cli("design", "scenarios/paper.toml")
    assert r.returncode == 0, r.stderr
    assert "NOT CERTIFIED" in r.stdout
    assert "w_bound" in r.stdout and "Lipschitz" in r.stdout and "does not contain u_ss" in r.stdout


def test_cli_design_text_certified():
    r = run_cli("design", "scenarios/paper-certified.toml")
    assert r.returncode == 0, r.stderr
    assert "CERTIFIED:" in r.stdout and "NOT CERTIFIED" not in r.stdout


def test_cli_assumption3_failure(tmp_path):
    p = tmp_path / "a3.toml"
    p.write_text(PAPER.read_text().replace('model = { name = "paper_nonaffine" }',
                                           'model = { name = "damped_integrator", b = -1.0 }'))
    r = run_cli("design", str(p))
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "Assumption 3" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_papers_terminal_weight_fails_the_decrease_condition():
    """The paper's P = 0.5 I: no level set of V satisfies dV/de f + F <= 0 (Section 4.3)."""
    text = PAPER.read_text().replace('P = "auto"', "P = 0.5")
    d = design(parse(tomllib.loads(text), "p05.toml"))
    for a in d.agents.values():
        assert a.terminal.eta == 0 and not a.certified
        assert any("decrease condition" in w for w in a.warnings)
