"""Message types that cross a process boundary, each declared once.

A message is a frozen dataclass made by :func:`message`. Its field annotations are the schema: a base
type (``int``, ``float``, ``str``, ``bool``, :data:`FloatArray`, ``tuple[T, ...]``, a nested message,
``X | None``) with constraint markers in ``Annotated``. :mod:`tubempc.protocol.codec` derives encoding,
decoding and validation from them, and :func:`message` appends the same schema, rendered, to the class
docstring. Adding a field is one annotated line (and a ``SCHEMA_VERSION`` bump if old peers must
reject it).

Array fields are stored as read-only, C-contiguous float64 copies of whatever was passed in. Equality
compares arrays exactly (``np.array_equal``); messages are therefore unhashable.
"""

from __future__ import annotations

import typing
from dataclasses import MISSING, dataclass, field, fields
from types import MappingProxyType, NoneType, UnionType
from typing import Annotated, Any, Callable, ClassVar, Mapping, Sequence, TypeVar

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Ge:
    """Number >= bound. Every int is in [0, 2**63-1] unless declared with its own bound."""

    bound: int | float


@dataclass(frozen=True)
class Gt:
    """Number > bound."""

    bound: int | float


@dataclass(frozen=True)
class OneOf:
    """String from a fixed set."""

    values: frozenset[str]


@dataclass(frozen=True)
class Shape:
    """Float64 array of len(dims) dimensions, each >= 1. A dimension is a symbol, optionally ``+k``
    (``"H+1"``); one symbol stands for one value across the fields of a message."""

    dims: tuple[str, ...]

    def __init__(self, *dims: str) -> None:
        object.__setattr__(self, "dims", dims)


@dataclass(frozen=True)
class Seq:
    """Sequence number of the sender's messages of this type: ``decode(after=n)`` rejects values <= n."""


@dataclass(frozen=True)
class Distinct:
    """Tuple without repeated elements."""


@dataclass(frozen=True)
class Excludes:
    """Tuple that does not contain the value of another field of the message."""

    other: str


@dataclass(frozen=True)
class Below:
    """Int below the value of another int field of the message."""

    other: str


AgentId = Annotated[int, Ge(1)]
AgentIds = Annotated[tuple[AgentId, ...], Distinct()]

CONTROL_KINDS: frozenset[str] = frozenset({"start", "stop", "abort"})
CLOCKS: frozenset[str] = frozenset({"lockstep", "realtime"})


def _as_f64(value: Any) -> FloatArray:
    arr = np.array(value, dtype=np.float64, order="C")
    arr.setflags(write=False)
    return arr


class _Message:
    """Base class: exact field-wise equality, array and tuple coercion."""

    __slots__ = ()
    TAG: ClassVar[str | None]
    SCHEMA: ClassVar[tuple[tuple[str, Any], ...]]
    """(field name, resolved annotation) in declaration order."""
    _ARRAYS: ClassVar[tuple[str, ...]]
    _TUPLES: ClassVar[tuple[str, ...]]

    def __post_init__(self) -> None:
        for name in self._ARRAYS:
            object.__setattr__(self, name, _as_f64(getattr(self, name)))
        for name in self._TUPLES:
            object.__setattr__(self, name, tuple(getattr(self, name)))

    @classmethod
    def trusted(cls, **fields: Any) -> Any:
        """Built from fields already checked (read-only float64 arrays, tuples, ints): no copies, no checks.
        For the feedback path, from values a decoded message or the session's own controller vouches for."""
        c = object.__new__(cls)
        for k, v in fields.items():
            object.__setattr__(c, k, v)
        return c

    @classmethod
    def positional(cls) -> Callable[..., Any]:
        """A constructor like `trusted` taking every field in SCHEMA order, positionally (for a hot path: no keyword
        dict; a field added to the class changes its arity, so a stale caller fails at once)."""
        # the slots' descriptors, one call each, unrolled (as dataclasses writes __init__): no loop per message
        env = {"new": object.__new__, "cls": cls} | {f"set{i}": getattr(cls, name).__set__
                                                     for i, (name, _) in enumerate(cls.SCHEMA)}
        names = [f"v{i}" for i in range(len(cls.SCHEMA))]
        body = "".join(f"    set{i}(c, {v})\n" for i, v in enumerate(names))
        exec(f"def {cls.__name__}({', '.join(names)}):\n    c = new(cls)\n{body}    return c\n", env)
        return env[cls.__name__]

    def but(self, **changes: Any) -> Any:
        """A copy with `changes`, the other fields shared (`dataclasses.replace` without its copies and checks:
        for messages whose fields are already checked; `encode` still validates the whole)."""
        c = object.__new__(type(self))
        for name, _ in self.SCHEMA:
            object.__setattr__(c, name, changes[name] if name in changes else getattr(self, name))
        return c

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(_same(getattr(self, name), getattr(other, name)) for name, _ in self.SCHEMA)

    __hash__ = None  # type: ignore[assignment]


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and np.array_equal(a, b)
    return bool(a == b)


