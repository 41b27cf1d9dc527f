"""Generated scenarios: the generator, and the property of issue 10 -- the default configuration
never declares a problem infeasible (t=0) or falls back (later steps) where IPOPT, started from
the same guess, finds a feasible point.

Each scenario runs its t=0 problems and three more sampling steps (duration 0.3 s) in the
in-process loop; every solve the default configuration does not accept is solved again by a
separately built IPOPT (the scenario's `solver = "ipopt"`, no ladder) from the same guess and
multipliers, which must fail too.  The larger sweep is bench/bench_coldstart.py.
"""
from __future__ import annotations

import json
import os
import sys
import tomllib

import numpy as np
import pytest

from tubempc.agents import controller as C
from tubempc.agents.ocp import NominalOCP
from tubempc.plant.recorder import Recorder
from tubempc.plant.world import World
from tubempc.problem import models
from tubempc.generate import FAMILIES, GenerateError, generate, to_toml
from tubempc.problem.scenario import parse
from tubempc.sim import closed_loop

from harness.background import Job
from harness.cli import ENV, EXE, ROOT, reap, run_cli, start, wait_all
from harness.equal import assert_equals_sim

N_SCENARIOS = 60


def _case(seed: int) -> tuple[int, str | None, str]:
    """Every third scenario is the hard family of the issue: the paper's model on a 4-cycle."""
    if seed % 3 == 0:
        return 4, "paper_family", "cycle"
    return 2 + seed % 3, None, ("cycle" if seed % 2 else "random")


def test_paper_family_defaults_are_paper_nonaffine():
    f = models.casadi_function(models.resolve("paper_nonaffine"), {}, 2, 2)
    g = models.casadi_function(models.resolve("paper_family"), {}, 2, 2)
    rng = np.random.default_rng(0)
    for _ in range(50):
        x, u = rng.uniform(-5, 5, 2), rng.uniform(-3, 3, 2)
        assert np.array_equal(np.asarray(f(x, u)), np.asarray(g(x, u)))


def test_generator_is_deterministic_and_round_trips_through_toml():
    doc, scn, d = generate(11, 3)
    assert d.certified
    doc2, _, _ = generate(11, 3)
    assert doc == doc2
    again = parse(tomllib.loads(to_toml(doc)), "again")
    assert [a.model_params for a in again.agents] == [a.model_params for a in scn.agents]
    assert all(np.array_equal(a.x0, b.x0) for a, b in zip(again.agents, scn.agents))


@pytest.mark.parametrize("family", FAMILIES)
def test_generator_covers_every_family_on_a_cycle(family):
    _, scn, d = generate(1, 4, family, "cycle")
    assert {a.model for a in scn.agents} == {family} and d.certified
    assert all(len(nb) == 2 for nb in scn.graph.values())  # a 4-cycle: two neighbours each


def test_generate_cli_writes_a_certified_scenario(tmp_path):
    out = tmp_path / "g.toml"
    r = run_cli("generate", "--seed", "3", "--agents", "3", "--out", out)
    assert r.returncode == 0, r.stderr
    r = run_cli("design", out)
    assert r.returncode == 0 and "CERTIFIED" in r.stdout
    r = run_cli("generate", "--seed", "3", "--agents", "3", "--family", "nope", "--out", out)
    assert r.returncode == 2 and "unknown family" in r.stderr


def test_hetero4_is_the_generated_case_of_the_issue():
    text = (ROOT / "scenarios" / "hetero4.toml").read_text()
    doc, _, _ = generate(4, 4, "paper_family", "cycle", duration=10.0)
    assert tomllib.loads(text)["agent"] == tomllib.loads(to_toml(doc))["agent"]


def _failures_must_be_ipopt_failures(seed: int) -> list[str]:
    n, family, graph = _case(seed)
    try:
        _, scn, d = generate(seed, n, family, graph, duration=0.3)
    except GenerateError:
        return []
    ctrls = C.in_process(scn, d)
    failed = []  # (agent, step, the solve's inputs) of every solve the default configuration did not accept
    for i, c in ctrls.items():
        solve = c.ocp.solve

        def recorded(x_init, Y, active, w0, lam_x0=None, lam_g0=None, _i=i, _solve=solve, _c=c):
            sol = _solve(x_init, Y, active, w0, lam_x0, lam_g0)
            if not sol.accepted:
                failed.append((_i, _c._sol is None, (x_init, Y.copy(), active.copy(), w0.copy(), lam_x0, lam_g0)))
            return sol
        c.ocp.solve = recorded
    try:
        closed_loop(scn, d, ctrls, World(scn), Recorder(scn, d))
    except C.InfeasibleStart:
        pass
    wrong = []
    for i, at_start, inputs in failed:
        c = ctrls[i]
        a, dd = scn.agent(i), d.agents[i]
        ref = NominalOCP(c.ocp.f, n=a.n, m=a.m, N=scn.N, delta=scn.delta, x_des=a.x_des, u_ss=dd.u_ss, Q=a.Q,
                         R=a.R, P=dd.terminal.P, eta=dd.terminal.eta, x_box=c.ocp.x_box, u_box=dd.input_box_tightened,
                         limits=c.ocp.limits, cost=scn.cost, solver="ipopt", ladder=False)
        if ref.solve(*inputs).accepted:
            wrong.append(f"seed {seed} ({n} agents, {family or 'drawn'}, {graph}): agent {i} "
                         f"{'declared the t=0 problem infeasible' if at_start else 'fell back'} "
                         f"where IPOPT from the same guess succeeds")
    return wrong


