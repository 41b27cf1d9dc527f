"""Still-figure report of one run directory (paper Section 5, Figs 2-10).

Reads ``DIR/trajectory.csv`` and ``DIR/summary.json`` and writes PNG figures
plus ``report.md`` into ``DIR/report/``::

    from tubempc.plant.report import write_report, ReportError
    paths = write_report("runs/paper")

Every figure is built by a function returning a :class:`matplotlib.figure.Figure`
(``fig_tube``, ``fig_error``, ``fig_workspace``, ``fig_distances``,
``fig_inputs``) from the :class:`RunData` returned by :func:`load_run`, so the
content can be inspected without rendering.  Figures are created with
``matplotlib.figure.Figure`` directly (no pyplot, no display, Agg rendering),
which also keeps the module free of global pyplot state.
"""

from __future__ import annotations

import csv
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch, Rectangle

__all__ = [
    "ReportError",
    "RunData",
    "AgentSeries",
    "load_run",
    "fig_tube",
    "fig_error",
    "fig_workspace",
    "fig_distances",
    "fig_inputs",
    "fig_tube_ratio",
    "write_report",
]

TRAJECTORY_FILE = "trajectory.csv"
SUMMARY_FILE = "summary.json"
REPORT_SUBDIR = "report"

_PREFIXES = ("x", "xbar", "ubar", "u", "w")
_COL_RE = re.compile(r"^(x|xbar|ubar|u|w)_(\d+)$")
_DPI = 110
_MAX_TUBE_CIRCLES = 60
_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple",
           "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:gray")


class ReportError(ValueError):
    """A run directory cannot be turned into a report (missing/malformed input)."""


# --------------------------------------------------------------------------- data


@dataclass
class AgentSeries:
    """Time series of one agent, rows sorted by time."""

    t: np.ndarray  # (K,)
    x: np.ndarray  # (K, n)
    xbar: np.ndarray  # (K, n)
    ubar: np.ndarray  # (K, m)
    u: np.ndarray  # (K, m)
    w: np.ndarray  # (K, n_w)


def _agent_entry(section: dict[str, Any], agent_id: int) -> dict[str, Any]:
    """section["agents"][id] if it is a table, else {} (keys may be str or int)."""
    agents = section.get("agents")
    if isinstance(agents, dict):
        a = agents.get(str(agent_id), agents.get(agent_id))
        if isinstance(a, dict):
            return a
    return {}


@dataclass
class RunData:
    run_dir: Path
    n: int
    m: int
    series: dict[int, AgentSeries]
    summary: dict[str, Any] = field(default_factory=dict)

    # ---- convenience accessors (all defensive) ----
    @property
    def agent_ids(self) -> list[int]:
        return sorted(self.series)

    @property
    def scenario(self) -> dict[str, Any]:
        s = self.summary.get("scenario")
        return s if isinstance(s, dict) else {}

    def scenario_agent(self, agent_id: int) -> dict[str, Any]:
        return _agent_entry(self.scenario, agent_id)

    def summary_agent(self, agent_id: int) -> dict[str, Any]:
        return _agent_entry(self.summary, agent_id)

    @property
    def run_info(self) -> dict[str, Any]:
        r = self.summary.get("run")
        return r if isinstance(r, dict) else {}

    @property
    def epsilon(self) -> float | None:
        return _num(self.scenario.get("epsilon"))

    @property
    def workspace(self) -> np.ndarray | None:
        return _box(self.scenario.get("workspace"))

    def z_tilde(self, agent_id: int) -> float | None:
        z = _num(self.scenario_agent(agent_id).get("z_tilde"))
        if z is None:
            z = _num(self.summary_agent(agent_id).get("tube_radius"))
        return z

    def x_des(self, agent_id: int) -> np.ndarray | None:
        return _vec(self.scenario_agent(agent_id).get("x_des"), self.n)

    def x0(self, agent_id: int) -> np.ndarray | None:
        v = _vec(self.scenario_agent(agent_id).get("x0"), self.n)
        if v is None and agent_id in self.series and len(self.series[agent_id].t):
            v = self.series[agent_id].x[0]
        return v

    def radius(self, agent_id: int) -> float | None:
        return _num(self.scenario_agent(agent_id).get("radius"))

    def sensing_range(self, agent_id: int) -> float | None:
        return _num(self.scenario_agent(agent_id).get("sensing_range"))

    def input_box(self, agent_id: int, tightened: bool = False) -> np.ndarray | None:
        key = "input_box_tightened" if tightened else "input_box"
        return _box(self.scenario_agent(agent_id).get(key))

    def neighbours(self, agent_id: int) -> list[int]:
        nb = self.scenario_agent(agent_id).get("neighbours")
        out: list[int] = []
        if isinstance(nb, (list, tuple)):
            for j in nb:
                try:
                    out.append(int(j))
                except (TypeError, ValueError):
                    continue
        return out

    def neighbour_pairs(self) -> list[tuple[int, int]]:
        """Pairs (i, j), i < j, with j in N_i or i in N_j, both in the trajectory."""
        pairs = set()
        for i in self.agent_ids:
            for j in self.neighbours(i):
                if j != i and j in self.series:
                    pairs.add((min(i, j), max(i, j)))
        return sorted(pairs)