def split(tp: Any) -> tuple[Any, tuple[Any, ...]]:
    """(base type, constraint markers) of an annotation."""
    if typing.get_origin(tp) is Annotated:
        return tp.__origin__, tp.__metadata__
    return tp, ()


def optional_of(tp: Any) -> Any:
    """X for ``X | None``, else None."""
    if isinstance(tp, UnionType) or typing.get_origin(tp) is typing.Union:
        args = [a for a in typing.get_args(tp) if a is not NoneType]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0]
    return None


def describe(tp: Any) -> str:
    """One-line rendering of a field annotation, as in the class docstrings."""
    inner = optional_of(tp)
    if inner is not None:
        return f"{describe(inner)} or nil"
    base, marks = split(tp)
    shape = next((m for m in marks if isinstance(m, Shape)), None)
    if shape is not None:
        text = f"float64[{', '.join(shape.dims)}]"
    elif typing.get_origin(base) is tuple:
        text = f"list of ({describe(typing.get_args(base)[0])})"
    elif isinstance(base, type) and issubclass(base, _Message):
        text = f"{base.__name__} map"
    else:
        text = base.__name__
    if base is int and not any(isinstance(m, (Ge, Gt)) for m in marks):
        text += " >= 0"
    for m in marks:
        if isinstance(m, Ge):
            text += f" >= {m.bound}"
        elif isinstance(m, Gt):
            text += f" > {m.bound}"
        elif isinstance(m, OneOf):
            text += f" in {sorted(m.values)}"
        elif isinstance(m, Distinct):
            text += ", distinct"
        elif isinstance(m, Excludes):
            text += f", without {m.other}"
        elif isinstance(m, Below):
            text += f" < {m.other}"
        elif isinstance(m, Seq):
            text += ", sequence number"
    return text


M = TypeVar("M", bound=type)
_TOP_LEVEL: dict[str, type[_Message]] = {}


def message(tag: str | None) -> Callable[[M], M]:
    """Make a message dataclass; ``tag`` is its wire tag ``k`` (None: nested only, never sent alone)."""

    def make(cls: M) -> M:
        cls = dataclass(frozen=True, eq=False, slots=True)(cls)
        hints = typing.get_type_hints(cls, include_extras=True)
        schema = tuple((f.name, hints[f.name]) for f in fields(cls))
        cls.TAG = tag
        cls.SCHEMA = schema
        cls._ARRAYS = tuple(n for n, tp in schema if any(isinstance(m, Shape) for m in split(tp)[1]))
        cls._TUPLES = tuple(n for n, tp in schema if typing.get_origin(split(tp)[0]) is tuple)
        if tag is not None:
            assert tag not in _TOP_LEVEL, f"tag {tag!r} declared twice"
            _TOP_LEVEL[tag] = cls
        wire = f'Wire: ``"k": "{tag}"``.' if tag else "Nested only."
        defaults = {f.name: f" (default {f.default!r})" for f in fields(cls) if f.default is not MISSING}
        lines = [f"    {name}: {describe(tp)}{defaults.get(name, '')}" for name, tp in schema]
        cls.__doc__ = f"{(cls.__doc__ or '').strip()}\n\n{wire} Fields:\n\n" + "\n".join(lines) + "\n"
        return cls

    return make


