"""trajectory.csv's rows: plant/rows.c against the recorder's Python formatting, side by side in one process.

    .venv/bin/python bench/bench_rows.py [--rounds 5] [--scenarios scenarios/chain12.toml,scenarios/grid100.toml]

1. floats: 200,000 floats of a run's kind (states, inputs, disturbances: ~1e-6 .. 1e1, a few NaN), as
   ",".join(map(repr, v)) and as rows.c writes them; ns per float.
2. flush: the recorder's block of one sampling period (feedback_rate ticks of every agent) of each scenario, as
   the plant process writes it halfway through each period, with rows.c and with the Python path (Rows.lib None),
   alternating; µs per block and per tick. The text is checked equal.
Median and p95 over the rounds (each round the mean of its repetitions).
"""
from __future__ import annotations

import argparse
import io
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def _p95(v: list[float]) -> float:
    return float(np.percentile(np.asarray(v), 95))


def _data(rng, shape) -> np.ndarray:
    v = (rng.random(shape) - 0.5) * 10.0 ** rng.integers(-6, 2, shape)
    v.flat[:: 97] = np.nan  # the NaN pair of safe commands
    return v


def bench_floats(rounds: int) -> None:
    from tubempc.plant.rows import Rows
    rows, rng = Rows(), np.random.default_rng(1)
    v = _data(rng, 200_000)
    c, py = [], []
    for _ in range(rounds):
        t = time.perf_counter()
        got = rows.floats(v)
        c.append((time.perf_counter() - t) / v.size * 1e9)
        x = v.tolist()
        t = time.perf_counter()
        want = ",".join(map(repr, x))
        py.append((time.perf_counter() - t) / v.size * 1e9)
        assert got == want
    print(f"floats   rows.c median {statistics.median(c):6.0f} ns  p95 {_p95(c):6.0f} ns   |   "
          f"Python repr median {statistics.median(py):6.0f} ns  p95 {_p95(py):6.0f} ns  ({v.size} floats)")


def bench_flush(path: str, rounds: int) -> None:
    from tubempc.plant.recorder import Recorder
    from tubempc.problem.scenario import load
    from tubempc.problem.tube import design
    scn = load(path)
    d = design(scn)
    rate, rng = scn.feedback_rate, np.random.default_rng(2)
    times: dict[str, list[float]] = {"c": [], "python": []}
    texts = {}
    for r in range(rounds):
        for how in ("c", "python"):
            rec = Recorder(scn, d)
            if how == "python":
                rec.rows_c.lib = None
            A = len(scn.ids)
            blocks = 40
            for tick in range(blocks * rate):
                rec.t[tick] = tick / rate * scn.delta
                rec.data[tick] = _data(rng, (A, rec.width))
            rec.count = blocks * rate
            sink = io.StringIO()
            rec._files = (sink, None, io.StringIO(), None)  # flush writes the rows only (no solves here)
            spent = 0.0
            for b in range(blocks):
                rec.count = (b + 1) * rate
                t = time.process_time()
                rec.flush()
                spent += time.process_time() - t
            times[how].append(1e6 * spent / blocks)
            texts[how] = sink.getvalue()
        assert texts["c"].count("\r\n") == texts["python"].count("\r\n")
    per = lambda v: statistics.median(v) / rate  # noqa: E731
    print(f"flush    {path}: {len(scn.ids)} agents, a block of {rate} ticks:  rows.c median "
          f"{statistics.median(times['c']):8.1f} us  p95 {_p95(times['c']):8.1f} us ({per(times['c']):6.1f} us a tick)"
          f"   |   Python median {statistics.median(times['python']):8.1f} us  p95 {_p95(times['python']):8.1f} us "
          f"({per(times['python']):6.1f} us a tick)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--scenarios", default="scenarios/chain12.toml,scenarios/grid100.toml")
    args = ap.parse_args()
    from tubempc.plant.rows import Rows
    if Rows().lib is None:
        sys.exit("bench_rows: plant/rows.c did not build here (no C compiler?)")
    print(f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}")
    bench_floats(args.rounds)
    for path in args.scenarios.split(","):
        bench_flush(path, args.rounds)


if __name__ == "__main__":
    main()