def _num(v: Any) -> float | None:
    if isinstance(v, bool) or v is None:
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _vec(v: Any, n: int) -> np.ndarray | None:
    try:
        a = np.asarray(v, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return None
    if n < 1 or a.size < n or not np.all(np.isfinite(a[:n])):
        return None
    return a[:n]


def _box(v: Any) -> np.ndarray | None:
    """[[lo, hi], ...] -> (k, 2) float array, or None if unusable."""
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        return None
    if a.ndim != 2 or a.shape[1] != 2 or a.shape[0] == 0:
        return None
    return a


def _parse_header(header: list[str], path: Path) -> dict[str, list[int]]:
    """Map each prefix to the list of column positions of its components 0..k-1."""
    header = [h.strip() for h in header]
    if len(header) < 2 or header[0] != "t" or header[1] != "agent":
        raise ReportError(
            f"{path}: header must start with 't,agent', got {','.join(header[:3])!r}")
    found: dict[str, dict[int, int]] = {p: {} for p in _PREFIXES}
    for pos, name in enumerate(header[2:], start=2):
        mt = _COL_RE.match(name)
        if not mt:
            raise ReportError(f"{path}: unexpected column {name!r} in header")
        prefix, idx = mt.group(1), int(mt.group(2))
        if idx in found[prefix]:
            raise ReportError(f"{path}: duplicate column {name!r} in header")
        found[prefix][idx] = pos
    cols: dict[str, list[int]] = {}
    for prefix, d in found.items():
        k = len(d)
        if sorted(d) != list(range(k)):
            raise ReportError(
                f"{path}: columns {prefix}_* are not numbered 0..{k - 1} (got {sorted(d)})")
        cols[prefix] = [d[i] for i in range(k)]
    n = len(cols["x"])
    if n == 0:
        raise ReportError(f"{path}: header has no state columns x_0..x_(n-1)")
    if len(cols["xbar"]) != n:
        raise ReportError(
            f"{path}: header has {n} x_* columns but {len(cols['xbar'])} xbar_* columns")
    if len(cols["u"]) != len(cols["ubar"]):
        raise ReportError(
            f"{path}: header has {len(cols['u'])} u_* columns but "
            f"{len(cols['ubar'])} ubar_* columns")
    return cols


def _load_trajectory(path: Path) -> tuple[int, int, dict[int, AgentSeries]]:
    if not path.is_file():
        raise ReportError(f"{path}: file not found ({TRAJECTORY_FILE} is required)")
    try:
        with path.open(newline="") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            if header is None:
                raise ReportError(f"{path}: file is empty (no header)")
            cols = _parse_header(header, path)
            ncol = len(header)
            rows = []
            for lineno, row in enumerate(reader, start=2):
                if not row or all(not c.strip() for c in row):
                    continue
                if len(row) != ncol:
                    raise ReportError(
                        f"{path}: line {lineno} has {len(row)} fields, header has {ncol}")
                rows.append(row)
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ReportError(f"{path}: cannot read: {exc}") from None
    if not rows:
        raise ReportError(f"{path}: no data rows after the header")
    try:
        data = np.array(rows, dtype=float)
    except ValueError:
        bad = next((i for i, r in enumerate(rows, start=2) if not _row_numeric(r)), None)
        raise ReportError(
            f"{path}: non-numeric value on line {bad}" if bad else
            f"{path}: non-numeric values") from None
    if not np.all(np.isfinite(data[:, :2])):
        raise ReportError(f"{path}: non-finite value in the t or agent column")
    agent_col = data[:, 1]
    if np.any(agent_col != np.round(agent_col)):
        raise ReportError(f"{path}: agent column must hold integer ids")

    series: dict[int, AgentSeries] = {}
    for aid in np.unique(agent_col).astype(int):
        block = data[agent_col == aid]
        block = block[np.argsort(block[:, 0], kind="stable")]
        series[int(aid)] = AgentSeries(
            t=block[:, 0],
            x=block[:, cols["x"]],
            xbar=block[:, cols["xbar"]],
            ubar=block[:, cols["ubar"]],
            u=block[:, cols["u"]],
            w=block[:, cols["w"]],
        )
    return len(cols["x"]), len(cols["u"]), series


def _row_numeric(row: list[str]) -> bool:
    try:
        [float(c) for c in row]
    except ValueError:
        return False
    return True


def _load_summary(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise ReportError(f"{path}: file not found ({SUMMARY_FILE} is required)")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ReportError(f"{path}: cannot read: {exc}") from None
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ReportError(f"{path}: invalid JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise ReportError(f"{path}: top level must be a JSON object, got {type(obj).__name__}")
    for key in ("agents", "run", "scenario"):
        if key in obj and not isinstance(obj[key], dict):
            raise ReportError(
                f"{path}: '{key}' must be an object, got {type(obj[key]).__name__}")
    sc = obj.get("scenario", {})
    if "agents" in sc and not isinstance(sc["agents"], dict):
        raise ReportError(
            f"{path}: 'scenario.agents' must be an object, got {type(sc['agents']).__name__}")
    return obj


def load_run(run_dir: str | Path) -> RunData:
    """Load and validate ``trajectory.csv`` and ``summary.json`` of a run directory."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ReportError(f"{run_dir}: run directory not found")
    n, m, series = _load_trajectory(run_dir / TRAJECTORY_FILE)
    summary = _load_summary(run_dir / SUMMARY_FILE)
    return RunData(run_dir=run_dir, n=n, m=m, series=series, summary=summary)


# ------------------------------------------------------------------------ figures


def _fmt(v: Any, digits: int = 4) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    f = _num(v)
    if f is None:
        if isinstance(v, str) and v:
            return v.replace("|", "\\|").replace("\n", " ")
        return "n/a"
    if isinstance(v, int):
        return str(v)
    return f"{f:.{digits}g}"


def _plane(data: RunData, pts: np.ndarray, t: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Workspace-plane coordinates (x_1, x_2); for n == 1 use (t, x_1)."""
    pts = np.atleast_2d(pts)
    if data.n >= 2:
        return pts[:, 0], pts[:, 1]
    return (t if t is not None else np.zeros(len(pts))), pts[:, 0]


def _plane_labels(ax, data: RunData) -> None:
    if data.n >= 2:
        ax.set_xlabel("$x_1$")
        ax.set_ylabel("$x_2$")
        ax.set_aspect("equal", adjustable="datalim")
    else:
        ax.set_xlabel("t [s]")
        ax.set_ylabel("$x_1$")


def _draw_workspace(ax, data: RunData) -> None:
    ws = data.workspace
    if ws is None or data.n < 2 or ws.shape[0] < 2:
        return
    (x_lo, x_hi), (y_lo, y_hi) = ws[0], ws[1]
    ax.add_patch(Rectangle((x_lo, y_lo), x_hi - x_lo, y_hi - y_lo, fill=False,
                           edgecolor="black", linewidth=1.5, label="workspace $\\mathcal{D}$"))


def _no_data(ax, msg: str) -> None:
    ax.text(0.5, 0.5, msg, ha="center", va="center", transform=ax.transAxes, color="grey")


def fig_tube(data: RunData, agent_id: int) -> Figure:
    """Real (solid) and nominal (dashed) trajectory with the tube (Figs 2, 4, 6)."""
    s = data.series[agent_id]
    fig = Figure(figsize=(7.8, 5.8))
    ax = fig.add_subplot(1, 1, 1)
    z = data.z_tilde(agent_id)
    xb, yb = _plane(data, s.xbar, s.t)
    if z is not None and z > 0 and len(s.t):
        step = max(1, int(math.ceil(len(s.t) / _MAX_TUBE_CIRCLES)))
        idx = list(range(0, len(s.t), step))
        if idx[-1] != len(s.t) - 1:
            idx.append(len(s.t) - 1)
        for k, i in enumerate(idx):
            ax.add_patch(Circle((xb[i], yb[i]), z, facecolor="0.85", edgecolor="0.55",
                                alpha=0.5, linewidth=0.8, zorder=1,
                                label=f"tube ($\\tilde z$ = {z:g})" if k == 0 else None))
    x1, x2 = _plane(data, s.x, s.t)
    ax.plot(x1, x2, "-", color="tab:blue", linewidth=1.8, zorder=3, label="real $x$")
    ax.plot(xb, yb, "--", color="tab:red", linewidth=1.5, zorder=4, label="nominal $\\bar{x}$")
    x0 = data.x0(agent_id)
    if x0 is not None:
        p = _plane(data, x0[None, :], s.t[:1] if len(s.t) else None)
        ax.plot(p[0], p[1], "o", color="tab:green", markersize=8, zorder=5, label="start")
    xd = data.x_des(agent_id)
    if xd is not None:
        p = _plane(data, xd[None, :], s.t[-1:] if len(s.t) else None)
        ax.plot(p[0], p[1], "*", color="black", markersize=13, zorder=5, label="target")
    _draw_workspace(ax, data)
    _plane_labels(ax, data)
    ax.set_title(f"Agent {agent_id}: real and nominal trajectory with tube")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8)
    ax.autoscale_view()
    fig.tight_layout()
    return fig


def fig_error(data: RunData, agent_id: int) -> Figure:
    """e = x - x_des, e_bar = xbar - x_des and ||x - xbar|| vs z_tilde (Figs 3, 5, 7)."""
    s = data.series[agent_id]
    fig = Figure(figsize=(7.0, 6.0))
    ax1 = fig.add_subplot(2, 1, 1)
    ax2 = fig.add_subplot(2, 1, 2, sharex=ax1)
    xd = data.x_des(agent_id)
    if xd is None:
        xd = np.zeros(data.n)
        ylab = "$x$, $\\bar{x}$ (no $x_{des}$)"
    else:
        ylab = f"$e_{{{agent_id}}}$, $\\bar{{e}}_{{{agent_id}}}$"
    e = s.x - xd
    eb = s.xbar - xd
    for k in range(data.n):
        c = _COLORS[k % len(_COLORS)]
        ax1.plot(s.t, e[:, k], "-", color=c, linewidth=1.6, label=f"$e_{{{agent_id},{k + 1}}}$")
        ax1.plot(s.t, eb[:, k], "--", color=c, linewidth=1.3,
                 label=f"$\\bar{{e}}_{{{agent_id},{k + 1}}}$")
    ax1.axhline(0.0, color="0.5", linewidth=0.8)
    ax1.set_ylabel(ylab)
    ax1.set_xlabel("t [s]")
    ax1.set_title(f"Agent {agent_id}: real error $e$ (solid) and nominal error $\\bar{{e}}$ (dashed)")
    ax1.grid(True, alpha=0.3)
    ax1.legend(loc="best", fontsize=8, ncol=2)

    dev = np.linalg.norm(s.x - s.xbar, axis=1) if len(s.t) else np.zeros(0)
    ax2.plot(s.t, dev, "-", color="tab:blue", linewidth=1.6, label="$\\|x - \\bar{x}\\|$")
    z = data.z_tilde(agent_id)
    if z is not None:
        ax2.axhline(z, linestyle="--", color="tab:red", linewidth=1.5,
                    label=f"tube radius $\\tilde z$ = {z:g}")
    ax2.set_xlabel("t [s]")
    ax2.set_ylabel("$\\|x - \\bar{x}\\|$")
    ax2.set_title("deviation from the nominal trajectory")
    ax2.set_ylim(bottom=0.0)
    ax2.grid(True, alpha=0.3)
    ax2.legend(loc="best", fontsize=8)
    fig.tight_layout()
    return fig


def fig_workspace(data: RunData) -> Figure:
    """All agents' trajectories, bodies at the final position, targets, D (Fig 8)."""
    fig = Figure(figsize=(8.0, 6.0))
    ax = fig.add_subplot(1, 1, 1)
    for k, aid in enumerate(data.agent_ids):
        c = _COLORS[k % len(_COLORS)]
        s = data.series[aid]
        x1, x2 = _plane(data, s.x, s.t)
        ax.plot(x1, x2, "-", color=c, linewidth=1.6, label=f"agent {aid}")
        if len(s.t):
            ax.plot(x1[:1], x2[:1], "o", color=c, markersize=6)
            r = data.radius(aid)
            if r is not None and r > 0:
                ax.add_patch(Circle((x1[-1], x2[-1]), r, facecolor=c, edgecolor=c,
                                    alpha=0.25, linewidth=1.2))
        xd = data.x_des(aid)
        if xd is not None:
            p = _plane(data, xd[None, :], s.t[-1:] if len(s.t) else None)
            ax.plot(p[0], p[1], "x", color=c, markersize=10, markeredgewidth=2)
    _draw_workspace(ax, data)
    _plane_labels(ax, data)
    ax.set_title("Workspace $\\mathcal{D}$ and trajectories of all agents")
    ax.grid(True, alpha=0.3)
    handles, labels = ax.get_legend_handles_labels()
    handles += [Line2D([], [], marker="o", linestyle="none", color="0.3"),
                Line2D([], [], marker="x", linestyle="none", color="0.3", markeredgewidth=2),
                Patch(facecolor="0.3", alpha=0.25)]
    labels += ["start", "target", "body $\\mathcal{B}(x_i, r_i)$ at $t_{end}$"]
    ax.legend(handles, labels, loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8)
    ax.autoscale_view()
    fig.tight_layout()
    return fig


def _pair_distance(data: RunData, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
    """||x_i - x_j|| at the times present for both agents."""
    si, sj = data.series[i], data.series[j]
    ti = np.round(si.t, 9)
    tj = np.round(sj.t, 9)
    common, ii, jj = np.intersect1d(ti, tj, assume_unique=False, return_indices=True)
    d = np.linalg.norm(si.x[ii] - sj.x[jj], axis=1)
    return si.t[ii], d


def _pair_limit(data: RunData, i: int, j: int) -> tuple[float | None, float | None]:
    """(d, limit) for a pair: the smaller sensing range, and the limit the run recorded for it."""
    ds = [v for v in (data.sensing_range(i), data.sensing_range(j)) if v is not None]
    pairs = data.scenario.get("pairs")
    lim = None
    if isinstance(pairs, list):
        lim = next((_num(p.get("limit")) for p in pairs if isinstance(p, dict)
                    and {p.get("i"), p.get("j")} == {i, j}), None)
    return (min(ds) if ds else None), lim


def fig_distances(data: RunData) -> Figure:
    """||x_i - x_j|| for every neighbour pair with thresholds d - eps and d (Fig 9)."""
    fig = Figure(figsize=(7.0, 4.6))
    ax = fig.add_subplot(1, 1, 1)
    pairs = data.neighbour_pairs()
    limits: dict[float, str] = {}
    sensing: set[float] = set()
    dmax: list[float] = []
    for k, (i, j) in enumerate(pairs):
        t, d = _pair_distance(data, i, j)
        if len(d):
            dmax.append(float(np.max(d)))
        ax.plot(t, d, "-", color=_COLORS[k % len(_COLORS)], linewidth=1.6,
                label=f"$\\|x_{{{i}}} - x_{{{j}}}\\|$")
        dd, lim = _pair_limit(data, i, j)
        if lim is not None:
            limits.setdefault(lim, f"{i}-{j}")
        if dd is not None:
            sensing.add(dd)
    for lim in sorted(limits):
        ax.axhline(lim, color="tab:red", linestyle="-", linewidth=1.5,
                   label=f"$d - \\varepsilon$ = {lim:g}")
    for dd in sorted(sensing):
        if dd not in limits:
            ax.axhline(dd, color="black", linestyle="--", linewidth=1.2,
                       label=f"sensing range $d$ = {dd:g}")
    if not pairs:
        _no_data(ax, "no neighbour pairs")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("distance $\\|x_i - x_j\\|$")
    ax.set_title("Distance between neighbouring agents")
    tops = list(limits) + list(sensing) + dmax
    ax.set_ylim(0.0, 1.1 * max(tops) if tops and max(tops) > 0 else None)
    ax.grid(True, alpha=0.3)
    if pairs or limits:
        ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    return fig


def fig_inputs(data: RunData) -> Figure:
    """Applied u (solid), nominal ubar (dashed), bounds of U (solid) and U_bar (dotted) (Fig 10)."""
    ids = data.agent_ids
    fig = Figure(figsize=(7.4, 2.6 * max(1, len(ids)) + 0.6))
    first = None
    for row, aid in enumerate(ids):
        ax = fig.add_subplot(len(ids), 1, row + 1, sharex=first)
        first = first or ax
        s = data.series[aid]
        if data.m == 0:
            _no_data(ax, "no input columns in trajectory")
        U = data.input_box(aid)
        Ub = data.input_box(aid, tightened=True)
        for k in range(data.m):
            c = _COLORS[k % len(_COLORS)]
            ax.plot(s.t, s.u[:, k], "-", color=c, linewidth=1.5,
                    label=f"$u_{{{aid},{k + 1}}}$")
            ax.plot(s.t, s.ubar[:, k], "--", color=c, linewidth=1.1, alpha=0.8,
                    label=f"$\\bar{{u}}_{{{aid},{k + 1}}}$")
        for box, style, name in ((U, "-", "$\\mathcal{U}$"), (Ub, ":", "$\\bar{\\mathcal{U}}$")):
            _draw_bounds(ax, box, style, f"bounds of {name}", data.m)
        if U is not None or Ub is not None:
            lo, hi = ax.get_ylim()
            span = hi - lo
            ax.set_ylim(lo - 0.08 * span, hi + 0.08 * span)
        ax.set_xlabel("t [s]")
        ax.set_ylabel(f"$u_{{{aid}}}$, $\\bar{{u}}_{{{aid}}}$")
        ax.set_title(f"Agent {aid}: applied $u$ (solid), nominal $\\bar{{u}}$ (dashed)", fontsize=10)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=8)
    fig.tight_layout()
    return fig


def fig_tube_ratio(data: RunData) -> Figure:
    """Conservatism: max ||x - x_bar|| over z_tilde of eq. (17) and over the sampled tube z_s (docs/tube.md)."""
    ids = data.agent_ids
    fig = Figure(figsize=(max(4.0, 0.5 * len(ids) + 2.5), 3.2))
    ax = fig.add_subplot(1, 1, 1)
    x = np.arange(len(ids))
    for off, key, label in ((-0.2, "tube_ratio", "/ $\\tilde z$ (eq. 17)"), (0.2, "tube_ratio_sampled", "/ $z_s$ (sampled)")):
        vals = [_num(data.summary_agent(i).get(key)) for i in ids]
        ax.bar(x + off, [np.nan if v is None else v for v in vals], width=0.4, label=label)
    ax.axhline(1.0, color="k", linestyle=":", linewidth=1.0)
    ax.set_xticks(x, [str(i) for i in ids])
    ax.set_xlabel("agent")
    ax.set_ylabel("max $\\|x - \\bar x\\|$ / radius")
    ax.set_title("How much of the tube the run used")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    return fig


def _draw_bounds(ax, box: np.ndarray | None, style: str, label: str, m: int) -> None:
    """Horizontal lines at the box bounds; one black pair if all components share them."""
    if box is None:
        return
    rows = box[: max(m, 1)]
    shared = bool(np.all(rows == rows[0]))
    lw = 1.3 if style == "-" else 1.7
    first = True
    for k, (lo, hi) in enumerate(rows[:1] if shared else rows):
        c = "black" if shared else _COLORS[k % len(_COLORS)]
        for v in (lo, hi):
            if not math.isfinite(v):
                continue
            ax.axhline(v, color=c, linestyle=style, linewidth=lw, alpha=0.9,
                       label=label if first else None)
            first = False


# ------------------------------------------------------------------------- report


_AGENT_COLUMNS = (
    ("final_error", "final error"),
    ("max_tube_deviation", "max ‖x−x̄‖"),
    ("tube_radius", "tube radius z̃"),
    ("tube_ratio", "max‖x−x̄‖/z̃"),
    ("tube_ratio_sampled", "max‖x−x̄‖/z_s"),
    ("min_neighbour_distance", "min nbr dist"),
    ("max_neighbour_distance", "max nbr dist"),
    ("distance_limit", "dist limit d−ε"),
    ("workspace_violation", "workspace viol."),
    ("input_violation", "input viol."),
    ("solve_time_median_s", "solve median [s]"),
    ("solve_time_p95_s", "solve p95 [s]"),
    ("fallbacks", "fallbacks"),
)
_RUN_FIELDS = (
    ("wall_time_s", "wall time [s]"),
    ("sim_time_s", "simulated time [s]"),
    ("steps", "steps"),
    ("mode", "mode"),
    ("certified", "certified"),
)


def _checks(data: RunData, aid: int) -> list[str]:
    a = data.summary_agent(aid)
    out = []
    dev, rad = _num(a.get("max_tube_deviation")), _num(a.get("tube_radius"))
    if dev is not None and rad is not None:
        out.append("inside tube" if dev <= rad + 1e-9 else "**left tube**")
    mx, lim = _num(a.get("max_neighbour_distance")), _num(a.get("distance_limit"))
    if mx is not None and lim is not None:
        out.append("connected" if mx <= lim + 1e-9 else "**connectivity violated**")
    for key, txt in (("workspace_violation", "workspace"), ("input_violation", "input")):
        v = a.get(key)
        if isinstance(v, (bool, int, float)):
            bad = bool(v) if isinstance(v, bool) else not v <= 1e-9  # NaN or inf: violated
            out.append(f"**{txt} violated**" if bad else f"{txt} ok")
    return out


def guarantees(data: RunData) -> dict[int, dict[str, Any]]:
    """The guarantees recomputed from trajectory.csv alone, per agent: the largest ||x - x_bar|| against z~ (Lemma
    2's tube), the largest distance to a neighbour against the pair's real limit d - eps (connectivity), and how
    far x leaves D and u leaves U (0 inside; the recorder's measure).  `ok` is all four kept."""
    from tubempc.plant.recorder import _violation
    D = data.workspace
    out: dict[int, dict[str, Any]] = {}
    for aid in data.agent_ids:
        s = data.series[aid]
        dev = float(np.max(np.linalg.norm(s.x - s.xbar, axis=1))) if len(s.t) else math.inf
        z = data.z_tilde(aid)
        links = [(_pair_distance(data, aid, j)[1], _pair_limit(data, aid, j)[1]) for j in data.neighbours(aid)
                 if j in data.series]
        slack = min((lim - float(d.max()) for d, lim in links if lim is not None and d.size), default=math.inf)
        U = data.input_box(aid)
        g = {"max_tube_deviation": dev, "tube_radius": z, "connectivity_slack": slack,
             "workspace_violation": _violation(s.x, D) if D is not None else None,
             "input_violation": _violation(s.u, U) if U is not None else None}
        g["ok"] = bool(z is not None and dev <= z and slack >= 0 and g["workspace_violation"] == 0
                       and g["input_violation"] == 0)
        out[aid] = g
    return out


def _markdown(data: RunData, figures: list[tuple[str, str]]) -> str:
    lines = [f"# Run report: {data.run_dir.resolve().name}", ""]
    lines.append("Decentralized tube-based MPC (Nikou & Dimarogonas), figures as in Section 5.")
    lines.append("")
    lines.append("## Run")
    lines.append("")
    lines.append("| quantity | value |")
    lines.append("|---|---|")
    run = data.run_info
    for key, label in _RUN_FIELDS:
        lines.append(f"| {label} | {_fmt(run.get(key))} |")
    lines.append(f"| agents | {len(data.agent_ids)} |")
    lines.append(f"| state / input dimension | {data.n} / {data.m} |")
    eps = data.epsilon
    lines.append(f"| epsilon | {_fmt(eps)} |")
    lines.append("")
    lines.append("## Agents")
    lines.append("")
    ids = sorted(set(data.agent_ids) | {int(k) for k in (data.summary.get("agents") or {})
                                         if str(k).lstrip("-").isdigit()})
    lines.append("| agent | " + " | ".join(lbl for _, lbl in _AGENT_COLUMNS) + " | checks |")
    lines.append("|---" * (len(_AGENT_COLUMNS) + 2) + "|")
    for aid in ids:
        a = data.summary_agent(aid)
        cells = [_fmt(a.get(k)) for k, _ in _AGENT_COLUMNS]
        lines.append(f"| {aid} | " + " | ".join(cells) + " | " + (", ".join(_checks(data, aid)) or "n/a") + " |")
    lines.append("")
    lines.append("## Figures")
    lines.append("")
    for fname, caption in figures:
        lines.append(f"### {caption}")
        lines.append("")
        lines.append(f"![{caption}]({fname})")
        lines.append("")
    return "\n".join(lines)


def _save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, dpi=_DPI, format="png")
    fig.clf()
    return path


def write_report(run_dir: str | Path) -> list[Path]:
    """Write all figures and ``report.md`` into ``run_dir/report/``; return their paths.

    Raises :class:`ReportError` if ``trajectory.csv`` or ``summary.json`` is missing
    or malformed.
    """
    data = load_run(run_dir)
    out_dir = data.run_dir / REPORT_SUBDIR
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ReportError(f"{out_dir}: cannot create report directory: {exc}") from None

    written: list[Path] = []
    figures: list[tuple[str, str]] = []

    def emit(fig: Figure, name: str, caption: str) -> None:
        written.append(_save(fig, out_dir / name))
        figures.append((name, caption))

    for aid in data.agent_ids:
        emit(fig_tube(data, aid), f"agent_{aid}_tube.png",
             f"Agent {aid}: real (solid) and nominal (dashed) trajectory with tube")
        emit(fig_error(data, aid), f"agent_{aid}_error.png",
             f"Agent {aid}: error signals e and e_bar, deviation from nominal")
    emit(fig_workspace(data), "workspace.png", "Workspace D and trajectories of all agents")
    emit(fig_distances(data), "distances.png", "Distance between neighbouring agents")
    emit(fig_inputs(data), "inputs.png", "Control inputs u and nominal inputs u_bar with bounds")
    if any(_num(data.summary_agent(i).get("tube_ratio")) is not None for i in data.agent_ids):
        emit(fig_tube_ratio(data), "tube_ratio.png", "Conservatism: max ||x - x_bar|| / z_tilde and / z_s per agent")

    md = out_dir / "report.md"
    md.write_text(_markdown(data, figures), encoding="utf-8")
    written.append(md)
    return written
