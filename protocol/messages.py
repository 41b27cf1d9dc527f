"""Message types that cross a process boundary.

All messages are frozen dataclasses. Array fields are stored as read-only,
C-contiguous float64 copies of whatever was passed in. Equality compares
arrays exactly (``np.array_equal``); messages are therefore unhashable.
Semantic validation (shapes, finiteness, ranges) happens in
:mod:`protocol.codec`, on both encode and decode.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from types import MappingProxyType
from typing import Any, ClassVar, Mapping

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

CONTROL_KINDS: frozenset[str] = frozenset({"start", "stop", "abort"})
CLOCKS: frozenset[str] = frozenset({"lockstep", "realtime"})


def _as_f64(value: Any) -> FloatArray:
    arr = np.array(value, dtype=np.float64, order="C")
    arr.setflags(write=False)
    return arr


class _Message:
    """Base class: exact field-wise equality, array coercion."""

    __slots__ = ()
    TAG: ClassVar[str]
    _ARRAYS: ClassVar[tuple[str, ...]] = ()
    _TUPLES: ClassVar[tuple[str, ...]] = ()

    def __post_init__(self) -> None:
        for name in self._ARRAYS:
            object.__setattr__(self, name, _as_f64(getattr(self, name)))
        for name in self._TUPLES:
            object.__setattr__(self, name, tuple(getattr(self, name)))

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for f in fields(self):  # type: ignore[arg-type]
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
                if not (
                    isinstance(a, np.ndarray)
                    and isinstance(b, np.ndarray)
                    and np.array_equal(a, b)
                ):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True, eq=False, slots=True)
class Announce(_Message):
    """Static facts an agent serves on its announce queryable."""

    TAG: ClassVar[str] = "announce"
    _ARRAYS: ClassVar[tuple[str, ...]] = ("x0",)

    agent_id: int
    x0: FloatArray  # (n,)
    radius: float
    sensing_range: float
    z_tilde: float


@dataclass(frozen=True, eq=False, slots=True)
class State(_Message):
    """Measured state of one agent, published by the plant every tick."""

    TAG: ClassVar[str] = "state"
    _ARRAYS: ClassVar[tuple[str, ...]] = ("x",)

    agent_id: int
    tick: int
    t: float
    x: FloatArray  # (n,)


@dataclass(frozen=True, eq=False, slots=True)
class Plan(_Message):
    """Predicted nominal trajectory of one agent."""

    TAG: ClassVar[str] = "plan"
    _ARRAYS: ClassVar[tuple[str, ...]] = ("x_bar", "u_bar")

    agent_id: int
    step: int
    t: float
    delta: float
    z_tilde: float
    x_bar: FloatArray  # (H+1, n)
    u_bar: FloatArray  # (H, m)


@dataclass(frozen=True, eq=False, slots=True)
class SolveInfo(_Message):
    """Solver diagnostics attached to a Command (never sent on its own)."""

    TAG: ClassVar[str] = "solve"
    _TUPLES: ClassVar[tuple[str, ...]] = ("attempt_times_s",)

    step: int
    status: str
    iterations: int
    solve_time_s: float  # all attempts together
    fallback: bool
    late_plans: int
    rejected: int
    solver: str = field(default="")  # whose solution was used: a solver name, or "candidate" (Appendix B)
    attempt_times_s: tuple[float, ...] = field(default=())  # one per solver tried, in ladder order

    @property
    def attempts(self) -> int:
        return len(self.attempt_times_s)


@dataclass(frozen=True, eq=False, slots=True)
class Command(_Message):
    """Input applied by the plant for one agent, with its nominal pair."""

    TAG: ClassVar[str] = "cmd"
    _ARRAYS: ClassVar[tuple[str, ...]] = ("u", "x_bar", "u_bar")

    agent_id: int
    tick: int
    u: FloatArray  # (m,)
    x_bar: FloatArray  # (n,)
    u_bar: FloatArray  # (m,)
    solve: SolveInfo | None


@dataclass(frozen=True, eq=False, slots=True)
class Ready(_Message):
    """An agent has its neighbour set and all subscriptions in place."""

    TAG: ClassVar[str] = "ready"
    _TUPLES: ClassVar[tuple[str, ...]] = ("neighbours",)

    agent_id: int
    neighbours: tuple[int, ...]


@dataclass(frozen=True, eq=False, slots=True)
class Control(_Message):
    """Run control broadcast: kind is one of CONTROL_KINDS."""

    TAG: ClassVar[str] = "control"
    _TUPLES: ClassVar[tuple[str, ...]] = ("roster",)

    kind: str
    roster: tuple[int, ...]
    reason: str = field(default="")
    clock: str = field(default="lockstep")  # "lockstep" | "realtime": how agents wait for plans


MESSAGE_TYPES: Mapping[str, type[_Message]] = MappingProxyType(
    {cls.TAG: cls for cls in (Announce, State, Plan, Command, Ready, Control)}
)
"""Top-level type tag -> class. SolveInfo is nested only and not listed."""

Message = Announce | State | Plan | Command | Ready | Control
