"""The Python API (tubempc/api.py): the CLI's twin, with the CLI's checks, messages and files."""
from __future__ import annotations

import inspect
import subprocess
import sys
import tomllib

import numpy as np
import pytest

import tubempc
import tubempc.api
from harness.cli import ENV, EXE, PAPER, ROOT, reap, run_main, start, stderr_of

SHORT = tomllib.loads(PAPER.read_text().replace("duration = 10.0", "duration = 1.0"))


def test_import_tubempc_is_cheap():
    """Every agent process imports the package: the API's NumPy, CasADi and matplotlib load on first use only."""
    code = ("import sys, tubempc\n"
            "heavy = [m for m in ('numpy', 'casadi', 'matplotlib', 'zenoh', 'tubempc.api') if m in sys.modules]\n"
            "assert not heavy, heavy\n"
            "assert tubempc.simulate.__module__ == 'tubempc.api' and 'casadi' in sys.modules\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=ENV, timeout=60)
    assert r.returncode == 0, r.stderr


def test_everything_in_all_is_documented_and_typed():
    assert sorted(tubempc.__all__) == sorted(tubempc.api.__all__) and set(tubempc.__all__) <= set(dir(tubempc))
    undocumented, untyped = [], []
    for name in tubempc.__all__:
        obj = getattr(tubempc, name)
        doc = (inspect.getdoc(obj) or "").strip()
        if not doc or doc.startswith(f"{name}("):  # a dataclass's generated signature is no documentation
            undocumented.append(name)
        members = [obj] if inspect.isfunction(obj) else [
            m for k, m in vars(obj).items() if inspect.isfunction(m) and not k.startswith("_")] + [
            m.__func__ for k, m in vars(obj).items() if isinstance(m, classmethod)]
        for fn in members:
            if not (inspect.getdoc(fn) or "").strip():
                undocumented.append(f"{name}.{fn.__name__}")
            sig = inspect.signature(fn)
            missing = [p for p, v in sig.parameters.items() if p not in ("self", "cls") and v.annotation is v.empty]
            missing += ["return"] if sig.return_annotation is sig.empty else []
            if missing:
                untyped.append(f"{name}.{fn.__name__}: {missing}")
    assert not undocumented, f"undocumented: {undocumented}"
    assert not untyped, f"untyped: {untyped}"
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        tubempc.nope


@pytest.mark.parametrize("edit, where", [
    (lambda d: d["problem"].__setitem__("delta", -1), "problem.delta"),
    (lambda d: d["agent"][1].__setitem__("x0", [9.0, 0.0]), "agent[id=2].x0"),
    (lambda d: d["defaults"].__setitem__("model", {"name": "nope"}), "model"),
    (lambda d: d["problem"].__setitem__("horizn", 2.0), "problem.horizn"),
])
def test_a_bad_dict_raises_the_line_the_cli_prints(tmp_path, edit, where):
    from tubempc.generate import to_toml
    doc = tomllib.loads(PAPER.read_text())
    edit(doc)
    with pytest.raises(tubempc.ScenarioError) as exc:
        tubempc.Scenario.from_dict(doc)
    assert where in str(exc.value)
    path = tmp_path / "bad.toml"
    path.write_text(to_toml(doc))
    code, _, err = run_main("design", path)
    assert code == 2 and err == f"tubempc design: error: {path}: {exc.value}\n"  # a file's line names the file
    with pytest.raises(tubempc.ScenarioError) as from_file:
        tubempc.load(path)
    assert err == f"tubempc design: error: {from_file.value}\n"


def test_design_is_the_cli_design(capsys):
    d = tubempc.design(tubempc.load(PAPER))
    code, out, _ = run_main("design", PAPER)
    assert code == 0 and out.startswith(repr(d)) and not d.certified and d.agents[1].z_tilde > 0
    with pytest.raises(tubempc.ScenarioError, match="cannot read file"):
        tubempc.design(ROOT / "nope.toml")


@pytest.fixture(scope="module")
def cli_sim(tmp_path_factory):
    """`tubempc sim` of SHORT, started in the background (beside the first test's own simulate): cli_sim() is
    its run directory once it exited 0."""
    d = tmp_path_factory.mktemp("cli")
    (d / "short.toml").write_text(PAPER.read_text().replace("duration = 10.0", "duration = 1.0"))
    p = start(EXE + ["sim", d / "short.toml", "--out", d / "out", "--rerun", "off"], d / "sim.stderr")

    def done():
        assert p.wait(timeout=120) == 0, stderr_of(p)
        return d / "out"
    yield done
    reap([p])


def test_simulate_equals_the_cli_sim_and_reads_back(cli_sim, tmp_path):
    res = tubempc.simulate(tubempc.Scenario.from_dict(SHORT), tmp_path / "api")
    out = cli_sim()
    assert (tmp_path / "api" / "trajectory.csv").read_bytes() == (out / "trajectory.csv").read_bytes()
    back = tubempc.Result.load(out)
    assert set(res.trajectory) == set(back.trajectory) == {1, 2, 3}
    for i, tr in res.trajectory.items():
        other = back.trajectory[i]
        for k in ("t", "x", "x_bar", "u_bar", "u", "w"):
            assert np.array_equal(getattr(tr, k), getattr(other, k)), k
        assert tr.x.shape == (10 * 10 + 1, 2) and tr.u.shape[1] == 2
        assert np.array_equal(res.solves[i]["step"], np.arange(11))
        assert res.solves[i]["status"].dtype.kind == "U" and res.solves[i]["solve_time_s"].dtype == float
    same = ("final_error", "max_tube_deviation", "min_neighbour_distance")  # solve times differ
    assert [{k: a[k] for k in same} for a in res.summary["agents"].values()] == [
        {k: a[k] for k in same} for a in back.summary["agents"].values()]
    assert res.summary["run"]["mode"] == "sim"
    assert "sim: 10 steps" in res.text() and repr(res).startswith("Result(sim: 3 agents, 10 steps")
    figs = res.plot()
    assert set(figs) == {f"agent_{i}_{k}" for i in (1, 2, 3) for k in ("tube", "error")} | {
        "workspace", "distances", "inputs"}
    assert all(type(f).__name__ == "Figure" and f.axes for f in figs.values())
    assert list(res.plot("inputs")) == ["inputs"]
    with pytest.raises(ValueError, match="no figure 'agent_9_tube'"):
        res.plot("agent_9_tube")


def test_to_pandas(cli_sim):
    pd = pytest.importorskip("pandas")
    res = tubempc.Result.load(cli_sim())
    df = res.to_pandas()
    assert isinstance(df, pd.DataFrame) and list(df.columns[:4]) == ["t", "agent", "x_0", "x_1"]
    assert len(df) == sum(tr.t.size for tr in res.trajectory.values())
    assert len(res.to_pandas("solves")) == 33


def test_show_puts_the_runs_recording_in_an_inline_viewer(cli_sim, tmp_path):
    """Result.show: the recording written with rerun="save", bytes for bytes, queued for the notebook widget
    (rerun-notebook, the notebook extra); a run without one says how to make it."""
    with pytest.raises(ValueError, match='rerun="save"'):
        tubempc.Result.load(cli_sim()).show()
    res = tubempc.simulate(tubempc.Scenario.from_dict(SHORT), rerun="save")  # a temporary directory, gone now
    assert res.dir is None and res.recording[:4] == b"RRF2"
    viewer = res.show(width=640, height=480)
    sent = [bufs for _, bufs in viewer._viewer._event_queue if bufs]  # not displayed: queued until it is
    assert [b for bufs in sent for b in bufs] == [res.recording]


def test_result_load_names_what_is_missing(tmp_path):
    from tubempc.plant.report import ReportError
    with pytest.raises(ReportError, match="run directory not found"):
        tubempc.Result.load(tmp_path / "nope")


def gain_model(x, u, params):
    """A user's model in an importable module (this test file): x' = 1.5 u."""
    return 1.5 * u


def _doc(model) -> dict:
    """Two single integrators, half a second: certified with computed constants."""
    return {"name": "callable", "problem": {"workspace": [[-5.0, 5.0], [-5.0, 5.0]], "delta": 0.1, "horizon": 0.5,
                                            "duration": 0.5, "epsilon": 0.01, "feedback_rate": 2},
            "defaults": {"radius": 0.5, "sensing_range": 4.0, "model": model, "input_box": [[-1.0, 1.0]] * 2,
                         "Q": 1.0, "R": 0.5, "disturbance": {"name": "zero"}},
            "agent": [{"id": 1, "x0": np.array([-1.0, 0.5]), "x_des": [0.0, 0.5]},
                      {"id": 2, "x0": [-1.0, -0.5], "x_des": np.array([0.0, -0.5])}]}


def test_a_model_may_be_a_callable_and_run_equals_simulate(tmp_path):
    """A callable in an importable module: simulate() in process, run() through real processes (which import
    the module) give the same trajectory bit for bit; a lambda works in process and is refused by run()."""
    scn = tubempc.Scenario.from_dict(_doc(gain_model))
    assert scn.agent(1).model == "test_api:gain_model"
    sim = tubempc.simulate(scn, tmp_path / "sim")
    assert np.abs(sim.trajectory[1].x[-1] - [0.0, 0.5]).max() < 0.5
    res = tubempc.run(scn, tmp_path / "run", timeout=120)
    assert (tmp_path / "run" / "trajectory.csv").read_bytes() == (tmp_path / "sim" / "trajectory.csv").read_bytes()
    assert res.summary["run"]["mode"] == "plant-lockstep" and "gain_model" in (tmp_path / "run" / "scenario.toml").read_text()
    local = tubempc.Scenario.from_dict(_doc(lambda x, u, p: 1.5 * u))
    assert np.array_equal(tubempc.simulate(local).trajectory[2].x, sim.trajectory[2].x)
    with pytest.raises(tubempc.ScenarioError, match=r"agent\[id=1\].model: .*<lambda>' is defined in this process "
                                                    r"only .* move it to a module"):
        tubempc.run(local)


def test_bad_arguments_are_one_line_errors(tmp_path):
    scn = tubempc.Scenario.from_dict(_doc(gain_model))
    with pytest.raises(tubempc.ScenarioError, match="clock: expected one of lockstep, realtime"):
        tubempc.run(scn, clock="fast")
    with pytest.raises(tubempc.ScenarioError, match="solver: expected one of"):
        tubempc.simulate(scn, solver="nope")
    with pytest.raises(tubempc.ScenarioError, match="rerun: invalid rerun mode"):
        tubempc.simulate(scn, rerun="loud")
    with pytest.raises(tubempc.ScenarioError, match=r"agent\[id=1\]\.model: expected a model name"):
        tubempc.Scenario.from_dict(_doc(object()))
    (tmp_path / "file").write_text("")
    with pytest.raises(tubempc.ScenarioError, match="out: cannot write to"):
        tubempc.simulate(scn, tmp_path / "file" / "sub")
    with pytest.raises(TypeError, match="expected a Scenario"):
        tubempc.design(42)


def test_an_infeasible_start_is_the_cli_line(tmp_path):
    doc = tomllib.loads(PAPER.read_text().replace("horizon = 2.0", "horizon = 0.5").replace("duration = 10.0",
                                                                                           "duration = 1.0"))
    with pytest.raises(tubempc.ScenarioError) as exc:
        tubempc.simulate(doc)
    path = tmp_path / "short.toml"
    path.write_text(__import__("tubempc.generate").generate.to_toml(doc))
    code, _, err = run_main("sim", path, "--out", tmp_path / "o", "--rerun", "off")
    assert code == 2 and "terminal set" in err and err == f"tubempc sim: error: {exc.value}\n"


def test_one_directory_takes_one_run_at_a_time_and_the_next_after_it(tmp_path):
    """The CLI's lock of --out (one run per directory) is the API's too, but only for the length of a run."""
    import fcntl
    import os
    scn = tubempc.Scenario.from_dict(SHORT)
    out = tmp_path / "o"
    first = tubempc.simulate(scn, out)
    assert np.array_equal(tubempc.simulate(scn, out).trajectory[1].x, first.trajectory[1].x)  # released
    fd = os.open(out / ".tubempc.lock", os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # another run holds it
        with pytest.raises(tubempc.ScenarioError, match="in use by another run"):
            tubempc.simulate(scn, out)
    finally:
        os.close(fd)
