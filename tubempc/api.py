"""The Python API, the command line's twin: load or build a scenario, design it, simulate it in this process or
run it as real processes on localhost, and read the results as NumPy arrays (docs/api.md).

    import tubempc
    scn = tubempc.load("scenarios/paper.toml")
    print(tubempc.design(scn))              # the table of `tubempc design`
    res = tubempc.simulate(scn)             # `tubempc sim`, in this process
    res.trajectory[1].x, res.summary["run"]["certified"], res.plot()
    res = tubempc.run(scn)                  # `tubempc run`: the plant and one process per agent

Every bad input raises `ScenarioError` with the line the CLI prints after `error:`; a run that starts but cannot
finish raises `RunError`.
"""
from __future__ import annotations

import csv
import os
import shutil
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from tubempc.problem.checks import ScenarioError
from tubempc.problem.scenario import Scenario
from tubempc.problem.tube import Design

if TYPE_CHECKING:
    import pandas
    from matplotlib.figure import Figure

__all__ = ["Design", "Result", "RunError", "Scenario", "ScenarioError", "Trajectory", "design", "load", "run",
           "simulate"]

CLOCKS = ("lockstep", "realtime")


class RunError(RuntimeError):
    """A run that started but could not finish (the CLI's `failed:` line, exit code 1)."""


def load(path: str | os.PathLike) -> Scenario:
    """The scenario of a TOML file, checked as `tubempc design FILE` checks it."""
    from tubempc.problem.scenario import load as load_file
    return load_file(path)


def _scenario(scn: Scenario | str | os.PathLike | dict) -> Scenario:
    if isinstance(scn, Scenario):
        return scn
    if isinstance(scn, dict):
        return Scenario.from_dict(scn)
    if isinstance(scn, (str, os.PathLike)):
        return load(scn)
    raise TypeError(f"expected a Scenario, a scenario file or a dict, got {type(scn).__name__}")


def _user_error(exc: Exception) -> ScenarioError:
    """The CLI's one line as a ScenarioError (`where: what` with the same text)."""
    where, _, what = str(exc).partition(": ")
    return ScenarioError(where, what) if what else ScenarioError("scenario", where)


def design(scn: Scenario | str | os.PathLike | dict) -> Design:
    """The certified tube design of `tubempc design`: `.certified`, `.agents[i].z_tilde`, `.to_json()`;
    its repr is the design's table."""
    from tubempc.cli import UserError, _design
    try:
        return _design(_scenario(scn))
    except UserError as exc:
        raise _user_error(exc) from None


def _runnable(scn: Scenario) -> Design:
    from tubempc.cli import UserError, runnable_design
    try:
        return runnable_design(scn)
    except UserError as exc:
        raise _user_error(exc) from None


@dataclass(frozen=True)
class Trajectory:
    """One agent's record, a row per feedback tick: the state x, the nominal state x_bar and input u_bar of its
    current plan, the applied input u = u_bar + kappa(e, e_bar) (eq. 23) and the disturbance w."""

    t: np.ndarray  # (K,)
    x: np.ndarray  # (K, n)
    x_bar: np.ndarray  # (K, n)
    u_bar: np.ndarray  # (K, m)
    u: np.ndarray  # (K, m)
    w: np.ndarray  # (K, n)


_SOLVE_TYPES = {"agent": int, "step": int, "t": float, "status": str, "iterations": int, "solve_time_s": float,
                "fallback": int, "solver": str, "attempts": int, "attempt_times_s": str}


