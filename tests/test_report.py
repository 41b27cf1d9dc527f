"""Tests for plant.report: figures + report.md from a synthetic run directory."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest
from matplotlib.patches import Circle

from tubempc.plant.report import (
    ReportError,
    fig_distances,
    fig_error,
    fig_inputs,
    fig_tube,
    fig_workspace,
    load_run,
    write_report,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

# Paper Section 5 scenario (3 agents, n = m = 2).
X0 = {1: [-3.0, 2.9], 2: [-2.5, -0.2], 3: [-2.9, -4.0]}
XDES = {1: [0.1206, 1.1155], 2: [2.0, 0.0], 3: [0.9, -2.8]}
NEIGHBOURS = {1: [2], 2: [1, 3], 3: [2]}
Z_TILDE = 0.3
D_RANGE = 5.0
EPS = 0.01
U_BOX = [[-2.125, 2.125], [-2.125, 2.125]]
UBAR_BOX = [[-1.0, 1.0], [-1.0, 1.0]]


def simulate(agents: list[int], ticks: int, dt: float = 0.01, seed: int = 0):
    """Tiny tube-MPC-like simulation: saturated nominal P-control + ancillary feedback."""
    rng = np.random.default_rng(seed)
    rows = []
    for aid in agents:
        xd = np.array(XDES[aid])
        x = np.array(X0[aid], dtype=float)
        xbar = x.copy()
        for k in range(ticks):
            t = k * dt
            ubar = np.clip(-0.8 * (xbar - xd), -1.0, 1.0)
            u = np.clip(ubar - 3.75 * (x - xbar), -2.125, 2.125)
            w = rng.uniform(-0.2, 0.2, size=2)
            rows.append([t, aid, *x, *xbar, *ubar, *u, *w])
            xbar = xbar + dt * ubar
            x = x + dt * (u + w)
    rows.sort(key=lambda r: (r[0], r[1]))
    return np.array(rows)


def make_run(tmp_path: Path, agents=(1, 2, 3), ticks=300, summary_override=None) -> Path:
    run = tmp_path / "run"
    run.mkdir()
    data = simulate(list(agents), ticks)
    header = ["t", "agent"] + [f"x_{i}" for i in range(2)] + [f"xbar_{i}" for i in range(2)] \
        + [f"ubar_{i}" for i in range(2)] + [f"u_{i}" for i in range(2)] + [f"w_{i}" for i in range(2)]
    with (run / "trajectory.csv").open("w") as fh:
        fh.write(",".join(header) + "\n")
        for r in data:
            fh.write(f"{r[0]:.4f},{int(r[1])}," + ",".join(f"{v:.6g}" for v in r[2:]) + "\n")
    summ_agents = {}
    for aid in agents:
        rows = data[data[:, 1] == aid]
        summ_agents[str(aid)] = {
            "final_error": float(np.linalg.norm(rows[-1, 2:4] - XDES[aid])),
            "max_tube_deviation": float(np.max(np.linalg.norm(rows[:, 2:4] - rows[:, 4:6], axis=1))),
            "tube_radius": Z_TILDE,
            "min_neighbour_distance": 1.0,
            "max_neighbour_distance": 3.5,
            "distance_limit": D_RANGE - EPS,
            "workspace_violation": False,
            "input_violation": 0.0,
            "solve_time_median_s": 0.004,
            "solve_time_p95_s": 0.01,
            "fallbacks": 0,
        }
    # one optional number missing -> rendered as n/a
    summ_agents[str(agents[0])].pop("solve_time_p95_s")
    summary = {
        "agents": summ_agents,
        "run": {"wall_time_s": 1.23, "sim_time_s": ticks * 0.01, "steps": ticks,
                "mode": "test", "certified": True},
        "scenario": {
            "workspace": [[-5.0, 5.0], [-5.0, 5.0]],
            "epsilon": EPS,
            "pairs": [{"i": i, "j": j, "limit": D_RANGE - EPS} for i in agents for j in NEIGHBOURS[i]
                      if j in agents and i < j],
            "agents": {
                str(aid): {
                    "x0": X0[aid], "x_des": XDES[aid], "radius": 1.0,
                    "sensing_range": D_RANGE, "input_box": U_BOX,
                    "input_box_tightened": UBAR_BOX, "z_tilde": Z_TILDE,
                    "neighbours": [j for j in NEIGHBOURS[aid] if j in agents],
                }
                for aid in agents
            },
        },
    }
    if summary_override is not None:
        summary = summary_override(summary)
    (run / "summary.json").write_text(json.dumps(summary, indent=1))
    return run


def png_size(path: Path) -> tuple[int, int]:
    raw = path.read_bytes()
    assert raw[:8] == PNG_MAGIC, f"{path.name} is not a PNG"
    assert raw[12:16] == b"IHDR"
    return struct.unpack(">II", raw[16:24])


def hlines(ax) -> list[float]:
    """y values of horizontal lines spanning the axes (axhline)."""
    out = []
    for ln in ax.get_lines():
        y = np.asarray(ln.get_ydata(), dtype=float)
        x = np.asarray(ln.get_xdata(), dtype=float)
        if len(y) == 2 and y[0] == y[1] and list(x) == [0.0, 1.0]:
            out.append(float(y[0]))
    return out


def assert_full_report(run: Path, paths: list[Path], agents) -> list[str]:
    """write_report returned exactly the figures of `agents` and report.md, all in run/report, every figure a PNG of
    sensible size with something drawn; the figure names are returned."""
    out = run / "report"
    expected = [f"agent_{i}_{kind}.png" for i in agents for kind in ("tube", "error")] \
        + ["workspace.png", "distances.png", "inputs.png"]
    assert sorted(p.name for p in paths) == sorted(expected + ["report.md"])  # each once
    assert all(Path(p).parent == out for p in paths), paths
    for name in expected:
        p = out / name
        assert p.is_file()
        w, h = png_size(p)
        assert 300 <= w <= 3000 and 300 <= h <= 3000, (name, w, h)
        assert p.stat().st_size > 10_000, name
    return expected


# --------------------------------------------------------------------- write_report


def test_write_report_all_files(tmp_path):
    run = make_run(tmp_path)
    paths = write_report(run)
    out = run / "report"
    expected = assert_full_report(run, paths, (1, 2, 3))
    md = (out / "report.md").read_text()
    assert md.startswith("# ")
    for name in expected:
        assert f"]({name})" in md, name
    assert "n/a" in md  # the missing solve_time_p95_s of agent 1
    assert "| 2 |" in md and "| 3 |" in md
    assert "certified" in md and "yes" in md


def test_write_report_1000_ticks(tmp_path):
    run = make_run(tmp_path, ticks=1000)
    expected = assert_full_report(run, write_report(run), (1, 2, 3))
    md = (run / "report" / "report.md").read_text()
    assert all(f"]({name})" in md for name in expected)


def test_write_report_two_agents_and_str_path(tmp_path):
    run = make_run(tmp_path, agents=(1, 2), ticks=50)
    paths = write_report(str(run))
    assert all(p.exists() for p in paths)
    assert (run / "report" / "agent_2_tube.png").is_file()
    assert not (run / "report" / "agent_3_tube.png").exists()


def test_minimal_summary_still_renders(tmp_path):
    # summary without scenario / run / agents: figures still drawn, numbers n/a
    run = make_run(tmp_path, ticks=40, summary_override=lambda s: {})
    paths = write_report(run)
    md = (run / "report" / "report.md").read_text()
    assert "n/a" in md
    assert len(paths) == 3 * 2 + 3 + 1


# ------------------------------------------------------------------------ malformed


def test_missing_files(tmp_path):
    run = make_run(tmp_path, ticks=10)
    (run / "summary.json").unlink()
    with pytest.raises(ReportError, match="summary.json"):
        write_report(run)
    (tmp_path / "b").mkdir()
    run2 = make_run(tmp_path / "b", ticks=10)
    (run2 / "trajectory.csv").unlink()
    with pytest.raises(ReportError, match="trajectory.csv"):
        write_report(run2)
    with pytest.raises(ReportError):
        write_report(tmp_path / "does-not-exist")


@pytest.mark.parametrize("content,why", [
    ("", "empty"),
    ("t,agent,x_0,x_1,xbar_0,xbar_1\n", "no data rows"),
    ("time,id,x_0\n0,1,2\n", "header"),
    ("t,agent,x_0,x_1,xbar_0,xbar_1\n0,1,1,2,3\n", "fields"),
    ("t,agent,x_0,x_1,xbar_0,xbar_1\n0,1,1,2,3,abc\n", "non-numeric"),
    ("t,agent,x_0,x_2,xbar_0,xbar_2\n0,1,1,2,3,4\n", "numbered"),
    ("t,agent,x_0,x_1,xbar_0\n0,1,1,2,3\n", "xbar"),
    ("t,agent,x_0,x_1,xbar_0,xbar_1,foo\n0,1,1,2,3,4,5\n", "unexpected column"),
    ("t,agent,x_0,x_1,xbar_0,xbar_1\n0,1.5,1,2,3,4\n", "integer"),
])
def test_malformed_trajectory(tmp_path, content, why):
    run = make_run(tmp_path, ticks=10)
    (run / "trajectory.csv").write_text(content)
    with pytest.raises(ReportError) as ei:
        write_report(run)
    msg = str(ei.value)
    assert "trajectory.csv" in msg
    assert why in msg
    assert isinstance(ei.value, ValueError)


@pytest.mark.parametrize("content,why", [
    ("{not json", "invalid JSON"),
    ("[1, 2]", "object"),
    ('{"agents": [1]}', "agents"),
    ('{"scenario": {"agents": 3}}', "scenario.agents"),
])
def test_malformed_summary(tmp_path, content, why):
    run = make_run(tmp_path, ticks=10)
    (run / "summary.json").write_text(content)
    with pytest.raises(ReportError) as ei:
        write_report(run)
    assert "summary.json" in str(ei.value)
    assert why in str(ei.value)


# ------------------------------------------------------------------- figure content


@pytest.fixture
def data(tmp_path):
    return load_run(make_run(tmp_path, ticks=300))


def all_labelled(fig):
    for ax in fig.axes:
        assert ax.get_xlabel(), ax.get_title()
        assert ax.get_ylabel(), ax.get_title()


def test_load_run_dimensions(data):
    assert data.n == 2 and data.m == 2
    assert data.agent_ids == [1, 2, 3]
    s = data.series[2]
    assert s.x.shape == (300, 2) and s.u.shape == (300, 2) and s.w.shape == (300, 2)
    assert np.all(np.diff(s.t) > 0)
    assert data.neighbour_pairs() == [(1, 2), (2, 3)]


def test_fig_tube_content(data):
    fig = fig_tube(data, 1)
    all_labelled(fig)
    ax = fig.axes[0]
    assert "x_1" in ax.get_xlabel() and "x_2" in ax.get_ylabel()
    assert "1" in ax.get_title() and "Agent" in ax.get_title()
    circles = [p for p in ax.patches if isinstance(p, Circle)]
    assert len(circles) >= 10
    assert all(abs(c.get_radius() - Z_TILDE) < 1e-12 for c in circles)
    # centred on the nominal trajectory
    xbar = data.series[1].xbar
    for c in circles:
        assert np.min(np.linalg.norm(xbar - np.array(c.center), axis=1)) < 1e-9
    styles = {ln.get_linestyle() for ln in ax.get_lines()}
    assert "-" in styles and "--" in styles
    # workspace box visible within the limits
    assert ax.get_xlim()[0] <= -5.0 and ax.get_xlim()[1] >= 5.0


def test_fig_error_content(data):
    fig = fig_error(data, 2)
    all_labelled(fig)
    assert len(fig.axes) == 2
    assert all("t [s]" in ax.get_xlabel() for ax in fig.axes)
    assert Z_TILDE in hlines(fig.axes[1])
    thr = [ln for ln in fig.axes[1].get_lines() if ln.get_linestyle() == "--"]
    assert thr
    # e components start at x0 - x_des
    e1 = fig.axes[0].get_lines()[0].get_ydata()
    assert e1[0] == pytest.approx(X0[2][0] - XDES[2][0], abs=1e-5)


def test_fig_workspace_content(data):
    fig = fig_workspace(data)
    all_labelled(fig)
    ax = fig.axes[0]
    bodies = [p for p in ax.patches if isinstance(p, Circle)]
    assert len(bodies) == 3
    assert all(b.get_radius() == 1.0 for b in bodies)
    for aid in (1, 2, 3):
        assert any(np.allclose(b.center, data.series[aid].x[-1]) for b in bodies)


def test_fig_distances_content(data):
    fig = fig_distances(data)
    all_labelled(fig)
    ax = fig.axes[0]
    ys = hlines(ax)
    assert any(abs(y - (D_RANGE - EPS)) < 1e-12 for y in ys)
    assert any(abs(y - D_RANGE) < 1e-12 for y in ys)
    curves = [ln for ln in ax.get_lines() if len(ln.get_ydata()) > 2]
    assert len(curves) == 2  # pairs 1-2 and 2-3
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any("x_{1}" in s and "x_{2}" in s for s in legend)
    # distance values match a direct computation
    d12 = np.linalg.norm(data.series[1].x - data.series[2].x, axis=1)
    np.testing.assert_allclose(curves[0].get_ydata(), d12)


def test_fig_inputs_content(data):
    fig = fig_inputs(data)
    all_labelled(fig)
    assert len(fig.axes) == 3
    for ax in fig.axes:
        ys = hlines(ax)
        for v in (-2.125, 2.125, -1.0, 1.0):
            assert v in ys
        solid = {ln.get_ydata()[0] for ln in ax.get_lines()
                 if len(ln.get_ydata()) == 2 and ln.get_linestyle() == "-"}
        dotted = {ln.get_ydata()[0] for ln in ax.get_lines()
                  if len(ln.get_ydata()) == 2 and ln.get_linestyle() == ":"}
        assert {-2.125, 2.125} <= solid
        assert {-1.0, 1.0} <= dotted
        curves = [ln for ln in ax.get_lines() if len(ln.get_ydata()) > 2]
        assert len(curves) == 4  # u_1, u_2, ubar_1, ubar_2


def test_the_printed_summary_names_the_first_drops_and_counts_the_rest(tmp_path):
    """An overloaded run drops and takes back agents by the hundred (756 of each in one grid100 run): the printed
    summary names the first ten of each and counts the others; summary.json keeps them all."""
    from tubempc.plant.recorder import SUMMARY_EVENTS, summary_text
    run = {"mode": "plant-realtime", "steps": 10, "sim_time_s": 1.0, "wall_time_s": 1.0, "certified": True,
           "fallbacks": 0, "late_plans": 0, "missed_commands": 0, "rejected_messages": 0,
           "dropped": [{"agent": i, "t": 0.1 * i, "why": "silence"} for i in range(1, 26)],
           "rejoined": [{"agent": 3, "t": 0.5}], "left": []}
    lines = summary_text({"run": run, "agents": {}}, tmp_path).splitlines()
    dropped = next(ln for ln in lines if ln.startswith("dropped for silence"))
    assert dropped.startswith("dropped for silence (25): agent 1 at t = 0.10 s, ")
    assert dropped.count("agent ") == SUMMARY_EVENTS and dropped.endswith(", and 15 more (summary.json has them all)")
    assert "rejoined (1): agent 3 at t = 0.50 s" in lines
    assert not any(ln.startswith("left the run") for ln in lines)
