"""Run records: trajectory.csv, solves.csv and summary.json, shared by `sim` and the plant process.

The rows go into one preallocated array (tick, agent, column); the CSV files are written as the run
goes, in blocks (`stream`, then `flush` at bounded intervals: the plant process flushes once per
sampling period), so a run that ends by failure or signal still leaves what it recorded; `write`
completes them and adds summary.json with the run's `status`.
"""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from tubempc.problem.tube import Design
from tubempc.problem import models, spatial
from tubempc.problem.graph import coupling_limit, pairs
from tubempc.plant.rows import Rows


# solver: whose solution was used (the fast solver, "ipopt-rescue", or "candidate" = Appendix B);
# attempt_times_s: each solver tried, in ladder order, ";"-separated
SOLVE_COLUMNS = ["agent", "step", "t", "status", "iterations", "solve_time_s", "fallback", "solver", "attempts",
                 "attempt_times_s"]


_EXCHANGE_KEYS = {kind: (f"{kind}s_sent", f"{kind}_bytes") for kind in ("plan", "notice")}


def _solve_row(s: tuple) -> list:
    return [s[0], s[1], repr(float(s[2])), s[3], s[4], repr(float(s[5])), s[6], s[7], s[8],
            ";".join(repr(float(v)) for v in s[9])]


def _violation(v: np.ndarray, box: np.ndarray) -> float:
    """How far the rows of v leave box (0 inside); inf if any entry is NaN or infinite, never a silent 0."""
    if not np.isfinite(v).all():
        return float("inf")
    return float(max((box[:, 0] - v).max(initial=0.0), (v - box[:, 1]).max(initial=0.0)))


def _ratio(dev: np.ndarray, radius: float) -> float | None:
    """max ||x - x_bar|| / radius (None: nothing recorded)."""
    return float(np.nanmax(dev)) / radius if np.isfinite(dev).any() and radius > 0 else None


