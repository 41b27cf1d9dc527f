"""The default solver (sqpmethod-auto): sqpmethod at once, the compiled library when the background
compiler is done, bit-identical either way; the cache shared safely by concurrent compilers."""
from __future__ import annotations

import logging
import os
import shutil
import subprocess
import sys
import time

import casadi as ca
import numpy as np
import pytest

from tubempc import sim
from tubempc.agents import codegen
from tubempc.problem import scenario
from tubempc.problem.tube import design

from harness.background import COMPILED_PAPER
from harness.cli import PAPER, ROOT, run_main


def _short(tmp_path, duration: float = 2.0):
    p = tmp_path / "short.toml"
    p.write_text(PAPER.read_text().replace("duration = 10.0", f"duration = {duration}"))
    return p


def _tiny(name: str = "tiny") -> ca.Function:
    x = ca.SX.sym("x", 3)
    return ca.Function(name, [x], [ca.vertcat(ca.sin(x[0]) * x[1], ca.exp(x[2]) - x[0] ** 3)])


class SwitchMidway:
    """An observer that puts the compiled libraries in place at tick `at`, as a background compiler
    finishing during the run would, and records which agents solved compiled at each tick."""

    def __init__(self, controllers, hidden: dict, at: int):
        self.controllers, self.hidden, self.at, self.compiled = controllers, hidden, at, []

    def plan(self, msg, solve) -> None:
        pass

    def tick(self, tick, t, x, outputs) -> None:
        self.compiled.append(sorted(i for i, c in self.controllers.items() if c.ocp.solver.compiled))
        if tick == self.at:
            for src, dst in self.hidden.items():
                shutil.move(src, dst)


@pytest.mark.background(COMPILED_PAPER)  # the libraries of _short() compiled into the cache: none here
def test_a_switch_midway_changes_no_bit(tmp_path, monkeypatch, background):
    """sqpmethod throughout, sqpmethod-c from the start, and sqpmethod-auto switching to the
    compiled libraries midway: the same trajectory and the same solves, to the last bit."""
    monkeypatch.setattr(codegen, "_LIBRARIES", {})  # this test's libraries only, whatever ran before in this process
    scn = scenario.load(_short(tmp_path))
    d = design(scn)
    outs = {}
    for solver in ("sqpmethod", "sqpmethod-c"):  # sqpmethod-c compiles (or finds) every library first
        outs[solver] = tmp_path / solver
        sim.run(scn, d, outs[solver], solver=solver)
    libs = {lib.path for lib in codegen._LIBRARIES.values()}
    assert libs and all(p.exists() for p in libs)
    side = tmp_path / "side"
    side.mkdir()
    hidden = {}
    for p in libs:  # as if never compiled: the auto run starts on sqpmethod
        shutil.move(p, side / p.name)
        hidden[side / p.name] = p
    codegen._LIBRARIES.clear()
    monkeypatch.setenv(codegen.BACKGROUND, "off")  # no compiler of its own: the libraries appear at tick 40
    from tubempc.agents.controller import in_process
    made = {}

    def controllers(scn_, d_, solver):
        made.update(in_process(scn_, d_, solver))
        return made
    monkeypatch.setattr(sim, "in_process", controllers)
    obs = SwitchMidway(made, hidden, at=40)
    outs["auto"] = tmp_path / "auto"
    sim.run(scn, d, outs["auto"], observer=obs, solver="sqpmethod-auto")
    assert obs.compiled[0] == [] and obs.compiled[-1] == sorted(made)  # it did switch, every agent
    traj = {k: (o / "trajectory.csv").read_bytes() for k, o in outs.items()}
    assert traj["sqpmethod"] == traj["sqpmethod-c"] == traj["auto"]
    import csv
    solves = {k: [(s["agent"], s["step"], s["status"], s["iterations"]) for s in csv.DictReader(open(o / "solves.csv"))]
              for k, o in outs.items()}
    assert solves["sqpmethod"] == solves["sqpmethod-c"] == solves["auto"]


def test_no_compiler_stays_on_sqpmethod_and_says_so_once(tmp_path, monkeypatch, caplog):
    monkeypatch.setenv("TUBEMPC_CACHE", str(tmp_path))
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    monkeypatch.setenv(codegen.BACKGROUND, "on")
    monkeypatch.setattr(codegen, "_LIBRARIES", {})  # this test's libraries only
    monkeypatch.setattr(codegen, "_SAID", set())
    fns = [_tiny("tiny_a"), _tiny("tiny_b")]
    with caplog.at_level(logging.WARNING, logger="tubempc.solver"):
        wrapped = [codegen.switching_function(fn, wait=False) for fn in fns]
        for w, fn in zip(wrapped, fns):
            for _ in range(3):
                assert np.array_equal(np.asarray(w(np.array([0.1, 0.2, 0.3]))), np.asarray(fn([0.1, 0.2, 0.3])))
            assert not w.compiled
    said = [r.getMessage() for r in caplog.records if r.name == "tubempc.solver"]
    assert said == ["solver: staying on the uncompiled sqpmethod: no C compiler "
                    f"('{tmp_path / 'no-such-cc'}' not found)"]
    assert list(tmp_path.iterdir()) == []  # nothing half-written
    with pytest.raises(RuntimeError, match="no C compiler"):
        codegen.library(tmp_path / "x.so", fns[0], False).wait()


