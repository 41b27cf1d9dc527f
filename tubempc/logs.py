"""The log of the plant and agent processes, written behind them: a stderr nobody reads (a full pipe: `run | less`
paused, a parent that reads its children's output only at their end) must not stop a feedback path that logs."""
from __future__ import annotations

import atexit
import logging
import os
import queue
import threading
import time


class BehindLog(logging.Handler):
    """Lines formatted where they are logged, written by a thread of their own. Past `limit` lines waiting, lines
    are dropped and counted, and the count is written once there is room; at exit what waits is written for at
    most `drain` s."""

    def __init__(self, stream, limit: int = 2000, drain: float = 2.0):
        super().__init__()
        self.stream, self.limit, self.dropped = stream, limit, 0
        self._count = threading.Lock()  # `dropped`, between the loggers and the writer (a += is no atomic step)
        self._start()
        os.register_at_fork(after_in_child=self._start)  # a forked solver process: a queue and a writer of its own
        atexit.register(self.wait, drain)

    def _start(self) -> None:
        self.q: queue.Queue = queue.Queue(self.limit)
        threading.Thread(target=self._write, args=(self.q,), name="tubempc-log", daemon=True).start()

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.q.put_nowait(self.format(record))
        except queue.Full:
            with self._count:
                self.dropped += 1
        except Exception:  # noqa: BLE001 - as logging's own handlers do
            self.handleError(record)

    def _write(self, q: queue.Queue) -> None:
        while True:
            line = q.get()
            try:
                if self.dropped:
                    self._say_dropped()
                self.stream.write(line + "\n")
                self.stream.flush()
            except Exception:  # noqa: BLE001 - a closed stderr: there is no one to tell
                pass
            q.task_done()

    def _say_dropped(self) -> None:
        with self._count:
            dropped, self.dropped = self.dropped, 0
        if dropped:
            self.stream.write(f"({dropped} log lines dropped: stderr was not read)\n")

    def wait(self, timeout: float) -> bool:
        """True once every line queued so far is written (waits at most `timeout` s)."""
        end = time.monotonic() + timeout
        while self.q.unfinished_tasks and time.monotonic() < end:
            time.sleep(0.005)
        if self.dropped and not self.q.unfinished_tasks:  # drops after the last line written: said too
            try:
                self._say_dropped()
                self.stream.flush()
            except Exception:  # noqa: BLE001
                pass
        return not self.q.unfinished_tasks