@message("announce")
class Announce(_Message):
    """Static facts an agent serves on its announce queryable."""

    agent_id: AgentId
    x0: Annotated[FloatArray, Shape("n")]
    radius: Annotated[float, Gt(0)]
    sensing_range: Annotated[float, Gt(0)]
    z_tilde: float
    trigger: Annotated[float, Ge(0)] = field(default=0.0)  # delta_j: neighbours tighten by it (exchange = triggered)
    speed: Annotated[float, Ge(0)] = field(default=0.0)  # v_i of collision avoidance (0 when it is off)


@message("state")
class State(_Message):
    """Measured state of one agent at a tick: an agent's view of the plant's States (no key carries it alone)."""

    agent_id: AgentId
    tick: Annotated[int, Seq()]
    t: float
    x: Annotated[FloatArray, Shape("n")]
    run_id: int = field(default=0)  # the run identity the plant chose at its start (0: none yet)


@message(None)
class SolveInfo(_Message):
    """Solver diagnostics of the solve that made a Plan."""

    step: int
    status: str
    iterations: int
    solve_time_s: Annotated[float, Ge(0)]  # all attempts of the ladder together
    fallback: bool
    late_plans: int
    rejected: int
    solver: str = field(default="")  # whose solution was used: a solver name, or "candidate" (Appendix B)
    attempt_times_s: tuple[Annotated[float, Ge(0)], ...] = field(default=())  # one per solver tried, in order

    @property
    def attempts(self) -> int:
        return len(self.attempt_times_s)


@message("plan")
class Plan(_Message):
    """Predicted nominal trajectory of one agent over the horizon of H steps."""

    agent_id: AgentId
    step: Annotated[int, Seq()]
    t: float
    z_tilde: float
    x_bar: Annotated[FloatArray, Shape("H+1", "n")]
    u_bar: Annotated[FloatArray, Shape("H", "m")]
    run_id: int = field(default=0)  # the run identity the plant chose at its start (0: none yet)
    solve: SolveInfo | None = field(default=None)  # how it was made: recorded by the plant however late

    def shifted(self, step: int, t: float) -> "Plan":
        """y_j at a later `step` (time t): this plan shifted, holding its last point (as its consumers use it)."""
        s = step - self.step
        return Plan(agent_id=self.agent_id, step=step, t=t, z_tilde=self.z_tilde, x_bar=hold_shift(self.x_bar, s),
                    u_bar=hold_shift(self.u_bar, s), run_id=self.run_id)


def hold_shift(a: FloatArray, s: int) -> FloatArray:
    """Rows of a trajectory s samples on, the last row held: a[min(k + s, last)]."""
    return a[np.minimum(np.arange(a.shape[0]) + s, a.shape[0] - 1)]


@message("unchanged")
class Unchanged(_Message):
    """Event-triggered exchange: agent_id's plan of `step` stays within its trigger delta_j of its plan of
    step `since` (its last sent), shifted: neighbours use that one, shifted, as its step-`step` plan."""

    agent_id: AgentId
    step: Annotated[int, Seq()]
    since: Annotated[int, Below("step")]
    solve: SolveInfo  # the solve it reports: recorded by the plant like a plan's
    run_id: int = field(default=0)  # the run identity the plant chose at its start (0: none yet)


@message("cmd")
class Command(_Message):
    """Input applied by the plant for one agent, with its nominal pair (travels in a Commands message)."""

    agent_id: AgentId
    tick: Annotated[int, Seq()]
    u: Annotated[FloatArray, Shape("m")]
    x_bar: Annotated[FloatArray, Shape("n")]
    u_bar: Annotated[FloatArray, Shape("m")]
    run_id: int = field(default=0)  # the run identity the plant chose at its start (0: none yet)