def _read_solves(path: Path) -> dict[int, dict[str, np.ndarray]]:
    from tubempc.plant.report import ReportError
    out: dict[int, dict[str, list]] = {}
    try:
        with path.open(newline="") as fh:
            rows = list(csv.reader(fh))
    except OSError as exc:
        raise ReportError(f"{path}: cannot read: {exc.strerror}") from None
    if not rows:
        return {}
    header = rows[0]
    if header[:len(_SOLVE_TYPES)] != list(_SOLVE_TYPES):
        raise ReportError(f"{path}: unexpected header {header!r}")
    for lineno, row in enumerate(rows[1:], start=2):
        try:
            vals = {k: conv(c) for (k, conv), c in zip(_SOLVE_TYPES.items(), row, strict=True)}
        except ValueError:
            raise ReportError(f"{path}: line {lineno} is malformed") from None
        cols = out.setdefault(vals["agent"], {k: [] for k in _SOLVE_TYPES})
        for k, v in vals.items():
            cols[k].append(v)
    return {i: {k: np.array(v) for k, v in cols.items()} for i, cols in out.items()}


@dataclass
class Result:
    """A finished run: `trajectory[i]` (a `Trajectory` of NumPy arrays per agent), `solves[i]` (the columns of
    solves.csv as arrays), `summary` (summary.json as a dict) and `dir`, where the files are (None for a run
    written to a temporary directory)."""

    trajectory: dict[int, Trajectory]
    solves: dict[int, dict[str, np.ndarray]]
    summary: dict[str, Any]
    dir: Path | None = None
    _data: Any = field(default=None, repr=False, compare=False)
    recording: bytes | None = field(default=None, repr=False, compare=False)
    """The run's Rerun recording (run.rrd, written with rerun="save"), read in: `show` displays it."""

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Result":
        """The result of a run written by `tubempc sim`, `run` or `plant` (trajectory.csv, solves.csv,
        summary.json); a missing or malformed file raises `tubempc.plant.report.ReportError` naming it."""
        from tubempc.plant.report import load_run
        data = load_run(path)
        traj = {i: Trajectory(s.t, s.x, s.xbar, s.ubar, s.u, s.w) for i, s in data.series.items()}
        solves = _read_solves(Path(path) / "solves.csv") if (Path(path) / "solves.csv").exists() else {}
        rrd = Path(path) / "run.rrd"
        return cls(traj, solves, data.summary, Path(path), data, rrd.read_bytes() if rrd.is_file() else None)

    def __repr__(self) -> str:
        r = self.summary.get("run", {})
        return (f"Result({r.get('mode', '?')}: {len(self.trajectory)} agents, {r.get('steps', '?')} steps, "
                f"status {r.get('status', '?')}, certified {r.get('certified', '?')}, dir={self.dir})")

    def text(self) -> str:
        """The per-agent table the CLI prints at the end of a run."""
        from tubempc.plant.recorder import summary_text
        return summary_text(self.summary, self.dir or "(a temporary directory)")

    def plot(self, *names: str) -> dict[str, "Figure"]:
        """The figures of `tubempc report` (plant/report.py) as matplotlib Figures, by file stem: agent_<i>_tube,
        agent_<i>_error, workspace, distances, inputs; all of them, or only `names`. A notebook shows one with
        `display(fig)`."""
        from tubempc.plant import report
        data = self._data
        makers = {}
        for i in data.agent_ids:
            makers[f"agent_{i}_tube"] = lambda i=i: report.fig_tube(data, i)
            makers[f"agent_{i}_error"] = lambda i=i: report.fig_error(data, i)
        makers.update(workspace=lambda: report.fig_workspace(data), distances=lambda: report.fig_distances(data),
                      inputs=lambda: report.fig_inputs(data))
        unknown = [n for n in names if n not in makers]
        if unknown:
            raise ValueError(f"no figure '{unknown[0]}' (figures: {', '.join(makers)})")
        return {n: makers[n]() for n in (names or makers)}

    def show(self, width: int | None = None, height: int | None = None) -> Any:
        """The run's Rerun recording in a viewer inline in a notebook (Jupyter, VS Code, marimo); the run
        must have been made with rerun="save". Needs the `notebook` extra (rerun-notebook, pinned to the
        rerun-sdk version): pip install 'tubempc[notebook]'."""
        if self.recording is None:
            raise ValueError("this run has no Rerun recording: simulate or run it with rerun=\"save\"")
        try:
            import rerun.notebook as rn
        except ImportError:
            raise ImportError("Result.show needs the notebook extra: pip install 'tubempc[notebook]'") from None
        viewer = rn.Viewer(width=width, height=height, use_global_recording=False)
        viewer._viewer.send_rrd(self.recording)  # the widget's own call for an .rrd's bytes (queued until shown)
        return viewer

    def to_pandas(self, table: str = "trajectory") -> "pandas.DataFrame":
        """`table` ("trajectory" or "solves") as a pandas DataFrame, a row per agent and tick (or solve), with
        the CSV file's columns. Needs pandas (not a dependency of tubempc)."""
        try:
            import pandas as pd
        except ImportError:
            raise ImportError("Result.to_pandas needs pandas: pip install pandas") from None
        if table == "solves":
            return pd.concat([pd.DataFrame(c) for _, c in sorted(self.solves.items())], ignore_index=True)
        if table != "trajectory":
            raise ValueError(f"table must be 'trajectory' or 'solves', got {table!r}")
        frames = []
        for i, tr in sorted(self.trajectory.items()):
            cols = {"t": tr.t, "agent": np.full(tr.t.size, i)}
            for name, prefix in (("x", "x"), ("x_bar", "xbar"), ("u_bar", "ubar"), ("u", "u"), ("w", "w")):
                arr = getattr(tr, name)
                cols.update({f"{prefix}_{k}": arr[:, k] for k in range(arr.shape[1])})
            frames.append(pd.DataFrame(cols))
        return pd.concat(frames, ignore_index=True)