def test_concurrent_compiles_make_one_library(tmp_path):
    """Three processes that want the same library: one compiler runs, each gets the whole file."""
    code = ("import sys, casadi as ca, numpy as np\n"
            "sys.path.insert(0, 'tests')\n"
            "from test_compile import _tiny\n"
            "from tubempc.agents import codegen\n"
            "fn = _tiny()\n"
            "w = codegen.switching_function(fn, wait=True)\n"
            "same = float(np.asarray(w(np.array([0.1, 0.2, 0.3])))[1, 0]) == float(fn([0.1, 0.2, 0.3])[1])\n"
            "print(w.compiled, codegen._LIBRARIES[codegen._fn_path(fn)].started, same)\n")
    env = {**os.environ, "TUBEMPC_CACHE": str(tmp_path), codegen.BACKGROUND: "on", "PYTHONPATH": str(ROOT)}
    procs = [subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(3)]
    res = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), [e for _, e in res]
    lines = [o.split() for o, _ in res]
    assert all(ln[0] == "True" and ln[2] == "True" for ln in lines), lines
    assert sum(ln[1] == "True" for ln in lines) == 1  # one of them compiled, the others waited for its file
    assert [p.name for p in tmp_path.iterdir()] == [codegen._fn_path(_tiny()).name]  # no lock, source or part left


def test_a_lock_whose_compiler_was_killed_is_taken_over_at_once(tmp_path):
    """A compiler holds its lock (an flock) for its life: while it lives, another process waits for its library;
    once it is killed with SIGKILL (no cleanup runs, the lock file stays), the waiter compiles it itself instead
    of waiting for ever (`tubempc build` did, on locks left by killed runs)."""
    lock = tmp_path / (codegen._fn_path(_tiny()).name + ".lock")
    holder = subprocess.Popen([sys.executable, "-c", "import fcntl, os, sys, time\n"
                               "fd = os.open(sys.argv[1], os.O_CREAT | os.O_WRONLY)\n"
                               "fcntl.flock(fd, fcntl.LOCK_EX)\nprint('locked', flush=True)\ntime.sleep(120)\n",
                               str(lock)], stdout=subprocess.PIPE, text=True)
    code = ("import sys\nsys.path.insert(0, 'tests')\nfrom test_compile import _tiny\n"
            "from tubempc.agents import codegen\n"
            "import numpy as np\nw = codegen.switching_function(_tiny(), wait=True)\n"
            "w(np.array([0.1, 0.2, 0.3]))\nprint(w.compiled, flush=True)\n")  # the first call waits
    env = {**os.environ, "TUBEMPC_CACHE": str(tmp_path), codegen.BACKGROUND: "on", "PYTHONPATH": str(ROOT)}
    try:
        assert holder.stdout.readline().strip() == "locked"
        waiter = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True)
        try:
            time.sleep(codegen.YOUNG_S + 2.0)
            assert waiter.poll() is None and codegen.held(lock)  # a live compiler's lock: it waits
            holder.kill()
            holder.wait()
            # its lock file stays (nothing ran to remove it); the waiter sees it stale and compiles
            out, err = waiter.communicate(timeout=120)
        finally:
            if waiter.poll() is None:
                waiter.kill()
                waiter.wait()
    finally:
        holder.kill()
        holder.wait()
    assert waiter.returncode == 0 and out.split() == ["True"], err
    assert not lock.exists() and codegen._fn_path(_tiny()).name in [p.name for p in tmp_path.iterdir()]


def test_build_compiles_what_the_agents_need(tmp_path, monkeypatch):
    """`tubempc build` leaves every library of the named agents in the cache: their OCPs then start compiled."""
    p = _short(tmp_path)
    code, out, err = run_main("build", p, "--id", "2")
    assert code == 0, err
    assert "agent 2" in out
    scn = scenario.load(p)
    from tubempc.agents.controller import in_process
    codegen._LIBRARIES.clear()
    ctrls = in_process(scn, design(scn), "sqpmethod-auto")
    assert ctrls[2].ocp.solver.compiled


