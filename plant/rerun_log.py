"""Live and recorded visualisation of a run with Rerun (rerun-sdk 0.41).

`RerunObserver` plugs into the closed loop of `tubempc.sim` (and the plant
process): `plan(plan, solve)` when an agent publishes a plan and
`tick(tick, t, states, outputs)` once per feedback tick.  Every mode except
``off`` writes ``out_dir/run.rrd``; ``spawn``, ``connect`` and ``serve`` also
stream to a viewer.  The default blueprint lays the workspace out on the left
and the time series (errors, tube, inputs, solve time, distances) and the event
log on the right.

Timelines: ``step`` (sequence, the sampling index k), ``tick`` (sequence, the
feedback tick) and ``sim_time`` (duration, t in seconds).

Cost: a Python `rec.log` costs 40-90 us per call in 0.41, which would be
~0.25 s for the paper scenario (40 entities x 101 steps).  Rows are therefore
buffered per entity and sent columnar with `rec.send_columns` (each call still
costs ~0.1 ms with a file sink) every `flush_interval_s` of wall time when a
viewer is attached, only on `close` in ``save`` mode, and the constant series
(tube radius, input bounds, distance limits) are sent once, for the whole run,
at construction.
"""
from __future__ import annotations

import errno
import logging
import math
import os
import re
import shutil
import sys
import threading
import time
import uuid
from pathlib import Path
from urllib.parse import urlparse

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
from rerun.encodings import Vec2DBatch

from tubempc.problem import models, spatial
from tubempc.problem.graph import pairs

log = logging.getLogger(__name__)

MODES = ("auto", "spawn", "connect", "serve", "save", "off")
DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"
DEFAULT_PORT = 9876
URL_SCHEMES = ("rerun", "rerun+http", "rerun+https")
RRD_NAME = "run.rrd"
LIVE_FLUSH_S = 0.25

# one colour per agent (cycled), RGB
PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
           (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]
GREEN, RED = np.array([0.0, 190.0, 0.0]), np.array([230.0, 0.0, 0.0])
BOUND_COLOUR = (150, 150, 150)


def parse_mode(text: str) -> tuple[str, str | None]:
    """``"save"`` -> ("save", None); ``"connect"`` / ``"connect=URL"`` -> ("connect", URL)."""
    if not isinstance(text, str):
        raise ValueError(f"rerun mode must be a string, got {text!r}")
    name, sep, url = text.strip().partition("=")
    name = name.strip().lower()
    if sep:
        if name != "connect":
            raise ValueError(f"invalid rerun mode {text!r}: only 'connect' takes a value (connect=URL)")
        url = url.strip()
        if not url:
            raise ValueError(f"invalid rerun mode {text!r}: connect= needs a URL, e.g. connect={DEFAULT_URL}")
        check_url(url)
        return "connect", url
    if name == "connect":
        return "connect", DEFAULT_URL
    if name in MODES:
        return name, None
    raise ValueError(f"invalid rerun mode {text!r}: expected one of {', '.join(MODES)} or connect=URL")


def check_url(url: str) -> str:
    p = urlparse(url)
    if p.scheme not in URL_SCHEMES or not p.hostname or p.path.rstrip("/") != "/proxy":
        raise ValueError(f"invalid rerun URL {url!r}: expected <scheme>://HOST:PORT/proxy with scheme "
                         f"{', '.join(URL_SCHEMES)} (default {DEFAULT_URL})")
    try:
        p.port
    except ValueError:
        raise ValueError(f"invalid rerun URL {url!r}: bad port") from None
    return url


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _rerun_executable() -> str | None:
    """The `rerun` CLI of this interpreter's environment, even when the venv is not activated."""
    here = Path(sys.executable).parent / ("rerun.exe" if os.name == "nt" else "rerun")
    return str(here) if here.exists() else shutil.which("rerun")


def _ns(seconds):
    """Seconds -> timedelta64[ns], rounded (rerun truncates a float 4.1 s to 4.099999999 s)."""
    return np.rint(np.asarray(seconds, dtype=np.float64) * 1e9).astype(np.int64).astype("timedelta64[ns]")