class _OutDir:
    """`out`, created and checked like the CLI's --out, or a temporary directory removed after loading."""

    def __init__(self, out):
        self.temp = out is None
        self.path = Path(tempfile.mkdtemp(prefix="tubempc-")) if self.temp else Path(out)
        self.lock: int | None = None  # the CLI's lock of `out` (one run per directory), held until __exit__
        if not self.temp:
            from tubempc.cli import UserError, _out_dir, _out_lock
            try:
                _out_dir(self.path)
            except UserError as exc:
                raise ScenarioError("out", str(exc).partition(": ")[2] or str(exc)) from None
            self.lock = _out_lock.pop()  # not for the life of this process, as the CLI's: until the run's end

    def result(self) -> Result:
        res = Result.load(self.path)
        if self.temp:
            res.dir = None
        return res

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.lock is not None:
            os.close(self.lock)
            self.lock = None
        if self.temp:
            shutil.rmtree(self.path, ignore_errors=True)


def _observer(rerun: str, scn: Scenario, d: Design, out: Path, recording_id: str | None = None):
    from tubempc.cli import UserError, _observer as observer
    from types import SimpleNamespace
    try:
        return observer(SimpleNamespace(rerun=rerun), scn, d, out, recording_id)
    except UserError as exc:
        raise ScenarioError("rerun", str(exc).partition(": ")[2]) from None


def simulate(scn: Scenario | str | os.PathLike | dict, out: str | os.PathLike | None = None, *,
             solver: str | None = None, rerun: str = "off") -> Result:
    """`tubempc sim`: the closed loop (Algorithm 1) in this process. `out`: where the files go (default: a
    temporary directory, removed once read); `solver` overrides the scenario's; `rerun` is the CLI's --rerun
    (off by default here; "save" writes out/run.rrd)."""
    from tubempc import sim
    from tubempc.agents.controller import InfeasibleStart
    from tubempc.plant.world import WorldError
    from tubempc.problem.scenario import SOLVERS
    scn = _scenario(scn)
    if solver is not None and solver not in SOLVERS:
        raise ScenarioError("solver", f"expected one of {', '.join(SOLVERS)}, got {solver!r}")
    d = _runnable(scn)
    with _OutDir(out) as od:
        obs = _observer(rerun, scn, d, od.path)
        try:
            sim.run(scn, d, od.path, observer=obs, solver=solver)
        except InfeasibleStart as exc:
            raise _user_error(exc) from None  # the CLI prints str(exc)
        except WorldError as exc:
            raise RunError(str(exc)) from None
        finally:
            if obs:
                obs.close()
        return od.result()


