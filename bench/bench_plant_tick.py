"""The plant's own cost per feedback tick, and `tubempc sim`'s loop against its solves.

    .venv/bin/python bench/bench_plant_tick.py session SCENARIO [--ticks 500] [--per-process K]
    .venv/bin/python bench/bench_plant_tick.py realtime SCENARIO [--window 3]
    .venv/bin/python bench/bench_plant_tick.py sim SCENARIO [--steps S]
    .venv/bin/python bench/bench_plant_tick.py loop SCENARIO [--steps S] [--rounds R] [--against PYTHON]

session   the PlantSession (world, recorder, bookkeeping) driven without Zenoh, on a virtual realtime clock: per
          tick the States it publishes are encoded, each agent process's Commands (and, at every sampling
          instant, each agent's Plan with its solve record) go in as the bytes the agents would send, and the
          CSV files are streamed to a temporary directory as the plant process does.  Prints the median and p95
          CPU time of a tick, and of its parts.  This is the Python a plant process adds to the Zenoh floor.
realtime  `tubempc run SCENARIO --clock realtime --rerun off`, one process per agent: the plant's CPU time
          (user + system, all threads, /proc/<pid>/stat) over `--window` s once its trajectory grows,
          per tick = CPU / (window / h).  Missed commands from summary.json.
sim       the in-process closed loop: ms per step of the loop and the sum of its solves' own times (solves.csv),
          and their ratio (the target of issue 18: <= 1.5).
loop      the same closed loop (`tubempc.sim.closed_loop`, libraries from the cache) timed step by step, each
          round in a fresh process: per round the loop / solves ratio, ms per step, and the median and p95 of the
          steps' wall times and of their solves'.  --against PYTHON alternates with another tree's interpreter (its
          own venv, e.g. a checkout of the commit before), round by round, in the same invocation.
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if sys.argv[1:2] != ["loop-child"]:  # the child imports the tubempc of its own interpreter's tree
    sys.path.insert(0, str(ROOT))


def _pct(v: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(v), q))


# ---------------------------------------------------------------- session: the plant's Python, no Zenoh
def bench_session(path: str, ticks: int, per_process: int) -> None:
    from tubempc.launcher import groups
    from tubempc.plant.session import PlantSession
    from tubempc.problem.scenario import load
    from tubempc.problem.tube import design as make_design
    from tubempc.protocol import keys
    from tubempc.protocol.actions import Publish
    from tubempc.protocol.codec import encode
    from tubempc.protocol.messages import Commands, Plan, Ready, SolveInfo

    scn = load(path)
    d = make_design(scn)
    ticks = min(ticks, scn.steps * scn.feedback_rate - 1)
    run, rid = "bench", 7
    ps = PlantSession(scn, d, run, clock="realtime", run_id=rid)
    h = ps.world.h
    now = 0.0
    ps.start(now)
    ps.receive_replies([], now)
    for i in scn.ids:
        ps.receive_liveliness(keys.agent_alive(run, i), True, now)
        ps.receive_message(keys.ready(run, i), encode(Ready(agent_id=i, neighbours=d.agents[i].neighbours,
                                                            run_id=rid)), now)
    procs = groups(scn.ids, per_process)
    spec = {a.id: a for a in scn.agents}
    N = round(scn.horizon / scn.delta)
    tmp = tempfile.TemporaryDirectory()
    parts: dict[str, list[float]] = {"tick": [], "commands": [], "plans": [], "advance": [], "flush": []}
    clock = time.process_time
    out = ps.advance(now)  # every agent is ready: tick 0's states go out
    ps.rec.stream(tmp.name)
    for k in range(ticks):
        if not any(isinstance(a, Publish) and a.key == keys.states(run) for a in out):
            raise RuntimeError(f"tick {k}: the plant published no states ({ps.phase})")
        plans, cmds = [], []  # what the agents send, encoded before the clock runs
        if k % scn.feedback_rate == 0:  # every agent's plan of the next instant, with its solve (at tick 0 plans
            # 0 and 1: the realtime clock starts once the step-1 plans are in, PlantSession._first_plans_in)
            j = k // scn.feedback_rate
            for i, step in [(i, s) for s in ((0, 1) if k == 0 else (j + 1,)) if s <= scn.steps for i in scn.ids]:
                a = spec[i]
                p = Plan(agent_id=i, step=step, t=step * scn.delta, z_tilde=d.agents[i].z_tilde,
                         x_bar=np.zeros((N + 1, a.n)), u_bar=np.zeros((N, a.m)), run_id=rid,
                         solve=SolveInfo(step=step, status="Solve_Succeeded", iterations=3, solve_time_s=1e-3,
                                         fallback=False, late_plans=0, rejected=0, solver="sqpmethod",
                                         attempt_times_s=(1e-3,)))
                plans.append((keys.plan(run, i), encode(p)))
        for ids in procs:
            n = sum(spec[i].n for i in ids)
            m = sum(spec[i].m for i in ids)
            cmds.append((keys.cmds(run, ids), encode(Commands(tick=k, ids=tuple(ids), u=np.zeros(m),
                                                              x_bar=np.zeros(n), u_bar=np.zeros(m), run_id=rid))))
        c1 = clock()
        for key, data in plans:
            ps.receive_message(key, data, now)
        c2 = clock()
        for key, data in cmds:
            ps.receive_message(key, data, now)
        c3 = clock()
        if ps.t0 is not None:
            now = ps.t0 + (k + 1) * h  # the next tick's wall time (tick 0 sets t0)
        out = ps.advance(now)  # the tick completes: record, step the world, the next states out
        c4 = clock()
        if k % scn.feedback_rate == scn.feedback_rate // 2:
            ps.rec.flush()  # as the plant process: a block per sampling period, halfway through it
        c5 = clock()
        c0 = c1
        if k:  # tick 0 holds the first solves
            for name, a, b in (("tick", c0, c5), ("plans", c1, c2), ("commands", c2, c3), ("advance", c3, c4),
                               ("flush", c4, c5)):
                parts[name].append(1e6 * (b - a))
        if ps.phase == "done":
            raise RuntimeError(f"the session ended at tick {k}: {out}")
    if ps.rec.counters["missed_commands"]:
        raise RuntimeError(f"{ps.rec.counters['missed_commands']} commands missed: the driver is wrong")
    tmp.cleanup()
    print(f"{path}: {len(scn.ids)} agents in {len(procs)} process(es), {ticks} ticks, clock realtime (virtual), "
          f"load average {os.getloadavg()[0]:.2f}")
    total = sum(parts["tick"])
    for name, v in parts.items():
        print(f"  {name:>9}: median {statistics.median(v):8.1f} us  p95 {_pct(v, 95):8.1f} us  "
              f"mean {statistics.fmean(v):8.1f} us  ({100 * sum(v) / total:5.1f} %)")


# ---------------------------------------------------------------- realtime: the plant process's CPU
def _cpu_s(pid: int) -> float:
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime (fields 14, 15)


def _rows(path: Path) -> int:
    with open(path, "rb") as fh:
        return sum(chunk.count(b"\n") for chunk in iter(lambda: fh.read(1 << 20), b""))


def bench_realtime(path: str, window: float) -> None:
    import psutil
    from bench_tick_cpu import realtime_run
    from tubempc.problem.scenario import load
    scn = load(path)
    h = scn.delta / scn.feedback_rate
    with tempfile.TemporaryDirectory() as out:
        cmd = [sys.executable, "-m", "tubempc.cli", "run", str(Path(path).resolve()), "--out", out, "--rerun", "off",
               "--clock", "realtime"]
        # cwd: the temporary directory, so that PYTHONPATH may name another tree (a before/after comparison)
        with realtime_run(cmd, out, out, len(scn.ids)) as (p, result):
            plant = next(c for c in psutil.Process(p.pid).children() if "plant" in c.cmdline())
            traj = Path(out) / "trajectory.csv"
            c0, t0, r0 = _cpu_s(plant.pid), time.monotonic(), _rows(traj)
            time.sleep(window)
            c1, t1, r1 = _cpu_s(plant.pid), time.monotonic(), _rows(traj)
    s = result["run"]
    us = 1e6 * (c1 - c0) / ((t1 - t0) / h)
    done = (r1 - r0) / len(scn.ids)  # ticks recorded meanwhile (to within a flush block)
    print(f"{path}: plant {us:.0f} us of CPU per tick over {t1 - t0:.1f} s ({done:.0f} ticks recorded of "
          f"{(t1 - t0) / h:.0f}: {1e6 * (c1 - c0) / max(done, 1):.0f} us per tick done); "
          f"missed {s['missed_commands']}, candidates {s['candidates']}, "
          f"latency p50 {1e3 * s['latency_p50_s']:.1f} ms; load average {os.getloadavg()[0]:.2f}")


# ---------------------------------------------------------------- sim: loop against its solves
def bench_sim(path: str, steps: int | None) -> None:
    from tubempc.problem.scenario import load
    src = Path(path).read_text()
    with tempfile.TemporaryDirectory() as out:
        if steps is not None:
            scn = load(path)
            dur = steps * scn.delta
            lines = [f"duration = {dur!r}" if ln.strip().startswith("duration") else ln for ln in src.splitlines()]
            path = str(Path(out) / Path(path).name)
            Path(path).write_text("\n".join(lines) + "\n")
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "tubempc.cli", "sim", str(Path(path).resolve()), "--out", out,
                            "--rerun", "off"], cwd=out, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if r.returncode != 0:
            raise RuntimeError(r.stderr.strip().splitlines()[-1] if r.stderr.strip() else str(r.returncode))
        s = json.loads((Path(out) / "summary.json").read_text())["run"]
        with open(Path(out) / "solves.csv") as fh:
            solve = sum(float(row["solve_time_s"]) for row in csv.DictReader(fh))
    loop = s["wall_time_s"]
    n = s["steps"] + 1
    print(f"{path}: sim {1e3 * loop / n:.1f} ms per step ({n} steps), solves {1e3 * solve / n:.1f} ms per step, "
          f"loop / solves = {loop / solve:.2f}; process wall {wall:.1f} s; load average {os.getloadavg()[0]:.2f}")


# ---------------------------------------------------------------- loop: step by step, against another tree
def loop_child(path: str, steps: int | None) -> None:
    """One timed closed loop in this process; prints JSON: each step's wall time and its solves' sum."""
    import dataclasses
    from tubempc.agents.controller import in_process
    from tubempc.plant.recorder import Recorder
    from tubempc.plant.world import World
    from tubempc.problem.scenario import load
    from tubempc.problem.tube import design
    from tubempc.sim import closed_loop
    scn = load(path)
    if steps is not None:
        scn = dataclasses.replace(scn, duration=steps * scn.delta)
    d = design(scn)
    ctrls = in_process(scn, d)
    world, rec = World(scn), Recorder(scn, d)
    stamps = np.zeros(world.ticks + 1)

    class Stamps:  # closed_loop's progress hook: called after every tick's record
        def update(self, tick: int) -> None:
            stamps[tick] = time.perf_counter()

    t0 = time.perf_counter()
    closed_loop(scn, d, ctrls, world, rec, None, Stamps())
    loop = time.perf_counter() - t0
    r = scn.feedback_rate
    ends = stamps[r - 1::r].tolist() + [stamps[-1]]  # the last tick of each step (and the run's last tick)
    step_s = np.diff([t0] + ends).tolist()
    solve_s = [0.0] * len(step_s)
    for s in rec.solves:
        solve_s[s[1]] += s[5]
    import tubempc.sim
    print(json.dumps({"loop": loop, "step_s": step_s, "solve_s": solve_s, "tree": str(Path(tubempc.sim.__file__).parents[1])}))


def bench_loop(path: str, steps: int | None, rounds: int, against: str | None) -> None:
    trees = [("this", sys.executable)] + ([("against", against)] if against else [])
    got: dict[str, list[dict]] = {name: [] for name, _ in trees}
    for k in range(rounds):
        for name, py in (trees if k % 2 == 0 else trees[::-1]):  # alternating: neither always goes first
            cmd = [py, str(Path(__file__).resolve()), "loop-child", str(Path(path).resolve())]
            cmd += ["--steps", str(steps)] if steps is not None else []
            with tempfile.TemporaryDirectory() as cwd:
                r = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
            if r.returncode != 0:
                raise RuntimeError(f"{name}: {r.stderr.strip().splitlines()[-1] if r.stderr.strip() else r.returncode}")
            got[name].append(json.loads(r.stdout.strip().splitlines()[-1]))
    print(f"{path}: {rounds} rounds of {len(got['this'][0]['step_s'])} steps, alternating; "
          f"load average {os.getloadavg()[0]:.2f} at the end")
    for name, py in trees:
        res = got[name]
        ratios = [g["loop"] / sum(g["solve_s"]) for g in res]
        per = [1e3 * g["loop"] / len(g["step_s"]) for g in res]
        step = np.concatenate([g["step_s"] for g in res]) * 1e3
        sol = np.concatenate([g["solve_s"] for g in res]) * 1e3
        print(f"  {name:>7} ({res[0]['tree']}): loop / solves {', '.join(f'{x:.2f}' for x in ratios)} "
              f"(median {statistics.median(ratios):.2f}); ms per step {', '.join(f'{x:.1f}' for x in per)}; "
              f"step median {np.median(step):.2f} ms, p95 {_pct(step, 95):.2f} ms; "
              f"its solves median {np.median(sol):.2f} ms, p95 {_pct(sol, 95):.2f} ms")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("what", choices=["session", "realtime", "sim", "loop", "loop-child"])
    ap.add_argument("scenario")
    ap.add_argument("--ticks", type=int, default=500)
    ap.add_argument("--per-process", type=int, default=1)
    ap.add_argument("--window", type=float, default=3.0)
    ap.add_argument("--steps", type=int, default=None, help="sim, loop: shorten the run to this many steps")
    ap.add_argument("--rounds", type=int, default=3, help="loop: fresh processes per tree")
    ap.add_argument("--against", default=None, help="loop: another tree's Python, alternated with this one")
    a = ap.parse_args()
    if a.what == "loop":
        bench_loop(a.scenario, a.steps, a.rounds, a.against)
    elif a.what == "loop-child":
        loop_child(a.scenario, a.steps)
    elif a.what == "session":
        bench_session(a.scenario, a.ticks, a.per_process)
    elif a.what == "realtime":
        bench_realtime(a.scenario, a.window)
    else:
        bench_sim(a.scenario, a.steps)


if __name__ == "__main__":
    main()
