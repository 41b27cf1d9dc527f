"""Encode and decode time of typical messages, optionally beside a baseline copy of the protocol package.

    .venv/bin/python bench/bench_codec.py [--repeat 20000] [--baseline DIR]

Messages: a Plan with N = 20, n = m = 2; a State with n = 2; a Command with n = m = 2 and its SolveInfo.
Decoding passes expect, key_agent_id and after, as the agent and plant processes do. Each call is timed
on its own with perf_counter_ns (included: timing an empty lambda this way gives a median of 0.16 us);
versions and messages are interleaved call by call so that machine noise falls on all of them alike.
``--baseline DIR`` loads the protocol package in DIR (e.g. an old commit's ``protocol/``, from
``git archive <commit> protocol | tar -x -C /tmp/base``) under another module name and measures it in
the same process.
"""
from __future__ import annotations

import argparse
import itertools
import dataclasses
import importlib.util
import statistics
import sys
import time
from pathlib import Path
from types import ModuleType

import numpy as np

import tubempc.protocol as current


def load_package(path: Path, name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path / "__init__.py", submodule_search_locations=[str(path)])
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def build(cls: type, **values: object) -> object:
    """An instance of cls from the values of the fields it has (versions differ in their fields)."""
    names = {f.name for f in dataclasses.fields(cls)}
    return cls(**{k: v for k, v in values.items() if k in names})


def messages(p: ModuleType) -> dict[str, tuple[object, dict[str, object]]]:
    """name -> (message, decode keyword arguments)."""
    rng = np.random.default_rng(0)
    N, n, m = 20, 2, 2
    solve = build(p.SolveInfo, step=40, status="Solve_Succeeded", iterations=1, solve_time_s=0.0004,
                  fallback=False, late_plans=0, rejected=0)
    plan = build(p.Plan, agent_id=2, step=40, t=4.0, delta=0.1, z_tilde=0.3,
                 x_bar=rng.standard_normal((N + 1, n)), u_bar=rng.standard_normal((N, m)), solve=solve)
    state = build(p.State, agent_id=2, tick=400, t=4.0, x=rng.standard_normal(n))
    cmd = build(p.Command, agent_id=2, tick=400, u=rng.standard_normal(m), x_bar=rng.standard_normal(n),
                u_bar=rng.standard_normal(m), solve=solve)
    return {
        "Plan": (plan, {"expect": p.Plan, "key_agent_id": 2, "after": 39}),
        "State": (state, {"expect": p.State, "key_agent_id": 2, "after": 399}),
        "Command": (cmd, {"expect": p.Command, "key_agent_id": 2, "after": 399}),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=20000, help="timed calls per message, operation and version")
    ap.add_argument("--baseline", type=Path, help="folder of a protocol package to measure beside the current one")
    args = ap.parse_args()

    versions = {"current": current}
    if args.baseline is not None:
        versions = {"baseline": load_package(args.baseline.resolve(), "baseline_protocol"), **versions}
    cases = []  # (version, message name, operation, callable)
    for vname, p in versions.items():
        for mname, (msg, kw) in messages(p).items():
            data = p.encode(msg)
            assert p.decode(data, **kw) == msg
            cases.append((vname, mname, "encode", len(data), lambda p=p, msg=msg: p.encode(msg)))
            copies = [bytes(bytearray(data)) for _ in range(2)]  # alternate: decode's one-payload memo never hits
            cases.append((vname, mname, "decode", len(data),
                          lambda p=p, nxt=itertools.cycle(copies).__next__, kw=kw: p.decode(nxt(), **kw)))

    clock = time.perf_counter_ns
    times: list[list[int]] = [[] for _ in cases]
    for _ in range(200):  # warm-up
        for fn in (c[4] for c in cases):
            fn()
    for _ in range(args.repeat):
        for i, case in enumerate(cases):
            fn = case[4]
            t0 = clock()
            fn()
            times[i].append(clock() - t0)

    print(f"{args.repeat} calls each; microseconds per call")
    print("| message | bytes | operation | version | median | p95 |")
    print("|---|---|---|---|---|---|")
    order = sorted(range(len(cases)), key=lambda i: (["Plan", "State", "Command"].index(cases[i][1]),
                                                     cases[i][2] == "encode", cases[i][0] != "baseline"))
    for i in order:
        vname, mname, op, size, _ = cases[i]
        q = statistics.quantiles(times[i], n=20)
        print(f"| {mname} | {size} | {op} | {vname} | {statistics.median(times[i]) / 1e3:.1f} | {q[18] / 1e3:.1f} |")


if __name__ == "__main__":
    main()
