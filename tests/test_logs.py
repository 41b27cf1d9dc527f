"""The processes' log is written behind them (tubempc/logs.py): a stderr nobody reads must not stop them."""
from __future__ import annotations

import logging
import os
import re
import threading

from tubempc.logs import BehindLog


def test_a_stderr_nobody_reads_stops_no_one_and_loses_nothing_unsaid():
    r, w = os.pipe()
    stream = os.fdopen(w, "w")
    handler = BehindLog(stream, limit=100, drain=0.1)
    handler.setFormatter(logging.Formatter("%(message)s"))
    log = logging.getLogger("tubempc.test-behind")
    log.propagate, log.level = False, logging.INFO
    log.addHandler(handler)
    lines = 20000  # about 900 kB: a pipe holds 64 KiB
    flood = threading.Thread(target=lambda: [log.warning("line %d of a flood of warnings", k) for k in range(lines)])
    got: list[bytes] = []

    def read():  # to the end: the write end is closed once every line is out
        while chunk := os.read(r, 1 << 16):
            got.append(chunk)
    reader = threading.Thread(target=read, daemon=True)
    try:
        flood.start()
        flood.join(timeout=30)
        assert not flood.is_alive(), "logging blocked on a stderr nobody reads"
        reader.start()  # only now: until here nobody read it
        assert handler.wait(10.0)
        stream.close()
        reader.join(timeout=10)
        assert not reader.is_alive()
        text = b"".join(got).decode()
        written = len(re.findall(r"^line \d+ of a flood", text, re.M))
        dropped = sum(int(n) for n in re.findall(r"^\((\d+) log lines dropped: stderr was not read\)$", text, re.M))
        assert dropped > 0 and written + dropped == lines  # every line written, or counted as dropped
    finally:
        log.removeHandler(handler)
        os.close(r)  # first: a writer still blocked on the pipe gets EPIPE and lets go
        try:
            stream.close()
        except OSError:
            pass