# a worker process: it claims the next seed nobody has claimed (a file created exclusively) and writes its result
# beside it, until every seed is claimed
WORKER = """
import json, os, sys
from pathlib import Path
from test_generated import N_SCENARIOS, _failures_must_be_ipopt_failures
d = Path(sys.argv[1])
for seed in range(N_SCENARIOS):
    try:
        os.close(os.open(d / f"{seed}.claimed", os.O_CREAT | os.O_EXCL | os.O_WRONLY))
    except FileExistsError:
        continue
    (d / f"{seed}.part").write_text(json.dumps(_failures_must_be_ipopt_failures(seed)))
    (d / f"{seed}.part").replace(d / f"{seed}.json")
"""

# The scenarios are independent: one worker process per core (at most 4) checks them, each seed once (the workers
# share nothing but the environment and the disk cache). They start at collection, on the CPU time the other tests
# leave idle (harness/background.py): the test below waits for what is left.
IPOPT_PROPERTY = Job(
    "ipopt-property", lambda d: [[sys.executable, "-c", WORKER, str(d)]] * max(1, min(4, len(os.sched_getaffinity(0)))),
    env={"PYTHONPATH": os.pathsep.join([str(ROOT / "tests"), ENV["PYTHONPATH"]])})


@pytest.mark.background(IPOPT_PROPERTY)
def test_default_configuration_never_fails_where_ipopt_succeeds(background):
    """Every seed's result, read back in order."""
    wrong = []
    for seed in range(N_SCENARIOS):
        wrong += json.loads((background / f"{seed}.json").read_text())
    assert not wrong, "\n".join(wrong)


def test_ladder_rescue_is_recorded_and_run_equals_sim(tmp_path):
    """Seed 34: sqpmethod does not converge for agent 2 at step 3, IPOPT does; the multi-process lockstep
    run takes the same rungs and the same trajectory, bit for bit. (Seed 9, agent 1 at t = 0, needed the
    rescue until the Hessian was convexified by eigen-clip instead of regularize.)"""
    doc, _, _ = generate(34, 4, "paper_family", "cycle", duration=0.5)
    p = tmp_path / "s34.toml"
    p.write_text(to_toml(doc))
    procs = [start([*EXE, mode, p, "--out", tmp_path / mode, "--rerun", "off"], tmp_path / f"{mode}.stderr")
             for mode in ("sim", "run")]  # side by side
    try:
        wait_all(procs)
    finally:
        reap(procs)
    assert_equals_sim(tmp_path / "run", tmp_path / "sim")
    import csv
    rows = {m: list(csv.DictReader(open(tmp_path / m / "solves.csv"))) for m in ("sim", "run")}
    first = [r for r in rows["sim"] if r["agent"] == "2" and r["step"] == "3"][0]
    assert first["solver"] == "ipopt-rescue" and first["attempts"] == "2" and first["fallback"] == "0"
    assert len(first["attempt_times_s"].split(";")) == 2
    strip = [{k: v for k, v in r.items() if "time" not in k} for r in rows["sim"]]
    assert strip == [{k: v for k, v in r.items() if "time" not in k} for r in rows["run"]]


def test_disk_cache_keeps_the_newest_entries_under_its_limit(tmp_path, monkeypatch):
    import os
    import time
    from tubempc.problem import cache
    monkeypatch.setenv("TUBEMPC_CACHE", str(tmp_path))
    monkeypatch.setenv("TUBEMPC_CACHE_MB", "1")
    t0 = time.time() - 100
    for i in range(30):
        cache.store(f"e{i}", b"x" * 100_000)
        os.utime(tmp_path / f"e{i}", (t0 + i, t0 + i))  # strictly increasing, all older than a new write
    names = set(os.listdir(tmp_path))
    assert sum((tmp_path / n).stat().st_size for n in names) <= 1_000_000
    assert "e29" in names and "e0" not in names and cache.load("e29") == b"x" * 100_000