class Recorder:
    def __init__(self, scn, design: Design):
        self.scn, self.design = scn, design
        self.ids = scn.ids
        ticks = scn.steps * scn.feedback_rate + 1
        a0 = scn.agents[0]
        self.n, self.m = a0.n, a0.m
        self.width = 2 * self.n + 2 * self.m + self.n  # x, xbar, ubar, u, w
        self.data = np.full((ticks, len(self.ids), self.width), np.nan)  # (tick, agent in ids order, column)
        self.rows = {i: self.data[:, k, :] for k, i in enumerate(self.ids)}  # views: one agent's rows
        self._line = "%r,%d," + ",".join(["%r"] * self.width) + "\r\n"  # a trajectory.csv row, csv's dialect
        self.rows_c, self._ids = Rows(), np.array(self.ids, dtype=np.int64)  # the rows in C (plant/rows.c)
        self.t = np.full(ticks, np.nan)
        self.count = 0
        self.solves: list[tuple] = []
        self.counters = {"late_plans": 0, "missed_commands": 0, "rejected_messages": 0, "fallbacks": 0,
                         "candidates": 0, "lost_agents": 0, "unreachable": 0}
        self.events: list[dict] = []  # {"t", "level", "text"}: faults and other notable events
        # what each agent sent of its plans: full plans and "unchanged" notices (event-triggered exchange)
        self.exchange = {i: {"plans_sent": 0, "plan_bytes": 0, "notices_sent": 0, "notice_bytes": 0}
                         for i in self.ids}
        self._files = None
        self._written = 0  # ticks already in trajectory.csv
        self._solves_written = 0

    def stream(self, out: str | Path) -> None:
        """Open trajectory.csv and solves.csv now; rows follow with every flush()."""
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        tf, sf = open(out / "trajectory.csv", "w", newline=""), open(out / "solves.csv", "w", newline="")
        self._files = (tf, csv.writer(tf), sf, csv.writer(sf))
        self._files[1].writerow(self.header())
        self._files[3].writerow(SOLVE_COLUMNS)
        self.flush()

    def flush(self) -> None:
        if self._files is None:
            return
        tf, tw, sf, sw = self._files
        a, b = self._written, self.count
        if b > a:  # one block, formatted as csv.writer would (a float as its repr: exact)
            text = self.rows_c.render(self.t[a:b], self.data[a:b], self._ids)
            if text is None:
                ids, A = self.ids, len(self.ids)
                t = np.repeat(self.t[a:b], A).tolist()
                line = self._line
                text = "".join([line % (t[r], ids[r % A], *row)
                                for r, row in enumerate(self.data[a:b].reshape(-1, self.width).tolist())])
            tf.write(text)
        self._written = b
        for s in self.solves[self._solves_written:]:
            sw.writerow(_solve_row(s))
        self._solves_written = len(self.solves)
        tf.flush()
        sf.flush()

    def record(self, tick: int, t: float, states, outputs: dict, w) -> None:
        """One feedback tick: the state at its start and the command applied over it.  states and w: per
        agent (a dict) or every agent's stacked in the order of ids (World.X, World.W)."""
        outs = [outputs[i] for i in self.ids]  # gathered column by column: one copy each, not 3 per agent
        if not isinstance(states, np.ndarray):
            states = np.concatenate([states[i] for i in self.ids])
        if not isinstance(w, np.ndarray):
            w = np.concatenate([w[i] for i in self.ids])
        self.record_arrays(tick, t, states, np.concatenate([o.x_bar for o in outs]),
                           np.concatenate([o.u_bar for o in outs]), np.concatenate([o.u for o in outs]), w)

    def record_arrays(self, tick: int, t: float, x, x_bar, u_bar, u, w) -> None:
        """`record` with every agent's x, x_bar, u_bar, u and w stacked in the order of ids."""
        self.t[tick] = t
        row, n, m = self.data[tick], self.n, self.m
        A = row.shape[0]
        np.concatenate((x.reshape(A, n), x_bar.reshape(A, n), u_bar.reshape(A, m), u.reshape(A, m), w.reshape(A, n)),
                       axis=1, out=row)  # the row's columns: x, xbar, ubar, u, w
        if tick >= self.count:
            self.count = tick + 1

    def solve(self, agent: int, info) -> None:
        """A solve of `agent`, recorded at its instant whenever it arrives."""
        t = info.step * self.scn.feedback_rate * (self.scn.delta / self.scn.feedback_rate)  # = World.t of its tick
        self.solves.append((agent, info.step, t, info.status, info.iterations, info.solve_time_s, int(info.fallback),
                            info.solver, info.attempts, info.attempt_times_s))
        self.counters["late_plans"] += info.late_plans
        self.counters["fallbacks"] += int(info.fallback)
        self.counters["candidates"] += int(info.status.startswith("candidate"))

    def sent(self, agent: int, kind: str, nbytes: int) -> None:
        """One message of `agent`'s plan exchange: kind "plan" or "notice", its encoded size."""
        c = self.exchange[agent]
        sent, size = _EXCHANGE_KEYS[kind]
        c[sent] += 1
        c[size] += nbytes

    def header(self) -> list[str]:
        n, m = self.n, self.m
        return (["t", "agent"] + [f"x_{k}" for k in range(n)] + [f"xbar_{k}" for k in range(n)]
                + [f"ubar_{k}" for k in range(m)] + [f"u_{k}" for k in range(m)] + [f"w_{k}" for k in range(n)])

    def summary(self, run: dict) -> dict:
        scn, c, n, m = self.scn, self.count, self.n, self.m
        D = scn.workspace
        agents = {}
        for a in scn.agents:
            r = self.rows[a.id][:c]
            x, xb, u = r[:, :n], r[:, n:2 * n], r[:, 2 * n + m:2 * n + 2 * m]
            d = self.design.agents[a.id]
            dists = [np.linalg.norm(x - self.rows[j][:c, :n], axis=1) for j in d.neighbours] if c else []
            st = np.array([s[5] for s in self.solves if s[0] == a.id]) if self.solves else np.zeros(0)
            U = a.input_box
            dev = np.linalg.norm(x - xb, axis=1)
            out_of_tube = np.flatnonzero(dev > d.z_tilde)
            agents[str(a.id)] = {
                "final_error": float(np.linalg.norm(x[-1] - a.x_des)) if c else None,  # None: nothing recorded
                "max_tube_deviation": float(np.nanmax(dev)) if np.isfinite(dev).any() else None,
                "tube_violated": bool(out_of_tube.size),  # ||x - x_bar|| > z_tilde: Lemma 2 does not hold
                "tube_violated_at": float(self.t[out_of_tube[0]]) if out_of_tube.size else None,
                "tube_radius": d.z_tilde,
                # conservatism: max ||x - x_bar|| over the tube's radius, eq. (17) and sampled (docs/tube.md)
                "tube_ratio": _ratio(dev, d.z_tilde), "tube_radius_sampled": d.z_sampled,
                "tube_ratio_sampled": _ratio(dev, d.z_sampled),
                "min_neighbour_distance": float(np.min([v.min() for v in dists])) if dists else None,
                "max_neighbour_distance": float(np.max([v.max() for v in dists])) if dists else None,
                "distance_limit": coupling_limit(a.sensing_range, scn.epsilon),
                "workspace_violation": _violation(x, D),
                "input_violation": _violation(u, U),
                "solve_time_median_s": float(np.median(st)) if st.size else None,
                "solve_time_p95_s": float(np.percentile(st, 95)) if st.size else None,
                "fallbacks": int(sum(s[6] for s in self.solves if s[0] == a.id)),
                **self.exchange[a.id],
            }
            if not c:  # the run ended before its first tick was recorded: no figure to give
                agents[str(a.id)].update({k: None for k in ("min_neighbour_distance", "max_neighbour_distance",
                                                            "workspace_violation", "input_violation")})
        collide = self.separation() if scn.collision_avoidance else {}
        return {
            "agents": agents,
            "run": {**run, "sim_time_s": float(self.t[c - 1]) if c else 0.0, "steps": scn.steps,
                    "certified": self.design.certified, **self.counters, **collide},
            "scenario": {
                "pairs": [{"i": i, "j": j, "limit": scn.pair_limit(i, j)} for i, j in pairs(scn.graph)],
                "name": scn.name, "workspace": scn.workspace.tolist(), "epsilon": scn.epsilon,
                "constants": scn.constants, "cost": scn.cost,
                "agents": {str(a.id): {"x0": a.x0.tolist(), "x_des": a.x_des.tolist(), "radius": a.radius,
                                       "sensing_range": a.sensing_range, "input_box": a.input_box.tolist(),
                                       "input_box_tightened": self.design.agents[a.id].input_box_tightened.tolist(),
                                       "z_tilde": self.design.agents[a.id].z_tilde,
                                       "neighbours": list(self.design.agents[a.id].neighbours)}
                           for a in scn.agents},
            },
        }

    def separation(self) -> dict:
        """Collision avoidance: min over the recorded ticks of ||p_i - p_j|| - (r_i + r_j), per pair and overall
        (negative: the bodies overlapped), and `collision`."""
        c = self.count
        spec = {a.id: a for a in self.scn.agents}
        pos = {i: self.rows[i][:c, list(spatial.position_of(models.resolve(spec[i].model)))] for i in self.ids}
        pairs_ = {}
        for i in self.ids:
            for j in self.ids:
                if i < j and c:
                    gap = np.linalg.norm(pos[i] - pos[j], axis=1) - (spec[i].radius + spec[j].radius)
                    pairs_[f"{i}-{j}"] = float(np.min(gap)) if np.isfinite(gap).all() else float("-inf")
        low = min(pairs_.values(), default=None)
        return {"min_separation": low, "min_separation_pairs": pairs_, "collision": bool(low is not None and low < 0)}

    def write(self, out: str | Path, run: dict, status: str = "completed", reason: str = "") -> dict:
        """Complete the files (solves sorted by step, agent) and write summary.json."""
        out = Path(out)
        if self._files is None:
            self.stream(out)
        self.flush()
        for fh in self._files[::2]:
            fh.close()
        self._files = None
        with open(out / "solves.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(SOLVE_COLUMNS)
            for s in sorted(self.solves, key=lambda s: (s[1], s[0])):
                w.writerow(_solve_row(s))
        summary = self.summary({**run, "status": status, "reason": reason})
        summary["events"] = self.events
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
        return summary


SUMMARY_EVENTS = 10  # drops, rejoins and departures named in the printed summary


def _fmt_num(v, digits=4) -> str:
    return "-" if v is None else f"{v:.{digits}g}"


def summary_text(s: dict, out_dir) -> str:
    """The per-agent table that `sim`, `plant` and `run` print."""
    lines = []
    print = lines.append  # noqa: A001
    r = s["run"]
    print(f"{r['mode']}: {r['steps']} steps, {r['sim_time_s']:.2f} s simulated in {r['wall_time_s']:.2f} s; "
          f"certified: {'yes' if r['certified'] else 'NO'}; fallbacks {r['fallbacks']}, late plans "
          f"{r['late_plans']}, missed commands {r['missed_commands']}, rejected messages {r['rejected_messages']}")
    for fact, what in (("left", "left the run"), ("dropped", "dropped for silence"), ("rejoined", "rejoined")):
        if r.get(fact):  # the first few: an overloaded run drops and takes back agents by the hundred
            events = r[fact]
            more = f", and {len(events) - SUMMARY_EVENTS} more (summary.json has them all)" \
                if len(events) > SUMMARY_EVENTS else ""
            print(f"{what} ({len(events)}): " + ", ".join(f"agent {e['agent']} at t = {e['t']:.2f} s"
                                                          for e in events[:SUMMARY_EVENTS]) + more)
    print(f"{'agent':>5} {'final |e|':>10} {'max |x-xbar|':>13} {'z_tilde':>8} {'/z_tilde':>8} {'/z_s':>6} "
          f"{'min dist':>9} {'max dist':>9} {'limit':>6} {'solve p50':>10} {'p95':>9}")
    for i, a in s["agents"].items():
        print(f"{i:>5} {_fmt_num(a['final_error']):>10} {_fmt_num(a['max_tube_deviation']):>13} {a['tube_radius']:>8.4f} "
              f"{_fmt_num(a.get('tube_ratio'), 3):>8} {_fmt_num(a.get('tube_ratio_sampled'), 3):>6} "
              f"{_fmt_num(a['min_neighbour_distance']):>9} {_fmt_num(a['max_neighbour_distance']):>9} "
              f"{a['distance_limit']:>6.3g} {1e3 * (a['solve_time_median_s'] or 0):>8.3f}ms "
              f"{1e3 * (a['solve_time_p95_s'] or 0):>7.3f}ms")
    files = [f for f in ("trajectory.csv", "solves.csv", "summary.json", "run.rrd") if (Path(out_dir) / f).exists()]
    print(f"written to {out_dir}/ ({', '.join(files)})")
    return "\n".join(lines) + "\n"