@message("states")
class States(_Message):
    """Measured states of every agent at one tick, published by the plant: the agents in scenario order,
    each with its n values (one message per tick instead of one per agent)."""

    tick: Annotated[int, Seq()]
    t: float
    x: Annotated[FloatArray, Shape("total")]
    run_id: int = field(default=0)  # the run identity the plant chose at its start (0: none yet)
    lost: AgentIds = field(default=())  # agents whose bodies get the safe input and who are not rejoining yet


@message("cmds")
class Commands(_Message):
    """The commands one process's agents answered for one tick, on the process's cmds/<ids> key: the agents
    `ids`, their u, x_bar and u_bar concatenated in that order (m, n and m values each), so that a pass of
    25 agents is three arrays to decode, not 75."""

    tick: Annotated[int, Seq()]
    ids: AgentIds
    u: Annotated[FloatArray, Shape("M")]
    x_bar: Annotated[FloatArray, Shape("total")]
    u_bar: Annotated[FloatArray, Shape("M")]
    run_id: int = field(default=0)  # the run identity the plant chose at its start (0: none yet)

    @classmethod
    def pack(cls, commands: "Sequence[Command]") -> "Commands":
        """Commands of one tick (and run) in one message."""
        c0 = commands[0]
        if len(commands) == 1:  # one agent per process: its arrays as they are
            u, x_bar, u_bar = c0.u, c0.x_bar, c0.u_bar
        else:
            if any(c.tick != c0.tick or c.run_id != c0.run_id for c in commands):
                raise ValueError("Commands.pack: commands of different ticks or runs")
            u, x_bar, u_bar = (np.concatenate([c.u for c in commands]), np.concatenate([c.x_bar for c in commands]),
                               np.concatenate([c.u_bar for c in commands]))
        for a in (u, x_bar, u_bar):
            a.setflags(write=False)
        return cls.trusted(tick=c0.tick, ids=tuple(c.agent_id for c in commands), u=u, x_bar=x_bar, u_bar=u_bar,
                           run_id=c0.run_id)

    def unpack(self, dims: "Sequence[tuple[int, int]]") -> "list[Command]":
        """The commands, given each agent's (n, m) in the order of ids; their arrays are read-only views."""
        if len(self.ids) == 1:  # one agent per process: its arrays as they are
            return [Command.trusted(agent_id=self.ids[0], tick=self.tick, u=self.u, x_bar=self.x_bar,
                                    u_bar=self.u_bar, run_id=self.run_id)]
        out, a, b = [], 0, 0
        for i, (n, m) in zip(self.ids, dims):
            out.append(Command.trusted(agent_id=i, tick=self.tick, u=self.u[a:a + m], x_bar=self.x_bar[b:b + n],
                                       u_bar=self.u_bar[a:a + m], run_id=self.run_id))
            a, b = a + m, b + n
        return out


@message("ready")
class Ready(_Message):
    """An agent has its neighbour set and all subscriptions in place."""

    agent_id: AgentId
    neighbours: Annotated[AgentIds, Excludes("agent_id")]
    run_id: int = field(default=0)  # the run identity the plant chose at its start (0: none yet)
    from_step: int = field(default=0)  # its first plan's step: 0, or later when it joins a running run


@message("control")
class Control(_Message):
    """Run control broadcast; clock says how agents wait for plans."""

    kind: Annotated[str, OneOf(CONTROL_KINDS)]
    roster: AgentIds
    reason: str = field(default="")
    clock: Annotated[str, OneOf(CLOCKS)] = field(default="lockstep")
    run_id: int = field(default=0)  # the run identity the plant chose at its start (0: none yet)


MESSAGE_TYPES: Mapping[str, type[_Message]] = MappingProxyType(_TOP_LEVEL)
"""Wire tag -> class of every top-level message. SolveInfo is nested only and not listed."""

Message = Announce | State | States | Plan | Unchanged | Command | Commands | Ready | Control
