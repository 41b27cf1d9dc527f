"""The Python of one feedback tick in an agent process, without Zenoh: a States payload in, a Commands payload out.

    .venv/bin/python bench/bench_feedback_path.py [SCENARIO] [--agents-per-process K] [--repeat 7] [--cold MB]

The scenario runs on the in-memory bus of the tests (real sessions, controllers and solvers) until its agents are
running; then, for each of `--repeat` rounds, every hosted session takes the same tick's States and answers it, in
three ways, alternating: "full", what the host's `_route` does (`receive_message`, `respond`, and one Commands for
them by `commands_message`), "quick", `quick_commands` in Python (the common tick by template, in Python floats,
the same bytes), and "c", what agents/process.py does first (`quick_commands` by agents/tick.c, where a C compiler
is). Prints the minimum and median CPU µs (thread_time) per tick over the
rounds for each: the part of a tick's CPU that is this project's Python, the rest being Zenoh's delivery
(bench_tick_cpu.py's floor).
"""
from __future__ import annotations

import argparse
import inspect
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import numpy as np  # noqa: E402

from harness.bus import RUN, on_bus, short  # noqa: E402
from tubempc.agents.session import commands_message  # noqa: E402
from tubempc.problem.scenario import load  # noqa: E402
from tubempc.problem.tube import design  # noqa: E402
from tubempc.protocol import keys  # noqa: E402
from tubempc.protocol.codec import encode  # noqa: E402
from tubempc.protocol.messages import States  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenario", nargs="?", default=str(ROOT / "scenarios" / "paper.toml"))
    ap.add_argument("--agents-per-process", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--ticks", type=int, default=2000)
    ap.add_argument("--cold", type=float, default=0.0, metavar="MB",
                    help="before each tick, touch MB of other memory and sleep 2 ms (what the other processes of a "
                         "run do to the caches between two ticks); each tick timed alone")
    args = ap.parse_args()
    scn = short(load(args.scenario), steps=3)
    bus, plant, peers = on_bus(scn, design(scn))
    while not all(p.s.phase == "running" and p.s.ctrl.has_plan(1) for p in peers.values()):
        if not bus.step():
            bus.now += 0.001
    hosted = [peers[i].s for i in scn.ids[:args.agents_per_process]]
    rate = scn.feedback_rate
    x = np.concatenate([a.x0 for a in scn.agents])
    key = keys.states(RUN)
    payloads = [encode(States(tick=rate, t=scn.delta, x=x + 1e-9 * k, run_id=hosted[0].run_id))
                for k in range(args.ticks)]
    templates: dict = {}  # the host's (AgentHost.templates)
    junk = np.zeros(int(args.cold * 2**20) // 8)
    with_templates = (templates,) if "templates" in inspect.signature(commands_message).parameters else ()  # older trees
    try:
        from tubempc.agents.session import quick_commands
    except ImportError:  # older trees
        quick_commands = None
    ids = [s.id for s in hosted]
    try:
        from tubempc.agents import tick as c_tick
        tk = c_tick.make()
    except ImportError:  # older trees
        tk = None

    def full(data):
        for s in hosted:
            s.receive_message(key, data, 0.0)
        answers = [a for s in hosted for a in s.respond(0.0)]
        return commands_message(answers, ids, *with_templates)[0].data

    def quick(data, tk=None):
        out = quick_commands(hosted, ids, data, templates, *((tk,) if tk is not None else ()))
        if out is None:
            raise RuntimeError("the common tick gave way")
        return out[0].data

    def in_c(data):
        return quick(data, tk)

    for s in hosted:
        s.last_tick = rate - 1
    first = full(payloads[0])
    for s in hosted:
        s.last_tick = rate - 1
    if quick_commands is not None and quick(payloads[0]) != first:
        raise RuntimeError("quick_commands and the full path differ")
    for s in hosted:
        s.last_tick = rate - 1
    if tk is not None and in_c(payloads[0]) != first:
        raise RuntimeError("the C tick and the full path differ")
    paths = {"full": full} | ({"quick": quick} if quick_commands is not None else {}) | (
        {"c": in_c} if tk is not None else {})
    per_tick: dict[str, list[float]] = {name: [] for name in paths}
    for _ in range(args.repeat):
        for name, path in paths.items():
            t0, cold = time.thread_time(), 0.0  # CPU time: the machine may be shared
            for data in payloads:
                for s in hosted:
                    s.last_tick = rate - 1  # every payload is the first tick of step 1 again
                if junk.size:
                    junk += 1.0
                    time.sleep(0.002)
                    c0 = time.thread_time()
                path(data)
                if junk.size:
                    cold += time.thread_time() - c0
            per_tick[name].append((cold if junk.size else time.thread_time() - t0) / len(payloads))
    print(f"{args.scenario}, {len(hosted)} agent(s) per process ({args.repeat} rounds of {args.ticks} ticks"
          + (f", {args.cold:g} MB touched before each" if args.cold else "") + "): the feedback path's Python per tick")
    for name, v in per_tick.items():
        print(f"  {name:>5}: min {1e6 * min(v):7.1f} µs, median {1e6 * statistics.median(v):7.1f} µs")


if __name__ == "__main__":
    main()
