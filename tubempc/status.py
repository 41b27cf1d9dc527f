"""The live status line of `sim`, `run` and `plant`: ticks against the total, sim time and the run's counters.

Drawn by tqdm on stderr, only when stdout and stderr are both terminals (a log file gets the final summary alone,
which is unchanged), and cleared when the run ends. `update` is called on every feedback tick of the plant: it
reads the clock and returns, and only every 1/HZ s does it read `fields()` (data the session already has) and
redraw.
"""
from __future__ import annotations

import sys
import time
from typing import Callable, TextIO

HZ = 4.0  # redraws per second, at most
DELAY_S = 1.0  # nothing is drawn for a run shorter than this


def on_terminal(stream: TextIO) -> bool:
    return all(hasattr(s, "isatty") and s.isatty() for s in (sys.stdout, stream))


class Status:
    """A tqdm line `label  42%|####  | 420/1000 [00:03<00:04] t=4.20 s, missed 0, ...`."""

    def __init__(self, total: int, label: str, fields: Callable[[], str] | None = None,
                 stream: TextIO | None = None):
        stream = stream or sys.stderr
        self.fields, self.next_draw = fields, time.monotonic() + DELAY_S
        self.bar = None
        if on_terminal(stream):
            from tqdm import tqdm
            self.bar = tqdm(total=total, desc=label, file=stream, unit="tick", leave=False, dynamic_ncols=True,
                            mininterval=1 / HZ, delay=DELAY_S)

    def update(self, done: int) -> None:
        if self.bar is None:
            return
        now = time.monotonic()
        if now < self.next_draw:
            return
        self.next_draw = now + 1 / HZ
        if self.fields:
            self.bar.set_postfix_str(self.fields(), refresh=False)
        self.bar.update(done - self.bar.n)  # draws (at most every 1/HZ s) and notes that it drew, for close()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def plant_fields(plant) -> Callable[[], str]:
    """The plant's line: sim time, missed commands, candidates, command latency p99 (the last 1000 ticks' worth),
    agents lost and rejected messages (what the session has counted so far)."""
    import numpy as np
    ps, c = plant.session, plant.rec.counters

    def fields() -> str:
        lat = ps.stats.latency[-1000 * max(len(ps.ids), 1):]
        p99 = f"{1e3 * float(np.percentile(lat, 99)):.1f} ms" if lat else "-"
        rejected = ps.stats.rejected_total()
        return (f"t={plant.world.t:.2f} s, missed {c['missed_commands']}, candidates {c['candidates']}, "
                f"latency p99 {p99}, lost {len(ps.lost)}, rejected {rejected}")
    return fields


def sim_fields(world, recorder) -> Callable[[], str]:
    """The in-process loop's line: sim time, candidates and fallbacks."""
    c = recorder.counters
    return lambda: f"t={world.t:.2f} s, candidates {c['candidates']}, fallbacks {c['fallbacks']}"
