"""Cost of parsing a commands key (protocol.keys.ids_of_cmds): a crafted 100-range key (B12) and a normal one.

    python bench/bench_cmds_keys.py [--rev REV]

--rev REV also times protocol/keys.py as it was at git revision REV (e.g. db24ad4, before issue 23), side by
side; its crafted key is timed once (it took seconds there).  Median and p95 over repeated calls.
"""
from __future__ import annotations

import argparse
import statistics
import subprocess
import time
import types

from tubempc.protocol import keys

CRAFTED = "tubempc/t/cmds/" + "_".join(f"{200002 * k + 1}-{200002 * k + 100001}" for k in range(100))
NORMAL = "tubempc/t/cmds/1-25"
ROSTER = set(range(1, 101))


def times(f, n: int) -> tuple[float, float]:
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        try:
            f()
        except Exception:  # noqa: BLE001 - a refused key is what is timed
            pass
        out.append(time.perf_counter() - t0)
    out.sort()
    return statistics.median(out), out[int(0.95 * (len(out) - 1))]


def old_keys(rev: str):
    src = subprocess.run(["git", "show", f"{rev}:protocol/keys.py"], capture_output=True, text=True, check=True).stdout
    mod = types.ModuleType("keys_at_" + rev)
    exec(src.replace("from .codec import", "from tubempc.protocol.codec import"), mod.__dict__)
    return mod


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rev", default=None)
    args = ap.parse_args()
    print(f"crafted key: {len(CRAFTED)} characters")
    rows = [("now", lambda k: keys.ids_of_cmds(k, ROSTER), 2000)]
    if args.rev:
        old = old_keys(args.rev)
        rows.append((args.rev, old.ids_of_cmds, 1))
    for name, f, n in rows:
        c50, c95 = times(lambda: f(CRAFTED), n)
        k50, k95 = times(lambda: f(NORMAL), 20000)
        print(f"{name:>8}: crafted median {c50 * 1e6:10.1f} us p95 {c95 * 1e6:10.1f} us | 1-25: median "
              f"{k50 * 1e6:6.2f} us p95 {k95 * 1e6:6.2f} us")


if __name__ == "__main__":
    main()
