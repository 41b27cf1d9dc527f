"""Tests for plant.rerun_log: a real paper run saved to run.rrd and read back with rerun's RrdReader.

Only the ``save`` / ``off`` (and display-less ``auto``) modes are exercised: no viewer is ever
spawned and nothing connects to a gRPC address.
"""
from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

from tubempc.problem import tube  # noqa: E402
from tubempc.plant import rerun_log  # noqa: E402
from tubempc.plant.rerun_log import DEFAULT_URL, MODES, RerunObserver, parse_mode  # noqa: E402
from tubempc import sim  # noqa: E402
from tubempc.problem import scenario  # noqa: E402

from harness.cli import PAPER, run_cli  # noqa: E402
from harness.rrd import NS, STEPS, assert_one_row_per_step, read_chunks, temporal  # noqa: E402

RERUN_CLI = Path(sys.executable).parent / "rerun"


class Tee:
    """Forwards the sim callbacks to an observer and keeps a copy of them for replays."""

    def __init__(self, inner):
        self.inner, self.calls = inner, []

    def plan(self, plan, solve):
        self.calls.append(("plan", (plan, solve)))
        self.inner.plan(plan, solve)

    def tick(self, tick, t, states, outputs):
        self.calls.append(("tick", (tick, t, {i: x.copy() for i, x in states.items()}, dict(outputs))))
        self.inner.tick(tick, t, states, outputs)


@pytest.fixture(scope="module")
def paper():
    scn = scenario.load(PAPER)
    return scn, tube.design(scn)


@pytest.fixture(scope="module")
def saved(paper, tmp_path_factory):
    scn, d = paper
    out = tmp_path_factory.mktemp("rerun_run")
    obs = RerunObserver(scn, d, "save", out, recording_id="test-run-1")
    tee = Tee(obs)
    summary = sim.run(scn, d, out, observer=tee)
    obs.event("run finished", "INFO")
    obs.close()
    return scn, d, out, obs, tee.calls, summary


# ---------------------------------------------------------------- the saved run

