"""`--rerun save` for `tubempc sim` without waiting for Rerun's import.

Importing rerun and pyarrow takes about half a second, as long as the whole closed loop.  In save
mode nothing is shown during the run (the observer buffers everything until it closes anyway), so
the recording is made by a child process: it starts at once, imports Rerun and sets its observer up
(another ~0.3 s) while this process builds and runs the loop on the other core; the loop's calls are
kept here (plain data) and handed over at `close`, which returns once the child has written
`run.rrd`.  The child replays
the same calls, in the same order, into the same `RerunObserver`, so the recording is the one the
in-process observer would have written.

This module must not import rerun (nor tubempc.plant.rerun_log) in the parent.
"""
from __future__ import annotations

import errno
import json
import os
import pickle
import subprocess
import sys

import numpy as np


# Rerun's Rust log of its file sink (several lines on a full disk); the observer raises an OSError naming run.rrd
FILE_SINK_LOG = "re_log_encoding::rrd=off,re_sdk::recording_stream=off"
WRITE_FAILED = 3  # the child's exit code when run.rrd could not be written; the OSError on its stdout


def mute_file_sink_log() -> None:
    """Before Rerun is imported, in save mode (the file is its only sink, whose failures the observer reports)."""
    rust_log = os.environ.get("RUST_LOG")
    os.environ["RUST_LOG"] = f"{rust_log},{FILE_SINK_LOG}" if rust_log else f"warn,{FILE_SINK_LOG}"


def wants_deferred_save(mode_text: str) -> bool:
    """True for --rerun save, and for auto without a display (auto then means save)."""
    mode = mode_text.strip().lower()
    display = bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return mode == "save" or (mode == "auto" and not display)


class DeferredSave:
    """The observer interface of tubempc.sim (plan, tick, event, close), recorded for a child."""

    def __init__(self):
        """Start the child now: it imports Rerun until `begin` tells it what to record."""
        self._proc = subprocess.Popen([sys.executable, "-m", "tubempc.plant.rerun_child"], stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE)
        self._calls: list[tuple[str, tuple]] = []
        self.closed = False

    def begin(self, scn, design, out_dir, recording_id: str | None = None) -> "DeferredSave":
        self._send((scn, design, str(out_dir), recording_id))  # the child sets its observer up meanwhile
        return self

    def abandon(self) -> None:
        """No run after all (e.g. a bad scenario): the child stops without writing anything."""
        self.closed = True
        self._proc.kill()
        self._proc.wait()

    def _send(self, obj) -> None:
        try:
            pickle.dump(obj, self._proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
            self._proc.stdin.flush()
        except (BrokenPipeError, OSError):
            pass

    def plan(self, plan, solve=None) -> None:
        self._calls.append(("plan", (plan, solve)))

    def tick(self, tick: int, t: float, states: dict, outputs: dict) -> None:
        self._calls.append(("tick", (tick, t, {i: np.array(x) for i, x in states.items()}, dict(outputs))))

    def event(self, text: str, level: str = "INFO", t: float | None = None) -> None:
        self._calls.append(("event", (text, level, t)))

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self._send(self._calls)
        try:
            self._proc.stdin.close()
        except (BrokenPipeError, OSError):
            pass
        said = self._proc.stdout.read()
        self._proc.stdout.close()
        if self._proc.wait() == WRITE_FAILED:  # a full disk: the caller names the file, in one line
            try:
                code, text, path = json.loads(said)
            except (ValueError, TypeError):
                code, text, path = errno.EIO, "Rerun's recorder failed", None
            raise OSError(code, text, path)
        if self._proc.returncode != 0:  # the run itself is fine: say so, once, and go on
            sys.stderr.write(f"tubempc: warning: the Rerun recorder exited with code {self._proc.returncode}; "
                             "run.rrd is missing or incomplete\n")


def main() -> int:
    mute_file_sink_log()
    from tubempc.plant.rerun_log import RerunObserver  # the slow import, in parallel with the run
    scn, design, out_dir, recording_id = pickle.load(sys.stdin.buffer)
    try:
        obs = RerunObserver(scn, design, "save", out_dir, recording_id=recording_id)  # slow too: before the calls
        try:
            for name, args in pickle.load(sys.stdin.buffer):
                getattr(obs, name)(*args)
        finally:
            obs.close()
    except OSError as exc:  # run.rrd could not be written: handed to the parent, which says it in one line
        sys.stdout.write(json.dumps([exc.errno, exc.strerror, exc.filename]))
        return WRITE_FAILED
    return 0


if __name__ == "__main__":
    sys.exit(main())
