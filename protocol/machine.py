"""The sessions' phases as data: a table (phase, event) -> next phase, and one interpreter.

After h11's `_state.py`: every change of phase goes through `Machine.fire`, and an event the table
does not hold in the current phase is a programming error (`PhaseError`), never a silent change.
The tables themselves live with their sessions (`agents/session.py`, `plant/session.py`) and are
drawn in docs/architecture.md.
"""
from __future__ import annotations

from enum import StrEnum


class PhaseError(RuntimeError):
    """An event the transition table does not hold in the current phase: a bug in a session, not bad input
    (bad input is a ProtocolError, rejected before any event fires)."""


class Machine:
    """The phase of one session and its transition table; `phase` compares equal to its string value."""

    __slots__ = ("phase", "table", "name")

    def __init__(self, name: str, table: dict[tuple[StrEnum, StrEnum], StrEnum], phase: StrEnum):
        self.name, self.table, self.phase = name, table, phase

    def fire(self, event: StrEnum) -> StrEnum:
        try:
            self.phase = self.table[self.phase, event]
        except KeyError:
            raise PhaseError(f"{self.name}: event '{event}' in phase '{self.phase}' is not in its transition "
                             "table") from None
        return self.phase


def every(phases, event: StrEnum, to: StrEnum) -> dict:
    """The rows (phase, event) -> to for each of `phases` (an event accepted anywhere, e.g. the end)."""
    return {(p, event): to for p in phases}
