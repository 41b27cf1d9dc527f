"""CPU per feedback tick of every process of a realtime run, as a ratio to the bare Zenoh floor measured alongside.

    .venv/bin/python bench/bench_tick_cpu.py SCENARIO [--agents-per-process K] [--window 3] [--rounds 1] [--threads]

1. `tubempc run SCENARIO --clock realtime --rerun off`: once the plant's trajectory grows, the CPU time of every
   process (its threads' time on the CPU, from /proc/<pid>/task/*/schedstat, in ns) is sampled over `--window` s of the
   steady state; per tick = CPU / (window / h), h = delta / feedback_rate. Missed commands from summary.json.
2. The floor, in the same invocation and the same layout: a bare plant process that puts one message per tick
   (the size of `States`) and takes the answers, and as many bare responder processes as the run has agent
   processes, each answering in its Zenoh callback (peer mode, tcp on loopback, a full mesh like `run`'s).
Rounds alternate run and floor, so both see the same machine; only the ratios compare across machines.
agent/plant: with --compare, when the plant's code is the same in both trees, the plant of the same run is the
control: this ratio moves less with the machine's speed than either figure does. The two trees take turns at going
first in a round (in one series of two rounds each way, whichever ran first measured about a quarter cheaper,
whatever its code: BENCHMARKS.md, 2026-12-25), so compare an even number of rounds.
--rt P: both in SCHED_FIFO at P (the floor's processes through chrt, the run through `--rt-priority P`, its solvers
SCHED_OTHER): on a machine loaded by others, the feedback path then runs when its message comes.
--threads: the plant's and the median agent process's figure split by kind of thread (main, Zenoh's rx, tx,
net...; py: the Python threads, i.e. zenoh-python's callback threads and the solver pipe's reader), and the floor's
processes the same way.
"""
from __future__ import annotations

import argparse
import collections
import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def _kind(pid: int, tid: int, comm: str) -> str:
    """main, Zenoh's rx, tx, net, acc... (their names less the number), other Python threads as 'py'."""
    kind = "main" if tid == pid else comm.rstrip("0123456789").rstrip("-") or "?"
    return "py" if kind in ("python", "Thread", "tubempc-solver-reader") else kind


def _tasks(p) -> dict[int, tuple[str, float]]:
    """Every thread of a process: tid -> (kind, CPU seconds), from /proc/<pid>/task/<tid>/schedstat (nanoseconds on
    the CPU; /proc's stat counts 10 ms ticks, too coarse for a thread's few µs a tick), else psutil's times."""
    out = {}
    try:
        tids = os.listdir(f"/proc/{p.pid}/task")
    except OSError:
        tids = []
    for tid in tids:
        try:
            ns = int(Path(f"/proc/{p.pid}/task/{tid}/schedstat").read_text().split()[0])
            comm = Path(f"/proc/{p.pid}/task/{tid}/comm").read_text().strip()
        except (OSError, ValueError, IndexError):
            continue
        out[int(tid)] = (_kind(p.pid, int(tid), comm), ns / 1e9)
    if not out:  # no schedstat here (or the process is gone)
        try:
            t = p.cpu_times()
        except Exception:  # noqa: BLE001 - psutil.NoSuchProcess: left out of the sample
            return out
        out[p.pid] = ("main", t.user + t.system)
    return out


def sample(procs: dict[str, object], window: float, threads: bool = False) -> dict[str, float]:
    """CPU seconds each process spent over `window` s of wall time, summed over its threads alive at both ends
    (processes gone meanwhile are left out); threads: also "<name>/<thread kind>" for each of its kinds of thread."""
    c0 = {}
    for name, p in procs.items():
        c0[name] = _tasks(p)
    t0 = time.monotonic()
    time.sleep(window)
    wall = time.monotonic() - t0
    out = {}
    for name, p in procs.items():
        c1 = _tasks(p)
        both = [(c1[t][0], c1[t][1] - c0[name][t][1]) for t in c1 if t in c0[name]]
        if not both:
            continue
        out[name] = sum(v for _, v in both) * window / wall
        if threads:
            for kind, v in both:
                out[f"{name}/{kind}"] = out.get(f"{name}/{kind}", 0.0) + v * window / wall
    return out