def test_a_background_compiler_and_its_gcc_end_with_the_process_that_started_it(tmp_path):
    """A run leaves no compiler behind (`tubempc build` compiles ahead of a run instead)."""
    import psutil
    code = ("import os, sys, time\n"
            "from tubempc.problem.scenario import load\n"
            "from tubempc.problem.tube import design_agent_cached\n"
            "from tubempc.agents.controller import AgentController\n"
            "scn = load(sys.argv[1])\n"
            "d = design_agent_cached(scn, scn.agent(1), scn.graph[1])\n"
            "AgentController(scn, d, {j: d.z_tilde for j in d.neighbours}, 'sqpmethod-auto')\n"
            "print('started', flush=True)\n"
            "time.sleep(60)\n")
    env = {**os.environ, "TUBEMPC_CACHE": str(tmp_path), codegen.BACKGROUND: "on"}
    p = subprocess.Popen([sys.executable, "-c", code, str(PAPER)], stdout=subprocess.PIPE, text=True, cwd=ROOT,
                         env=env)
    try:
        assert p.stdout.readline().strip() == "started"
        deadline = time.monotonic() + 30
        kids = []
        while time.monotonic() < deadline and not any(k.name() in ("gcc", "cc1") for k in kids):
            kids = psutil.Process(p.pid).children(recursive=True)
            time.sleep(0.05)
        assert kids, "no background compiler started"
    finally:
        p.kill()
        p.wait()
    gone, alive = psutil.wait_procs(kids, timeout=10)
    assert not alive, alive
    time.sleep(codegen.YOUNG_S)  # a lock this young counts as held whatever its flock
    assert not any(codegen.held(lk) for lk in tmp_path.glob("*.lock"))  # nobody else waits on a dead compiler
    left = [f.name for f in tmp_path.iterdir() if f.suffix in (".err", ".c", ".o")]
    assert not left, left  # its stderr file and its units gone with it: a cache does not fill with them run by run


def test_the_generated_solver_is_cut_into_units_each_body_once():
    """codegen._units: casadi's runtime, one unit per NLP expression function, the rest; every function defined in
    exactly one unit (the others declare it), text for text; a file of another layout stays one unit."""
    x = ca.SX.sym("x", 2)
    nlp = {"x": x, "f": (x[0] - 1) ** 2 + ca.sin(x[1]) ** 2, "g": x[0] * x[1]}
    fn = ca.nlpsol("ocp_sqpmethod", "sqpmethod", nlp, {"qpsol": "qrqp", "calc_lam_p": False, "print_time": False})
    code = codegen._code(fn, True)
    units = codegen._units(code)
    names = [m.group(1) for m in codegen._EXPR.finditer(code)]
    assert len(units) == 2 + len(names) and len(names) >= 3  # main, runtime, nlp_fg, nlp_jac_fg, nlp_hess_l
    assert [opt for _, opt, _ in units] == [codegen.OPT[0], codegen.OPT[0]] + [codegen.OPT[1]] * len(names)
    assert units[1][2].startswith("rt-") and all(kept is None for _, _, kept in units[:1] + units[2:])
    texts = [text for text, _, _ in units]
    for a, sig, b in codegen._functions(code):  # each body (from its brace) in one unit, but casadi_sq (inlined)
        holders = sum(t.count(code[sig:b]) for t in texts)
        assert holders == 1 or code[a:sig].startswith("casadi_real casadi_sq("), code[a:sig]
    assert codegen._units(codegen._code(_tiny(), False)) == [(codegen._code(_tiny(), False), codegen.OPT[0], None)]


def test_a_realtime_run_on_a_cold_cache_says_its_solvers_are_still_compiling(tmp_path, short_paper):
    """On a cold cache a realtime run shares the machine with its background compilers (BENCHMARKS.md, "A cold
    cache": chain12 missed 928-1187 commands cold, 2-17 warm): each agent process says so once, in one line, with
    the remedy; a lockstep run, which loses nothing by it, says nothing."""
    from harness.cli import ENV, EXE
    env = {**ENV, "TUBEMPC_CACHE": str(tmp_path / "cache"), codegen.BACKGROUND: "on"}

    def run(*extra):
        r = subprocess.run(EXE + ["run", str(short_paper), "--out", str(tmp_path / "out"), "--rerun", "off", *extra],
                           cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
        return [ln for ln in r.stderr.splitlines() if "still compiling in the background" in ln]
    cold = run("--clock", "realtime")
    assert sorted(ln.split(":")[0] for ln in cold) == ["agent 1", "agent 2", "agent 3"], cold
    assert all("`tubempc build SCENARIO` compiles ahead of a run" in ln for ln in cold)
    assert run() == []  # lockstep
