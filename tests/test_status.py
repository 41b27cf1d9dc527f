"""The live status line (tubempc/status.py): tqdm on a terminal only, a few redraws per second at most."""
from __future__ import annotations

import io
import sys
import time

from tubempc import status
from harness.cli import PAPER, run_cli


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_the_line_is_drawn_on_a_terminal_at_a_few_hz_and_cleared(monkeypatch):
    monkeypatch.setattr(status, "DELAY_S", 0.0)
    monkeypatch.setattr(sys, "stdout", Terminal())
    err, calls = Terminal(), []

    def fields():
        calls.append(1)
        return "t=4.20 s, missed 0"
    s = status.Status(1000, "plant (lockstep)", fields, stream=err)
    t_end, ticks = time.monotonic() + 0.8, 0
    while time.monotonic() < t_end:  # far more ticks than redraws: update() is a clock read between redraws
        ticks += 1
        s.update(ticks % 1000)
    s.close()
    text = err.getvalue()
    assert "plant (lockstep)" in text and "t=4.20 s, missed 0" in text and "/1000" in text
    assert 2 <= len(calls) <= 5 < ticks / 1000  # HZ = 4 redraws a second
    last = text.rsplit("\r", 2)
    assert text.endswith("\r") and last[-2].strip() == ""  # leave=False: the line is blanked for the summary


def test_no_line_when_stdout_is_not_a_terminal(monkeypatch):
    monkeypatch.setattr(sys, "stdout", io.StringIO())
    s = status.Status(10, "sim", stream=Terminal())
    assert s.bar is None
    s.update(5)
    s.close()


def test_piped_output_is_the_summary_alone(tmp_path):
    p = tmp_path / "short.toml"
    p.write_text(PAPER.read_text().replace("duration = 10.0", "duration = 1.5"))
    r = run_cli("sim", p, "--out", tmp_path / "out", "--rerun", "off")
    assert r.returncode == 0 and r.stderr == "" and "\r" not in r.stdout
    assert r.stdout.startswith("sim: 15 steps") and r.stdout.rstrip().endswith("summary.json)")