def classify(launcher) -> dict[str, object]:
    """The run's processes by role: plant, agent <ids>, solver <ids> (an agent process's forked children)."""
    out = {}
    for ch in launcher.children():
        cmd = ch.cmdline()
        if "plant" in cmd:
            out["plant"] = ch
        elif "agent" in cmd:
            ids = cmd[cmd.index("--id") + 1]
            out[f"agent {ids}"] = ch
            for k, g in enumerate(ch.children()):
                out[f"solver {ids}" + (f".{k}" if k else "")] = g
    return out


@contextlib.contextmanager
def realtime_run(cmd: list[str], cwd, out: str, agents: int = 12):
    """`tubempc run` (cmd) started and yielded as (process, result) once its trajectory holds about 30 ticks of its
    `agents` (tick 0's rows are written before the loop runs: with 100 agents they alone are 90 kB), past the
    start's transient; after the block it runs to its end and result["run"] is its summary's run section. Killed
    if it still runs however the block ends."""
    p = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    result: dict = {}
    tail: collections.deque = collections.deque(maxlen=20)  # its stderr read as it comes: a full pipe would stall the
    reader = threading.Thread(target=lambda: tail.extend(p.stderr), daemon=True)  # run (its logs block on it)
    reader.start()
    try:
        traj = Path(out) / "trajectory.csv"
        deadline = time.monotonic() + 300
        least = max(20000, 30 * agents * 300)  # a row is 250-350 bytes
        while (not traj.exists() or traj.stat().st_size < least) and p.poll() is None:
            if time.monotonic() > deadline:
                raise RuntimeError("the run did not start within 300 s")
            time.sleep(0.05)
        if p.poll() is not None:
            reader.join(timeout=10)
            raise RuntimeError(f"the run ended before its steady state: {tail[-1].strip() if tail else p.returncode}")
        time.sleep(0.5)  # past the start's transient
        yield p, result
        p.wait(timeout=600)
        reader.join(timeout=10)
        if p.returncode != 0:
            raise RuntimeError(f"run failed: {tail[-1].strip() if tail else p.returncode}")
        result["run"] = json.loads((Path(out) / "summary.json").read_text())["run"]
    finally:
        if p.poll() is None:
            p.terminate()  # `run` stops its processes on SIGTERM; a SIGKILL would leave them behind
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def measure_run(scenario: str, per_process: int, window: float, h: float, extra: list[str],
                repo: Path = ROOT, threads: bool = False, agents: int = 12) -> dict:
    """`repo`: the checkout whose `tubempc run` is measured (its own .venv), e.g. an earlier commit's."""
    import psutil
    py = repo / ".venv" / "bin" / "python" if repo != ROOT else Path(sys.executable)
    with tempfile.TemporaryDirectory() as out:
        cmd = [str(py), "-m", "tubempc.cli", "run", str(Path(scenario).resolve()), "--out", out, "--rerun", "off",
               "--clock", "realtime", "--agents-per-process", str(per_process), *extra]
        with realtime_run(cmd, repo, out, agents) as (p, result):
            cpu = sample(classify(psutil.Process(p.pid)), window, threads)
    s = result["run"]
    ticks = window / h
    return {"us": {k: 1e6 * v / ticks for k, v in cpu.items()}, "missed": s["missed_commands"],
            "candidates": s["candidates"], "p99": s["latency_p99_s"]}


# ---------------------------------------------------------------- the floor: bare Zenoh processes
def floor_plant(endpoint: str, connect: list[str], responders: int, h: float, size: int, seconds: float) -> None:
    import threading
    from tubempc.protocol.net import config, open_session, publisher
    s = open_session(config([endpoint], connect))
    got = [0]
    lock = threading.Lock()

    def on_answer(sample):
        with lock:
            got[0] += 1
    sub = s.declare_subscriber("floor/c/*", on_answer)
    pub = publisher(s, "floor/s", droppable=True)
    ready = s.liveliness().declare_subscriber("floor/alive/*", lambda _s: None, history=True)
    while len(list(s.liveliness().get("floor/alive/*", timeout=1.0))) < responders:
        time.sleep(0.1)
    time.sleep(0.5)
    payload = bytes(size)
    t_next = time.monotonic()
    end = t_next + seconds
    print("ticking", flush=True)
    while time.monotonic() < end:
        pub.put(payload)
        t_next += h
        time.sleep(max(t_next - time.monotonic(), 0.0))
    print(f"answers {got[0]}", flush=True)
    for d in (sub, pub, ready):
        d.undeclare()
    s.close()