_STRIP_TYPE = rr.components.LineStrip2DBatch._ARROW_DATATYPE


def _strips(arrays: list[np.ndarray]):
    """A LineStrip2D column, one strip per row, built straight as an Arrow array (the list path costs ~1 ms)."""
    lengths = np.fromiter((len(a) for a in arrays), dtype=np.int64, count=len(arrays))
    offsets = np.zeros(len(arrays) + 1, dtype=np.int32)
    np.cumsum(lengths, out=offsets[1:])
    flat = np.ascontiguousarray(np.concatenate(arrays), dtype=np.float32)
    try:
        inner = Vec2DBatch(flat).as_arrow_array()
        arr = pa.ListArray.from_arrays(pa.array(offsets), inner, type=_STRIP_TYPE)
    except (pa.ArrowInvalid, pa.ArrowTypeError, TypeError, ValueError):  # pragma: no cover - layout changed upstream
        return rr.LineStrips2D.columns(strips=[np.asarray(a, dtype=np.float32) for a in arrays])
    return rr.LineStrips2D.columns(strips=arr)


class _Rows:
    """Buffered rows sharing one set of index values; `cols` maps a name to a list of per-row values."""

    __slots__ = ("step", "tick", "t", "cols")

    def __init__(self, *names: str):
        self.step: list[int] = []
        self.tick: list[int] = []
        self.t: list[float] = []
        self.cols: dict[str, list] = {name: [] for name in names}

    def add(self, step: int, tick: int, t: float) -> None:
        self.step.append(step)
        self.tick.append(tick)
        self.t.append(t)

    def __len__(self) -> int:
        return len(self.step)

    def indexes(self) -> list:
        return [rr.TimeColumn("step", sequence=np.asarray(self.step, dtype=np.int64)),
                rr.TimeColumn("tick", sequence=np.asarray(self.tick, dtype=np.int64)),
                rr.TimeColumn("sim_time", duration=_ns(self.t))]

    def clear(self) -> None:
        self.step.clear()
        self.tick.clear()
        self.t.clear()
        for vals in self.cols.values():
            vals.clear()


class _History:
    """An append-only (capacity-doubling) array of 2D points; a growing strip's rows are prefix lengths."""

    __slots__ = ("a", "n")

    def __init__(self, capacity: int):
        self.a = np.empty((max(capacity, 8), 2))
        self.n = 0

    def extend(self, pts: np.ndarray) -> None:
        need = self.n + len(pts)
        if need > len(self.a):
            grown = np.empty((max(need, 2 * len(self.a)), 2))
            grown[:self.n] = self.a[:self.n]
            self.a = grown
        self.a[self.n:need] = pts
        self.n = need


