"""The sessions' phases as data: a table (phase, event) -> next phase, and one interpreter.

After h11's `_state.py`: every change of phase goes through `Machine.fire`, and an event the table
does not hold in the current phase is a programming error (`PhaseError`), never a silent change.
The tables themselves live with their sessions (`agents/session.py`, `plant/session.py`) and are
drawn in docs/architecture.md.  `phase` is a plain attribute (read on every tick, so no property),
written by `fire` alone.
"""
from __future__ import annotations

from enum import StrEnum
from typing import ClassVar


class PhaseError(RuntimeError):
    """An event the transition table does not hold in the current phase: a bug in a session, not bad input
    (bad input is a ProtocolError, rejected before any event fires)."""


class Machine:
    """A session's phase (a StrEnum: it compares equal to its string value) and its transition table."""

    TRANSITIONS: ClassVar[dict[tuple[StrEnum, StrEnum], StrEnum]] = {}
    phase: StrEnum

    def fire(self, event: StrEnum) -> StrEnum:
        try:
            self.phase = self.TRANSITIONS[self.phase, event]
        except KeyError:
            raise PhaseError(f"{type(self).__name__}: event '{event}' in phase '{self.phase}' is not in its "
                             "transition table") from None
        return self.phase


def every(phases, event: StrEnum, to: StrEnum) -> dict:
    """The rows (phase, event) -> to for each of `phases` (an event accepted anywhere, e.g. the end)."""
    return {(p, event): to for p in phases}