def test_rrd_written_and_verified(saved):
    _, _, out, obs, _, _ = saved
    path = out / "run.rrd"
    assert obs.path == path and path.stat().st_size > 0
    r = subprocess.run([str(RERUN_CLI), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "verified without error" in r.stdout + r.stderr


def test_one_recording_with_the_given_id(saved):
    _, _, out, obs, _, _ = saved
    reader = RrdReader(out / "run.rrd")
    recs = reader.recordings()
    assert [(s.application_id, s.recording_id) for s in recs] == [("tubempc", "test-run-1")]
    assert obs.recording_id == "test-run-1"


def test_agents_bodies_plans_tubes_per_step(saved):
    scn, d, out, _, _, _ = saved
    chunks = read_chunks(out / "run.rrd")
    for a in scn.agents:
        base = f"/workspace/agent/{a.id}"
        _, centers = assert_one_row_per_step(chunks, f"{base}/body", "Ellipses2D:centers", scn.delta)
        assert all(len(c) == 1 for c in centers)
        np.testing.assert_allclose(centers[0][0], a.x0, atol=1e-6)  # step 0 is the initial state
        assert_one_row_per_step(chunks, f"{base}/sensing", "Ellipses2D:centers", scn.delta)

        _, plans = assert_one_row_per_step(chunks, f"{base}/plan", "LineStrips2D:strips", scn.delta)
        assert all(len(p) == 1 and len(p[0]) == scn.N + 1 for p in plans)  # one strip of H+1 points
        _, tube_c = assert_one_row_per_step(chunks, f"{base}/tube", "Ellipses2D:centers", scn.delta)
        _, tube_h = assert_one_row_per_step(chunks, f"{base}/tube", "Ellipses2D:half_sizes", scn.delta)
        assert all(len(c) == scn.N + 1 for c in tube_c)
        np.testing.assert_allclose(np.array(tube_h[0]), d.agents[a.id].z_tilde, rtol=1e-6)
        np.testing.assert_allclose(np.array(tube_c[5]), np.array(plans[5][0]), atol=1e-6)

        _, real = assert_one_row_per_step(chunks, f"{base}/real", "LineStrips2D:strips", scn.delta)
        assert [len(s[0]) for s in real] == [k + 1 for k in STEPS]  # the trajectory so far
        np.testing.assert_allclose(real[-1][0][-1], np.array(centers[-1][0]), atol=1e-6)
        _, nominal = assert_one_row_per_step(chunks, f"{base}/nominal", "LineStrips2D:strips", scn.delta)
        assert [len(s[0]) for s in nominal] == [k + 1 for k in STEPS]

        m = f"/metrics/agent/{a.id}"
        for name in ("error_norm", "nominal_error_norm", "tube_deviation", "tube_radius", "solve_time",
                     *(f"{b}/{k}" for b in ("u", "u_max", "u_min") for k in range(a.m))):
            assert_one_row_per_step(chunks, f"{m}/{name}", "Scalars:scalars", scn.delta)
        _, err = temporal(chunks, f"{m}/error_norm", "Scalars:scalars")
        assert err[0][0] == pytest.approx(float(np.linalg.norm(a.x0 - a.x_des)), rel=1e-9)
        _, umax = temporal(chunks, f"{m}/u_max/0", "Scalars:scalars")
        assert {v[0] for v in umax} == {a.input_box[0, 1]}


def test_distances_and_links_per_step(saved):
    scn, d, out, obs, _, _ = saved
    chunks = read_chunks(out / "run.rrd")
    pairs = sorted({(min(i, j), max(i, j)) for i in scn.ids for j in d.agents[i].neighbours})
    assert pairs == [(1, 2), (2, 3)] and obs.pairs == pairs
    _, b1 = temporal(chunks, "/workspace/agent/1/body", "Ellipses2D:centers")
    _, b2 = temporal(chunks, "/workspace/agent/2/body", "Ellipses2D:centers")
    for i, j in pairs:
        _, dist = assert_one_row_per_step(chunks, f"/metrics/distance/{i}-{j}", "Scalars:scalars", scn.delta)
        _, lim = assert_one_row_per_step(chunks, f"/metrics/distance/{i}-{j}/limit", "Scalars:scalars", scn.delta)
        expected = min(scn.agent(i).sensing_range, scn.agent(j).sensing_range) - scn.epsilon
        assert [v[0] for v in lim] == pytest.approx([expected] * len(STEPS))
        assert all(0 < v[0] < expected for v in dist)  # connectivity held throughout
        _, segs = assert_one_row_per_step(chunks, f"/workspace/links/{i}-{j}", "LineStrips2D:strips", scn.delta)
        _, colours = assert_one_row_per_step(chunks, f"/workspace/links/{i}-{j}", "LineStrips2D:colors",
                                             scn.delta)
        assert all(len(s) == 1 and len(s[0]) == 2 for s in segs)
        assert all(len(c) == 1 for c in colours)
    _, dist12 = temporal(chunks, "/metrics/distance/1-2", "Scalars:scalars")
    got = np.array([v[0] for v in dist12])
    want = np.linalg.norm(np.array([c[0] for c in b1]) - np.array([c[0] for c in b2]), axis=1)
    np.testing.assert_allclose(got, want, rtol=1e-5)  # body centres are float32


def test_static_scene(saved):
    scn, d, out, _, _, _ = saved
    chunks = read_chunks(out / "run.rrd")
    (rb, static), = chunks["/workspace/D"]
    assert static
    assert rb.column("Boxes2D:half_sizes").to_pylist()[0] == [[5.0, 5.0]]
    for a in scn.agents:
        (rb, static), = chunks[f"/workspace/agent/{a.id}/target_box"]
        E = d.agents[a.id].error_box_tightened
        centre = a.x_des + E.mean(axis=1)
        assert static
        np.testing.assert_allclose(rb.column("Boxes2D:centers").to_pylist()[0][0], centre, atol=1e-5)
        np.testing.assert_allclose(rb.column("Boxes2D:half_sizes").to_pylist()[0][0], (E[:, 1] - E[:, 0]) / 2,
                                   atol=1e-5)
        (rb, static), = chunks[f"/workspace/agent/{a.id}/target"]
        np.testing.assert_allclose(rb.column("Points2D:positions").to_pylist()[0][0], a.x_des, atol=1e-6)


def test_events_logged_on_both_timelines(saved):
    scn, _, out, _, _, _ = saved
    chunks = read_chunks(out / "run.rrd")
    idx, texts = temporal(chunks, "/events", "TextLog:text")
    assert texts == [["run finished"]]
    assert idx["step"] == [scn.steps] and idx["sim_time"] == [round(scn.duration * NS)]


def test_blueprint_stored(saved):
    _, _, out, _, _, _ = saved
    reader = RrdReader(out / "run.rrd")
    (bp,) = reader.blueprints()
    assert bp.application_id == "tubempc"
    classes, names = [], []
    for rb, _ in (x for v in read_chunks(out / "run.rrd", store=bp).values() for x in v):
        if "ViewBlueprint:class_identifier" in rb.schema.names:
            classes += [c[0] for c in rb.column("ViewBlueprint:class_identifier").to_pylist()]
            names += [c[0] for c in rb.column("ViewBlueprint:display_name").to_pylist()]
    assert classes.count("2D") == 1
    assert classes.count("TimeSeries") == 5
    assert classes.count("TextLog") == 1
    assert "workspace" in names


# ---------------------------------------------------------------- replays (no solver)

def test_every_tick_logs_each_feedback_tick(paper, saved, tmp_path):
    scn, d = paper
    calls = saved[4]
    obs = RerunObserver(scn, d, "save", tmp_path, every_tick=True)
    for kind, args in calls:
        getattr(obs, kind)(*args)
    obs.close()
    chunks = read_chunks(tmp_path / "run.rrd")
    idx, _ = temporal(chunks, "/workspace/agent/2/body", "Ellipses2D:centers")
    assert sorted(idx["tick"]) == list(range(scn.steps * scn.feedback_rate + 1))
    idx, _ = temporal(chunks, "/metrics/distance/2-3", "Scalars:scalars")
    assert len(idx["tick"]) == scn.steps * scn.feedback_rate + 1
    idx, real = temporal(chunks, "/workspace/agent/2/real", "LineStrips2D:strips")
    assert idx["step"] == STEPS  # strips are still logged once per sampling step, but finer
    assert len(real[-1][0]) == scn.steps * scn.feedback_rate + 1


def test_fallback_and_late_plans_become_events(paper, saved, tmp_path):
    scn, d = paper
    calls = saved[4]
    obs = RerunObserver(scn, d, "save", tmp_path, flush_interval_s=0.0)  # flush at every tick
    marked = 0
    for kind, args in calls:
        if kind == "plan" and args[0].agent_id == 2 and args[0].step in (7, 8):
            plan, solve = args
            solve = dataclasses.replace(solve, fallback=plan.step == 7, late_plans=1 if plan.step == 8 else 0)
            args, marked = (plan, solve), marked + 1
        getattr(obs, kind)(*args)
    obs.close()
    assert marked == 2
    chunks = read_chunks(tmp_path / "run.rrd")
    idx, texts = temporal(chunks, "/events", "TextLog:text")
    assert idx["step"] == [7, 8]
    assert "agent 2 step 7" in texts[0][0] and "fallback" in texts[0][0]
    assert "1 late neighbour plan" in texts[1][0]
    _, levels = temporal(chunks, "/events", "TextLog:level")
    assert levels == [["WARN"], ["WARN"]]
    # flushed in many small columnar sends, still one row per step
    assert_one_row_per_step(chunks, "/workspace/agent/1/body", "Ellipses2D:centers", scn.delta)
    assert_one_row_per_step(chunks, "/workspace/agent/3/plan", "LineStrips2D:strips", scn.delta)


def test_off_writes_nothing(paper, tmp_path):
    scn, d = paper
    obs = RerunObserver(scn, d, "off", tmp_path / "o")
    assert obs.rec is None and obs.path is None
    obs.tick(0, 0.0, {}, {})
    obs.plan(None, None)
    obs.event("ignored")
    obs.close()
    obs.close()
    assert not (tmp_path / "o").exists()
    assert not list(tmp_path.rglob("*.rrd"))


def test_auto_without_display_saves(paper, tmp_path, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    scn, d = paper
    with RerunObserver(scn, d, "auto", tmp_path) as obs:
        assert obs.requested_mode == "auto" and obs.mode == "save" and obs.url is None
    assert obs.closed
    assert RrdReader(tmp_path / "run.rrd").recordings()
    obs.close()  # idempotent


def test_display_detection(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert not rerun_log.has_display()
    monkeypatch.setenv("WAYLAND_DISPLAY", "wayland-0")
    assert rerun_log.has_display()


def test_several_observers_do_not_share_a_stream(paper, tmp_path):
    scn, d = paper
    a = RerunObserver(scn, d, "save", tmp_path / "a")
    b = RerunObserver(scn, d, "save", tmp_path / "b")
    assert a.rec is not b.rec and a.recording_id != b.recording_id
    a.event("only in a")
    a.close()
    b.close()
    assert temporal(read_chunks(tmp_path / "a" / "run.rrd"), "/events", "TextLog:text")[1] == [["only in a"]]
    assert "/events" not in read_chunks(tmp_path / "b" / "run.rrd")


# ---------------------------------------------------------------- parse_mode

@pytest.mark.parametrize("mode", MODES)
def test_parse_mode_plain(mode):
    assert parse_mode(mode) == (mode, DEFAULT_URL if mode == "connect" else None)


def test_parse_mode_connect_url():
    assert DEFAULT_URL == "rerun+http://127.0.0.1:9876/proxy"
    assert parse_mode("connect=rerun+http://10.0.0.5:9000/proxy") == ("connect", "rerun+http://10.0.0.5:9000/proxy")
    assert parse_mode(" Save ") == ("save", None)
    assert parse_mode("connect=rerun://host:1234/proxy") == ("connect", "rerun://host:1234/proxy")


@pytest.mark.parametrize("text, match", [
    ("", "expected one of"),
    ("viewer", "expected one of auto, spawn, connect, serve, save, off or connect=URL"),
    ("save=/tmp/x.rrd", "only 'connect' takes a value"),
    ("connect=", "needs a URL"),
    ("connect=http://127.0.0.1:9876/proxy", "invalid rerun URL"),
    ("connect=rerun+http://127.0.0.1:9876/", "invalid rerun URL"),
    ("connect=rerun+http://127.0.0.1:notaport/proxy", "bad port"),
])
def test_parse_mode_rejects(text, match):
    with pytest.raises(ValueError, match=match):
        parse_mode(text)


def test_parse_mode_rejects_non_strings():
    with pytest.raises(ValueError):
        parse_mode(None)  # type: ignore[arg-type]


def test_cli_save_records_in_a_child_the_same_data(saved, tmp_path):
    """`tubempc sim --rerun save` hands the loop's calls to a child process that imported Rerun
    meanwhile: its run.rrd holds the same entities and the same per-step values as the in-process
    observer's."""
    _, _, out, _, _, _ = saved
    r = run_cli("sim", PAPER, "--out", tmp_path, "--rerun", "save")
    assert r.returncode == 0, r.stderr
    assert "run.rrd" in r.stdout and (tmp_path / "run.rrd").stat().st_size > 0
    here, there = read_chunks(out / "run.rrd"), read_chunks(tmp_path / "run.rrd")
    assert set(there) == set(here) - {"/events"} | ({"/events"} & set(there))
    for entity in ("/metrics/agent/2/error_norm", "/metrics/agent/1/solve_time"):
        component = [n for rb, s in here[entity] if not s for n in rb.schema.names if "Scalar" in n][0]
        idx_a, vals_a = temporal(here, entity, component)
        idx_b, vals_b = temporal(there, entity, component)
        assert idx_a["step"] == idx_b["step"]
        if "error_norm" in entity:
            assert vals_a == vals_b