class RerunObserver:
    """Sim observer that logs a run to Rerun (file, spawned viewer, remote viewer or gRPC server).

    Parameters: `mode` one of MODES (or ``connect=URL``); `out_dir` receives ``run.rrd``
    (not in ``off`` mode); `url` the viewer for ``connect`` (default DEFAULT_URL) or the
    bind address/port for ``serve``/``spawn``; `recording_id` shared by every stream of the
    run (random if None); `every_tick` logs the per-tick entities at every feedback tick
    instead of only at the sampling instants; `flush_interval_s` the wall-time period of
    the columnar flushes (default: 0.25 s when a viewer is attached, only at `close` or
    every `max_buffered_rows` logged ticks in ``save`` mode).
    """

    def __init__(self, scn, design, mode: str, out_dir, url: str | None = None,
                 recording_id: str | None = None, application_id: str = "tubempc", *,
                 every_tick: bool = False, flush_interval_s: float | None = None, max_buffered_rows: int = 1000,
                 flush_timeout_s: float = 10.0):
        if mode not in MODES:
            mode, parsed = parse_mode(mode)
            url = url or parsed
        self.requested_mode = mode
        if mode == "auto":
            mode = "spawn" if has_display() else "save"
        self.mode = mode
        self.scn, self.design = scn, design
        self.every_tick = bool(every_tick)
        # a file is read after the run: buffer until close (or max_buffered_rows); a viewer wants 4 Hz
        if flush_interval_s is None:
            flush_interval_s = math.inf if mode == "save" else LIVE_FLUSH_S
        self.flush_interval_s = float(flush_interval_s)
        self.max_buffered_rows = int(max_buffered_rows)
        self.flush_timeout_s = float(flush_timeout_s)
        self.rate = scn.feedback_rate
        self.delta = scn.delta
        self.ids = tuple(scn.ids)
        self.url: str | None = None
        self.path: Path | None = None
        self.rec: rr.RecordingStream | None = None
        self.recording_id = recording_id or uuid.uuid4().hex
        self.closed = False
        self.log_time_s = 0.0  # wall time spent inside this observer (construction and close included)
        if mode == "off":
            return
        t0 = time.perf_counter()
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        self.path = out / RRD_NAME
        self.rec = rr.RecordingStream(application_id, recording_id=self.recording_id)
        try:
            self._attach_sinks(url)
            self.rec.send_recording_name(f"{scn.name}")
            self.rec.send_blueprint(self.blueprint(), make_active=True, make_default=True)
        except RuntimeError as exc:  # the file sink's first write: "Failed to encode LogMsg: ... (os error 28)"
            raise self._write_error(exc) or exc from None

        self._spec = {a.id: a for a in scn.agents}
        self._position = {a.id: spatial.position_of(models.resolve(a.model)) for a in scn.agents}
        self.pairs = pairs(scn.graph)
        self.pair_limit = {(i, j): scn.pair_limit(i, j) for i, j in self.pairs}
        per_step = self.rate if self.every_tick else 1
        self._real = {i: _History(scn.steps * per_step + 1) for i in self.ids}
        self._nominal = {i: _History(scn.steps * per_step + 1) for i in self.ids}
        # raw per-tick data; norms, distances and colours are computed vectorised at flush time
        self._tick_rows = _Rows(*(f"{k}{i}" for i in self.ids for k in ("x", "xb", "u")))
        self._traj_rows = _Rows("n")  # growing real / nominal strips (prefix length), per sampling step
        self._plan_rows = {i: _Rows("xb", "z") for i in self.ids}
        self._solve_rows = {i: _Rows("s") for i in self.ids}
        self._logged = 0  # ticks logged so far = points in each history
        # a live viewer sees step 0 at once; a file gets one flush at close
        self._last_flush = time.perf_counter() if math.isinf(self.flush_interval_s) else -math.inf
        self._step, self._tick, self._t = 0, 0, 0.0
        self._log_static()
        self._log_constants()
        self.log_time_s += time.perf_counter() - t0

    # ------------------------------------------------------------------ setup

    def _attach_sinks(self, url: str | None) -> None:
        rec, path = self.rec, str(self.path)
        if self.mode == "save":
            rec.save(path)
        elif self.mode == "connect":
            self.url = check_url(url or DEFAULT_URL)
            rec.set_sinks(rr.GrpcSink(self.url), rr.FileSink(path))
        elif self.mode == "spawn":
            port = (urlparse(check_url(url)).port if url else None) or DEFAULT_PORT
            rr.spawn(port=port, connect=False, executable_path=_rerun_executable(), recording=rec)
            self.url = f"rerun+http://127.0.0.1:{port}/proxy"
            rec.set_sinks(rr.GrpcSink(self.url), rr.FileSink(path))
        elif self.mode == "serve":
            host, port = "0.0.0.0", DEFAULT_PORT  # noqa: S104 - a remote viewer pulls from here
            if url:
                p = urlparse(url if "://" in url else f"rerun+http://{url}")
                host, port = p.hostname or host, p.port or port
            server = rr.GrpcServerSink(host, port)
            rec.set_sinks(server, rr.FileSink(path))
            self.url = server.uri
        else:  # pragma: no cover - guarded by parse_mode
            raise ValueError(f"invalid rerun mode {self.mode!r}")

    def blueprint(self) -> rrb.Blueprint:
        scn, ids = self.scn, self.ids
        D = scn.workspace
        pad = 0.05 * float(np.max(D[:2, 1] - D[:2, 0]))

        def per_agent(*names):
            return [f"+ metrics/agent/{i}/{name}" for i in ids for name in names]

        # Rerun's 2D views are y-down (rerun-io/rerun#1387): the view sits at the root and
        # `workspace` carries a static y-flip, so y is up on screen and the logged values stay true.
        ws = rrb.Spatial2DView(
            name="workspace", origin="/", contents=["+ workspace/**"],
            visual_bounds=rrb.VisualBounds2D(x_range=[D[0, 0] - pad, D[0, 1] + pad],
                                             y_range=[-D[1, 1] - pad, -D[1, 0] + pad]))
        right = rrb.Vertical(
            rrb.TimeSeriesView(name="error |x - x_des|, nominal |x_bar - x_des|",
                               contents=per_agent("error_norm", "nominal_error_norm")),
            rrb.TimeSeriesView(name="tube |x - x_bar| vs z_tilde", contents=per_agent("tube_deviation", "tube_radius",
                                                                                   "tube_radius_sampled")),
            rrb.TimeSeriesView(name="inputs u vs U", contents=per_agent("u/**", "u_max/**", "u_min/**")),
            rrb.TimeSeriesView(name="solve time [s]", contents=per_agent("solve_time")),
            rrb.TimeSeriesView(name="neighbour distance vs d - epsilon", contents=["+ metrics/distance/**"]),
            rrb.TextLogView(name="events", origin="events"),
            row_shares=[1, 1, 1, 1, 1, 0.8],
        )
        return rrb.Blueprint(rrb.Horizontal(ws, right, column_shares=[3, 2]),
                             rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
                             rrb.TimePanel(timeline="sim_time"))

    def _colour(self, i: int):
        return PALETTE[self.ids.index(i) % len(PALETTE)]

    def _log_static(self) -> None:
        rec, scn, design = self.rec, self.scn, self.design
        D = scn.workspace[:2]
        rec.log("workspace", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
        rec.log("workspace/D", rr.Boxes2D(mins=[D[:, 0]], sizes=[D[:, 1] - D[:, 0]], labels=["D"],
                                          colors=[BOUND_COLOUR], radii=0.02, draw_order=1.0), static=True)
        for i in self.ids:
            a, d, c = self._spec[i], design.agents[i], self._colour(i)
            base = f"workspace/agent/{i}"
            E = d.error_box_tightened[:2]
            rec.log(f"{base}/target", rr.Points2D([a.x_des[:2]], radii=0.08, colors=[c], labels=[f"x_des {i}"],
                                                   draw_order=40.0), static=True)
            rec.log(f"{base}/target_box", rr.Boxes2D(mins=[a.x_des[:2] + E[:, 0]], sizes=[E[:, 1] - E[:, 0]],
                                                      colors=[(*c, 160)], radii=0.01, draw_order=2.0), static=True)
            # styling that never changes is static; the temporal rows only carry centres / strips
            # no labels on the ellipses: the viewer places them without the y-flip (0.41)
            rec.log(f"{base}/body", rr.Ellipses2D.from_fields(half_sizes=[[a.radius, a.radius]], colors=[c],
                                                               line_radii=0.03, draw_order=30.0), static=True)
            rec.log(f"{base}/sensing", rr.Ellipses2D.from_fields(
                half_sizes=[[a.sensing_range, a.sensing_range]], colors=[(*c, 90)], line_radii=0.01,
                draw_order=5.0), static=True)
            if scn.collision_avoidance:  # the safety disc: where Lemma 2 keeps the body, r_i + z_i around x_bar
                rec.log(f"{base}/safety", rr.Ellipses2D.from_fields(
                    half_sizes=[[a.radius + d.z_tilde, a.radius + d.z_tilde]], colors=[(*c, 200)], line_radii=0.02,
                    draw_order=29.0), static=True)
            rec.log(f"{base}/real", rr.LineStrips2D.from_fields(colors=[c], radii=0.025, draw_order=25.0), static=True)
            rec.log(f"{base}/nominal", rr.LineStrips2D.from_fields(colors=[(*c, 150)], radii=0.012,
                                                                    draw_order=24.0), static=True)
            rec.log(f"{base}/plan", rr.LineStrips2D.from_fields(colors=[(*c, 200)], radii=0.015, draw_order=22.0),
                    static=True)
            rec.log(f"{base}/tube", rr.Ellipses2D.from_fields(colors=[(*c, 110)], line_radii=0.006, draw_order=21.0),
                    static=True)
            m = f"metrics/agent/{i}"
            series = {"error_norm": (c, f"|x{i} - x_des|", 2.0),
                      "nominal_error_norm": ((*c, 150), f"|x_bar{i} - x_des|", 1.0),
                      "tube_deviation": (c, f"|x{i} - x_bar{i}|", 2.0),
                      "tube_radius": (BOUND_COLOUR, f"z_tilde{i}", 1.0),
                      "tube_radius_sampled": ((*BOUND_COLOUR[:3], 140), f"z_s{i} (sampled, docs/tube.md)", 1.0),
                      "solve_time": (c, f"agent {i}", 1.5)}
            for k in range(a.m):
                series[f"u/{k}"] = (c, f"u{i}[{k}]", 1.5)
                series[f"u_max/{k}"] = (BOUND_COLOUR, f"u{i}[{k}] max", 1.0)
                series[f"u_min/{k}"] = (BOUND_COLOUR, f"u{i}[{k}] min", 1.0)
            for name, (col, label, w) in series.items():
                rec.log(f"{m}/{name}", rr.SeriesLines(colors=[col], names=[label], widths=[w]), static=True)
        for i, j in self.pairs:
            rec.log(f"metrics/distance/{i}-{j}", rr.SeriesLines(colors=[self._colour(i)], names=[f"|x{i} - x{j}|"],
                                                                widths=[2.0]), static=True)
            rec.log(f"metrics/distance/{i}-{j}/limit", rr.SeriesLines(colors=[RED.astype(int).tolist()],
                                                                      names=[f"d - eps ({i}-{j})"], widths=[1.0]),
                    static=True)
            rec.log(f"workspace/links/{i}-{j}", rr.LineStrips2D.from_fields(radii=0.02, draw_order=15.0), static=True)

    def _log_constants(self) -> None:
        """Tube radius, input bounds and distance limits, for every step of the run, in one columnar send each."""
        steps = np.arange(self.scn.steps + 1, dtype=np.int64)
        idx = [rr.TimeColumn("step", sequence=steps), rr.TimeColumn("tick", sequence=steps * self.rate),
               rr.TimeColumn("sim_time", duration=_ns(steps * self.delta))]

        def const(path, value):
            column = rr.Scalars.columns(scalars=np.full(steps.size, float(value)))
            self.rec.send_columns(path, indexes=idx, columns=column)

        for i in self.ids:
            a, d = self._spec[i], self.design.agents[i]
            const(f"metrics/agent/{i}/tube_radius", d.z_tilde)
            const(f"metrics/agent/{i}/tube_radius_sampled", d.z_sampled)
            for k in range(a.m):
                const(f"metrics/agent/{i}/u_max/{k}", a.input_box[k, 1])
                const(f"metrics/agent/{i}/u_min/{k}", a.input_box[k, 0])
        for pair in self.pairs:
            const(f"metrics/distance/{pair[0]}-{pair[1]}/limit", self.pair_limit[pair])

    # ------------------------------------------------------------------ observer API

    def tick(self, tick: int, t: float, states: dict, outputs: dict) -> None:
        if self.rec is None or self.closed:
            return
        t0 = time.perf_counter()
        sampling = tick % self.rate == 0
        step = tick // self.rate
        t = float(t)
        self._step, self._tick, self._t = step, tick, t
        if (sampling or self.every_tick) and all(i in states and i in outputs for i in self.ids):
            rows = self._tick_rows
            rows.add(step, tick, t)
            cols = rows.cols
            for i in self.ids:
                o = outputs[i]
                cols[f"x{i}"].append(np.array(states[i], dtype=float))
                cols[f"xb{i}"].append(np.array(o.x_bar, dtype=float))
                cols[f"u{i}"].append(np.array(o.u, dtype=float))
            self._logged += 1
            if sampling:
                self._traj_rows.add(step, tick, t)
                self._traj_rows.cols["n"].append(self._logged)
        now = time.perf_counter()
        if now - self._last_flush >= self.flush_interval_s or len(self._tick_rows) >= self.max_buffered_rows:
            self._flush()
            self._last_flush = now = time.perf_counter()
        self.log_time_s += now - t0

    def plan(self, plan, solve=None) -> None:
        if self.rec is None or self.closed:
            return
        t0 = time.perf_counter()
        i, step, t = plan.agent_id, int(plan.step), float(plan.t)
        tick = step * self.rate
        xb = np.array(plan.x_bar, dtype=float)[:, :2]
        rows = self._plan_rows[i]
        rows.add(step, tick, t)
        rows.cols["xb"].append(xb)
        rows.cols["z"].append(float(plan.z_tilde))
        if solve is not None:
            srows = self._solve_rows[i]
            srows.add(step, tick, t)
            srows.cols["s"].append(float(solve.solve_time_s))
            if solve.fallback or solve.late_plans:
                what = []
                if solve.fallback:
                    what.append(f"fallback to the shifted candidate (solver status {solve.status})")
                if solve.late_plans:
                    what.append(f"{solve.late_plans} late neighbour plan(s)")
                self._event(f"agent {i} step {step}: " + "; ".join(what), "WARN", step, tick, t)
        self.log_time_s += time.perf_counter() - t0

    def event(self, text: str, level: str = "INFO", t: float | None = None) -> None:
        if self.rec is None or self.closed:
            return
        t0 = time.perf_counter()
        if t is None:
            step, tick, t = self._step, self._tick, self._t
        else:
            t = float(t)
            tick = int(round(t * self.rate / self.delta))
            step = tick // self.rate
        self._event(text, level, step, tick, t)
        self.log_time_s += time.perf_counter() - t0

    def _event(self, text: str, level: str, step: int, tick: int, t: float) -> None:
        rec = self.rec
        rec.set_time("step", sequence=step)  # set_time is per thread: set it where we log
        rec.set_time("tick", sequence=tick)
        rec.set_time("sim_time", duration=_ns(t))
        rec.log("events", rr.TextLog(text, level=level))

    def flush(self) -> None:
        """Send the buffered rows now (the observer does this by itself every `flush_interval_s`)."""
        if self.rec is not None and not self.closed:
            self._flush()

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        if self.rec is None:
            return
        t0 = time.perf_counter()
        failed = None
        try:
            self._flush()
            try:
                self.rec.flush(timeout_sec=self.flush_timeout_s)
            except RuntimeError as exc:
                failed = exc
        finally:  # a sink that failed the flush gets a second to finalise, not flush_timeout_s
            self._disconnect(self.flush_timeout_s if failed is None else min(self.flush_timeout_s, 1.0))
            self.log_time_s += time.perf_counter() - t0
        if failed is not None:
            err = self._write_error(failed)
            if err is not None:
                raise err
            log.warning("rerun: %s (viewer %s); %s is still written", failed, self.url, self.path)

    def _disconnect(self, timeout: float) -> None:
        """rec.disconnect (it finalises the file sink and closes viewers / servers), waited for at most
        `timeout` s: once Rerun's file writer died (a full disk) it could wait for that writer for ever (a
        secured plant hung in 5 of 27 runs, in FileSink::flush_blocking); Rerun's exit hook, which would wait too, is
        then removed."""
        done = threading.Thread(target=self.rec.disconnect, name="rerun-disconnect", daemon=True)
        done.start()
        done.join(timeout)
        if done.is_alive():
            rr.unregister_shutdown()
            log.info("rerun: %s was not finalised within %.0f s", self.path, timeout)

    def _write_error(self, exc: RuntimeError) -> OSError | None:
        """An OSError naming run.rrd if Rerun's file sink could not write it (its own message goes to its Rust log
        only): the errno in `exc` ("(os error 28)"), or a full disk; None if the file is not what failed (a
        viewer that went away: the file is still complete)."""
        m = re.search(r"\(os error (\d+)\)", str(exc))
        if m:
            code = int(m.group(1))
        else:
            try:
                full = os.statvfs(self.path.parent).f_bavail == 0
            except OSError:
                full = False
            if not full and self.mode != "save":  # save has no viewer: the file is all that can fail
                return None
            code = errno.ENOSPC if full else errno.EIO
        return OSError(code, f"{os.strerror(code)} (Rerun: {str(exc).splitlines()[0]})", str(self.path))

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ columnar flush

    def _flush(self) -> None:
        send = self.rec.send_columns

        def scalars(path, idx, values):
            send(path, indexes=idx, columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64)))

        rows = self._tick_rows
        if len(rows):
            idx = rows.indexes()
            X, XB = {}, {}
            for i in self.ids:
                a = self._spec[i]
                X[i], XB[i] = x, xb = np.stack(rows.cols[f"x{i}"]), np.stack(rows.cols[f"xb{i}"])
                U = np.stack(rows.cols[f"u{i}"])
                base, m = f"workspace/agent/{i}", f"metrics/agent/{i}"
                centers = rr.Ellipses2D.columns(centers=x[:, :2].astype(np.float32))
                send(f"{base}/body", indexes=idx, columns=centers)
                send(f"{base}/sensing", indexes=idx, columns=centers)
                if self.scn.collision_avoidance:
                    pos = list(self._position[i])
                    send(f"{base}/safety", indexes=idx, columns=rr.Ellipses2D.columns(centers=xb[:, pos].astype(np.float32)))
                scalars(f"{m}/error_norm", idx, np.linalg.norm(x - a.x_des, axis=1))
                scalars(f"{m}/nominal_error_norm", idx, np.linalg.norm(xb - a.x_des, axis=1))
                scalars(f"{m}/tube_deviation", idx, np.linalg.norm(x - xb, axis=1))
                for k in range(U.shape[1]):
                    scalars(f"{m}/u/{k}", idx, U[:, k])
                self._real[i].extend(x[:, :2])
                self._nominal[i].extend(xb[:, :2])
            for i, j in self.pairs:
                dist = np.linalg.norm(X[i] - X[j], axis=1)
                scalars(f"metrics/distance/{i}-{j}", idx, dist)
                frac = np.clip(dist / self.pair_limit[(i, j)], 0.0, 1.0)[:, None]
                rgb = np.rint(GREEN + frac * (RED - GREEN)).astype(np.uint32)
                colours = (rgb[:, 0] << 24) | (rgb[:, 1] << 16) | (rgb[:, 2] << 8) | np.uint32(255)
                segs = np.stack([X[i][:, :2], X[j][:, :2]], axis=1).astype(np.float32)  # (K, 2, 2)
                send(f"workspace/links/{i}-{j}", indexes=idx,
                     columns=rr.LineStrips2D.columns(strips=segs, colors=colours))
            rows.clear()
        rows = self._traj_rows  # after the histories were extended above
        if len(rows):
            idx = rows.indexes()
            ns = rows.cols["n"]
            for i in self.ids:
                for name, h in (("real", self._real[i]), ("nominal", self._nominal[i])):
                    send(f"workspace/agent/{i}/{name}", indexes=idx, columns=_strips([h.a[:n] for n in ns]))
            rows.clear()
        for i in self.ids:
            rows = self._plan_rows[i]
            if len(rows):
                idx = rows.indexes()
                plans = rows.cols["xb"]
                send(f"workspace/agent/{i}/plan", indexes=idx, columns=_strips(plans))
                lengths = np.array([len(p) for p in plans])
                half = np.repeat(np.asarray(rows.cols["z"], dtype=np.float32), lengths)
                tube = rr.Ellipses2D.columns(centers=np.concatenate(plans).astype(np.float32),
                                             half_sizes=np.stack([half, half], axis=1)).partition(lengths)
                send(f"workspace/agent/{i}/tube", indexes=idx, columns=tube)
                rows.clear()
            rows = self._solve_rows[i]
            if len(rows):
                scalars(f"metrics/agent/{i}/solve_time", rows.indexes(), rows.cols["s"])
                rows.clear()