def floor_responder(k: int, endpoint: str, connect: list[str], size: int) -> None:
    import threading
    from tubempc.protocol.net import config, open_session, publisher
    s = open_session(config([endpoint], connect))
    pub = publisher(s, f"floor/c/{k}", droppable=True)
    answer = bytes(size)
    last = [time.monotonic() + 60]  # leaves 2 s after the last state (or 60 s without any)

    def on_state(sample):
        sample.payload.to_bytes()
        pub.put(answer)
        last[0] = time.monotonic()
    sub = s.declare_subscriber("floor/s", on_state)
    tok = s.liveliness().declare_token(f"floor/alive/{k}")
    while time.monotonic() - last[0] < 2.0:
        time.sleep(0.5)
    for d in (tok, sub, pub):
        d.undeclare()
    s.close()


def measure_floor(responders: int, h: float, window: float, state_size: int, answer_size: int,
                  rt: int | None = None, threads: bool = False) -> dict:
    import psutil
    from tubempc.protocol.net import free_ports
    ports = free_ports(responders + 1)
    eps = [f"tcp/127.0.0.1:{p}" for p in ports]
    me = (["chrt", "-f", str(rt)] if rt else []) + [sys.executable, __file__]
    seconds = window + 3.0
    procs = {"plant": subprocess.Popen(me + ["--floor-plant", eps[0], str(responders), str(h), str(state_size),
                                             str(seconds)], stdout=subprocess.PIPE, text=True)}
    for k in range(1, responders + 1):
        procs[f"responder {k}"] = subprocess.Popen(me + ["--floor-responder", str(k), str(answer_size), *eps[:k + 1]])
    try:
        plant = procs["plant"]
        line = plant.stdout.readline()
        if line.strip() != "ticking":
            raise RuntimeError("the floor plant did not start")
        time.sleep(1.0)
        cpu = sample({k: psutil.Process(p.pid) for k, p in procs.items()}, window, threads)
        answers = plant.stdout.readline()
        plant.wait(timeout=60)
    finally:
        for p in procs.values():
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    ticks = window / h
    us = {k: 1e6 * v / ticks for k, v in cpu.items()}
    whole = {k: v for k, v in us.items() if "/" not in k}
    kinds: dict = {}  # "plant" / "responder" -> {thread kind: us a tick} (the responders' median of each kind)
    for k, v in us.items():
        if "/" in k:
            who, kind = k.split("/")
            kinds.setdefault("plant" if who == "plant" else "responder", {}).setdefault(kind, []).append(v)
    return {"plant": whole["plant"], "responder": statistics.median(v for k, v in whole.items() if k != "plant"),
            "answers": answers.strip(), "kinds": {w: {k: statistics.median(v) for k, v in d.items()}
                                                 for w, d in kinds.items()}}


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--floor-plant":
        ep, n, h, size, secs = sys.argv[2:7]
        return floor_plant(ep, [], int(n), float(h), int(size), float(secs))
    if len(sys.argv) > 1 and sys.argv[1] == "--floor-responder":
        k, size, *eps = sys.argv[2:]
        return floor_responder(int(k), eps[-1], eps[:-1], int(size))
    ap = argparse.ArgumentParser()
    ap.add_argument("scenario")
    ap.add_argument("--agents-per-process", default="1", help="K, or auto (as `tubempc run` picks it)")
    ap.add_argument("--window", type=float, default=3.0)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--run-args", default="", help="extra arguments for `tubempc run`")
    ap.add_argument("--rt", type=int, default=None, metavar="P", help="floor and run in SCHED_FIFO at P")
    ap.add_argument("--threads", action="store_true",
                    help="also the plant's and the median agent process's CPU per tick by kind of thread")
    ap.add_argument("--compare", type=Path, default=None, metavar="DIR",
                    help="also measure DIR's `tubempc run` (a checkout with its own .venv) in each round")
    args = ap.parse_args()
    from tubempc.launcher import auto_per_process, groups
    from tubempc.problem.scenario import load
    scn = load(args.scenario)
    args.agents_per_process = auto_per_process(len(scn.ids), os.cpu_count()) if args.agents_per_process == "auto" \
        else int(args.agents_per_process)
    h = scn.delta / scn.feedback_rate
    nproc = len(groups(scn.ids, args.agents_per_process))
    n_total = sum(a.n for a in scn.agents)
    m_max = max(a.m for a in scn.agents)
    print(f"{args.scenario}: {len(scn.ids)} agents in {nproc} agent process(es), h = {1e3 * h:g} ms, "
          f"window {args.window:g} s, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}"
          + (f", SCHED_FIFO {args.rt}" if args.rt else ""))
    print("round  what      plant us  agent proc us (median / max)  solver us  missed  cand.  |  floor plant us  "
          "floor responder us  |  plant/floor  agent/floor  agent/plant")
    from warm import build
    ra = args.run_args.split()
    solver = ra[ra.index("--solver") + 1] if "--solver" in ra[:-1] else None
    for repo in [ROOT] + ([args.compare.resolve()] if args.compare else []):
        build(args.scenario, repo, repo / ".venv" / "bin" / "python" if repo != ROOT else None, solver)
    for r in range(args.rounds):
        fl = measure_floor(nproc, h, args.window, 8 * n_total + 40, 24 * m_max * args.agents_per_process + 40, args.rt,
                           args.threads)
        for who, kinds in sorted(fl.get("kinds", {}).items()):
            print(f"{r:>5}  floor {who}: " + ", ".join(f"{k} {v:.0f}" for k, v in sorted(kinds.items(),
                                                                                  key=lambda kv: -kv[1])), flush=True)
        extra = args.run_args.split() + (["--rt-priority", str(args.rt)] if args.rt else [])
        trees = [("this", ROOT)] + ([(args.compare.name, args.compare.resolve())] if args.compare else [])
        for what, repo in trees if r % 2 == 0 else trees[::-1]:  # each tree first in every other round
            try:
                run = measure_run(args.scenario, args.agents_per_process, args.window, h, extra, repo, args.threads,
                                  len(scn.ids))
            except RuntimeError as exc:
                print(f"{r:>5}  {what:<8}  {exc}", flush=True)
                continue
            us = {k: v for k, v in run["us"].items() if "/" not in k}
            ag = [v for k, v in us.items() if k.startswith("agent")]
            sv = [v for k, v in us.items() if k.startswith("solver")]
            print(f"{r:>5}  {what:<8}{us.get('plant', float('nan')):>9.0f}  {statistics.median(ag):>13.0f} / "
                  f"{max(ag):>6.0f}          {statistics.median(sv) if sv else 0:>8.0f}  {run['missed']:>6}  "
                  f"{run['candidates']:>5}  |  {fl['plant']:>14.0f}  {fl['responder']:>18.0f}  |  "
                  f"{us.get('plant', float('nan')) / fl['plant']:>11.2f}  "
                  f"{statistics.median(ag) / fl['responder']:>11.2f}  "
                  f"{statistics.median(ag) / us.get('plant', float('nan')):>11.3f}   (floor {fl['answers']}, "
                  f"p99 {1e3 * run['p99']:.1f} ms)", flush=True)
            if args.threads:
                med = sorted((v, k) for k, v in us.items() if k.startswith("agent"))[len(ag) // 2][1]
                for who in ("plant", med):
                    kinds = sorted(((v, k.split("/")[1]) for k, v in run["us"].items() if k.startswith(who + "/")),
                                   reverse=True)
                    print(f"{'':>15}{who}: " + ", ".join(f"{k} {v:.0f}" for v, k in kinds), flush=True)


if __name__ == "__main__":
    main()