def _model_paths(scn: Scenario) -> list[str]:
    """The sys.path entries the agent processes need to import the scenario's models (a script's folder is on
    this interpreter's path, not a child's); a model they cannot import is a ScenarioError."""
    from tubempc.problem import models
    paths = []
    for a in scn.agents:
        if ":" not in a.model:
            continue
        if not models.importable(a.model):
            raise ScenarioError(f"agent[id={a.id}].model", f"'{a.model}' is defined in this process only (in "
                                "__main__, a notebook, a lambda or a nested function): the agent processes of "
                                "run() cannot import it; move it to a module (a .py file) and pass it from there")
        mod = sys.modules.get(a.model.partition(":")[0])
        path = getattr(mod, "__file__", None)
        if path:
            root = Path(path).resolve().parent
            for _ in range(mod.__name__.count(".") + (Path(path).name == "__init__.py")):
                root = root.parent
            paths.append(str(root))
    return list(dict.fromkeys(paths))


def run(scn: Scenario | str | os.PathLike | dict, out: str | os.PathLike | None = None, *,
        clock: str = "lockstep", solver: str | None = None, rerun: str = "off", timeout: float | None = None,
        agents_per_process: int = 1, secure: str | os.PathLike | None = None, verbose: bool = False) -> Result:
    """`tubempc run`: the plant and one process per agent (or `agents_per_process` agents per process) on this
    machine, as Zenoh peers on loopback; "lockstep" equals `simulate` to the last bit. A scenario built in
    Python is written to out/scenario.toml for the processes, so its models must be importable (`module:function`
    outside __main__). `timeout` (s) stops a run that does not finish; `secure` is the CLI's --secure DIR."""
    from tubempc.launcher import LaunchFailure, groups, launch
    from tubempc.problem.scenario import SOLVERS
    scn = _scenario(scn)
    if clock not in CLOCKS:
        raise ScenarioError("clock", f"expected one of {', '.join(CLOCKS)}, got {clock!r}")
    if solver is not None and solver not in SOLVERS:
        raise ScenarioError("solver", f"expected one of {', '.join(SOLVERS)}, got {solver!r}")
    if not isinstance(agents_per_process, int) or agents_per_process < 1:
        raise ScenarioError("agents_per_process", f"must be a positive integer, got {agents_per_process!r}")
    paths = _model_paths(scn)
    _runnable(scn)
    if secure is not None:
        from tubempc.secure import SecureError, config_path, process_name
        try:
            for name in ["plant", *(process_name(g) for g in groups(scn.ids, agents_per_process))]:
                config_path(secure, name)
        except SecureError as exc:
            raise ScenarioError("secure", str(exc)) from None
    with _OutDir(out) as od:
        if scn.source is not None or not Path(scn.path).is_file():
            from tubempc.generate import to_toml
            if scn.source is None:
                raise ScenarioError(scn.path, "no such file, and the scenario was not built by from_dict")
            path = od.path / "scenario.toml"
            path.write_text(to_toml(scn.source, "Written by tubempc.run from Scenario.from_dict"))
        else:
            path = Path(scn.path)
        try:
            launch(str(path), scn, od.path, clock=clock, rerun=rerun, solver=solver, verbose=verbose,
                   timeout=timeout, per_process=agents_per_process, secure=str(secure) if secure else None,
                   pythonpath=paths, out_lock=od.lock)
        except LaunchFailure as exc:
            raise RunError(str(exc)) from None
        return od.result()
