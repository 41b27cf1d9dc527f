"""Strict msgpack codec for :mod:`protocol.messages`.

Wire format: one msgpack map ``{"v": SCHEMA_VERSION, "k": tag, <fields>}``.
Float scalars are msgpack float64. Float arrays are maps
``{"shape": [d0, ...], "data": <bin, little-endian float64, C order>}``, so
encoding is exact and bit-reproducible. ``Command.solve`` is a nested map of
the SolveInfo fields, or nil.

:class:`ProtocolError` is the only exception :func:`decode` raises for bad
input, whatever the input is. :func:`encode` runs the same validation, so
anything encode emits, decode accepts, and vice versa.

Validation rules (both directions): every number finite; ints are real ints
(bool is not an int) in ``[0, 2**63-1]``; agent ids ``>= 1``; int given for a
float field is accepted and converted; arrays have the documented ndim and no
empty dimension; ``Plan``: ``x_bar`` is (H+1, n), ``u_bar`` is (H, m), H >= 1;
``Command``: ``u`` and ``u_bar`` have the same shape; ``Announce``: radius and
sensing_range > 0; ``SolveInfo``: solve_time_s >= 0; ``Ready.neighbours``:
distinct agent ids not including the sender; ``Control.roster``: distinct
agent ids; ``Control.kind`` in CONTROL_KINDS.
"""

from __future__ import annotations

import math
import threading
from dataclasses import fields
from typing import Any, Callable

import msgpack
import numpy as np

from .messages import (
    CLOCKS,
    CONTROL_KINDS,
    MESSAGE_TYPES,
    Announce,
    Command,
    Control,
    FloatArray,
    Message,
    Plan,
    Ready,
    SolveInfo,
    State,
)

SCHEMA_VERSION = 1
MAX_PAYLOAD = 65536

_INT_MAX = 2**63 - 1
_RESERVED = ("v", "k")
_ARRAY_KEYS = frozenset({"shape", "data"})


class ProtocolError(ValueError):
    """A message is malformed, invalid or unacceptable.

    ``reason`` is a short human-readable description; ``category`` is one of a
    small fixed set (``size``, ``malformed``, ``version``, ``tag``, ``field``,
    ``type``, ``shape``, ``nonfinite``, ``range``, ``agent_id``, ``stale``)
    suitable as a counter key.
    """

    def __init__(self, reason: str, category: str = "malformed") -> None:
        super().__init__(reason)
        self.reason = reason
        self.category = category

    def __reduce__(self) -> tuple[Any, ...]:
        return (type(self), (self.reason, self.category))


def _short(value: Any, limit: int = 40) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _clip(text: str, limit: int = 80) -> str:
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _tname(value: Any) -> str:
    return "nil" if value is None else type(value).__name__


class _Fields:
    """Typed accessors over one decoded map, with error context."""

    __slots__ = ("d", "where")

    def __init__(self, d: dict[str, Any], where: str) -> None:
        self.d = d
        self.where = where

    def _w(self, name: str) -> str:
        return f"{self.where}.{name}"

    def get_int(self, name: str, lo: int = 0) -> int:
        v = self.d[name]
        if type(v) is not int:
            raise ProtocolError(f"{self._w(name)}: expected int, got {_tname(v)}", "type")
        if not lo <= v <= _INT_MAX:
            raise ProtocolError(
                f"{self._w(name)}: {v} out of range [{lo}, 2**63-1]", "range"
            )
        return v

    def get_agent_id(self, name: str = "agent_id") -> int:
        return self.get_int(name, lo=1)

    def get_float(self, name: str, positive: bool = False, nonneg: bool = False) -> float:
        v = self.d[name]
        if type(v) is int:
            v = float(v)
        elif type(v) is not float:
            raise ProtocolError(f"{self._w(name)}: expected float, got {_tname(v)}", "type")
        if not math.isfinite(v):
            raise ProtocolError(f"{self._w(name)}: non-finite value {v}", "nonfinite")
        if positive and not v > 0.0:
            raise ProtocolError(f"{self._w(name)}: must be > 0, got {v}", "range")
        if nonneg and not v >= 0.0:
            raise ProtocolError(f"{self._w(name)}: must be >= 0, got {v}", "range")
        return v

    def get_str(self, name: str) -> str:
        v = self.d[name]
        if type(v) is not str:
            raise ProtocolError(f"{self._w(name)}: expected str, got {_tname(v)}", "type")
        return v

    def get_bool(self, name: str) -> bool:
        v = self.d[name]
        if type(v) is not bool:
            raise ProtocolError(f"{self._w(name)}: expected bool, got {_tname(v)}", "type")
        return v

    def get_floats(self, name: str, nonneg: bool = False) -> tuple[float, ...]:
        v = self.d[name]
        if type(v) is not list:
            raise ProtocolError(f"{self._w(name)}: expected list of floats, got {_tname(v)}", "type")
        return tuple(_Fields({name: x}, self.where).get_float(name, nonneg=nonneg) for x in v)

    def get_ids(self, name: str) -> tuple[int, ...]:
        v = self.d[name]
        w = self._w(name)
        if type(v) is not list:
            raise ProtocolError(f"{w}: expected list of agent ids, got {_tname(v)}", "type")
        for x in v:
            if type(x) is not int:
                raise ProtocolError(f"{w}: expected agent id int, got {_tname(x)}", "type")
            if not 1 <= x <= _INT_MAX:
                raise ProtocolError(f"{w}: agent id {x} out of range", "range")
        if len(set(v)) != len(v):
            raise ProtocolError(f"{w}: duplicate agent ids", "range")
        return tuple(v)

    def get_array(self, name: str, ndim: int) -> FloatArray:
        v = self.d[name]
        w = self._w(name)
        if type(v) is not dict or v.keys() != _ARRAY_KEYS:
            raise ProtocolError(
                f"{w}: expected array map {{'shape', 'data'}}, got {_tname(v)}", "type"
            )
        shape, data = v["shape"], v["data"]
        if type(shape) is not list or any(type(d) is not int for d in shape):
            raise ProtocolError(f"{w}: shape must be a list of ints", "type")
        if len(shape) != ndim:
            raise ProtocolError(
                f"{w}: expected {ndim}-D float64 array, got shape {tuple(shape)}", "shape"
            )
        if any(d < 1 for d in shape):
            raise ProtocolError(
                f"{w}: empty or negative dimension in shape {tuple(shape)}", "shape"
            )
        if type(data) is not bytes:
            raise ProtocolError(f"{w}: data must be bin, got {_tname(data)}", "type")
        need = 8 * math.prod(shape)
        if len(data) != need:
            raise ProtocolError(
                f"{w}: shape {tuple(shape)} needs {need} bytes, got {len(data)}", "shape"
            )
        arr = np.frombuffer(data, dtype="<f8").astype(np.float64).reshape(shape)
        _check_finite(arr, w)
        return arr

    def get_solve(self, name: str) -> SolveInfo | None:
        v = self.d[name]
        if v is None:
            return None
        w = self._w(name)
        if type(v) is not dict:
            raise ProtocolError(f"{w}: expected SolveInfo map or nil, got {_tname(v)}", "type")
        _check_fields(v, SolveInfo, w)
        return _parse_solve(_Fields(v, w))


def _check_finite(arr: np.ndarray, where: str) -> None:
    bad = ~np.isfinite(arr)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ProtocolError(f"{where}: non-finite value {arr[idx]} at index {idx}", "nonfinite")


def _check_fields(d: dict[Any, Any], cls: type, where: str, reserved: tuple[str, ...] = ()) -> None:
    for k in d:
        if type(k) is not str:
            raise ProtocolError(f"{where}: non-string field name {_short(k)}", "field")
    expected = {f.name for f in fields(cls)}
    present = set(d) - set(reserved)
    missing = sorted(expected - present)
    if missing:
        names = ", ".join(repr(n) for n in missing)
        plural = "s" if len(missing) > 1 else ""
        raise ProtocolError(f"{where}: missing field{plural} {names}", "field")
    extra = sorted(present - expected)
    if extra:
        names = ", ".join(_short(n) for n in extra[:3])
        plural = "s" if len(extra) > 1 else ""
        raise ProtocolError(f"{where}: unexpected field{plural} {names}", "field")


def _parse_solve(f: _Fields) -> SolveInfo:
    return SolveInfo(
        step=f.get_int("step"),
        status=f.get_str("status"),
        iterations=f.get_int("iterations"),
        solve_time_s=f.get_float("solve_time_s", nonneg=True),
        fallback=f.get_bool("fallback"),
        late_plans=f.get_int("late_plans"),
        rejected=f.get_int("rejected"),
        solver=f.get_str("solver"),
        attempt_times_s=f.get_floats("attempt_times_s", nonneg=True),
    )


def _parse_announce(f: _Fields) -> Announce:
    return Announce(
        agent_id=f.get_agent_id(),
        x0=f.get_array("x0", 1),
        radius=f.get_float("radius", positive=True),
        sensing_range=f.get_float("sensing_range", positive=True),
        z_tilde=f.get_float("z_tilde"),
    )


def _parse_state(f: _Fields) -> State:
    return State(
        agent_id=f.get_agent_id(),
        tick=f.get_int("tick"),
        t=f.get_float("t"),
        x=f.get_array("x", 1),
    )


def _parse_plan(f: _Fields) -> Plan:
    msg = Plan(
        agent_id=f.get_agent_id(),
        step=f.get_int("step"),
        t=f.get_float("t"),
        delta=f.get_float("delta"),
        z_tilde=f.get_float("z_tilde"),
        x_bar=f.get_array("x_bar", 2),
        u_bar=f.get_array("u_bar", 2),
    )
    if msg.x_bar.shape[0] != msg.u_bar.shape[0] + 1:
        raise ProtocolError(
            f"Plan: x_bar has {msg.x_bar.shape[0]} rows, expected u_bar rows + 1 = "
            f"{msg.u_bar.shape[0] + 1}",
            "shape",
        )
    return msg


def _parse_command(f: _Fields) -> Command:
    msg = Command(
        agent_id=f.get_agent_id(),
        tick=f.get_int("tick"),
        u=f.get_array("u", 1),
        x_bar=f.get_array("x_bar", 1),
        u_bar=f.get_array("u_bar", 1),
        solve=f.get_solve("solve"),
    )
    if msg.u.shape != msg.u_bar.shape:
        raise ProtocolError(
            f"Command: u has shape {msg.u.shape}, u_bar has shape {msg.u_bar.shape}", "shape"
        )
    return msg


def _parse_ready(f: _Fields) -> Ready:
    msg = Ready(agent_id=f.get_agent_id(), neighbours=f.get_ids("neighbours"))
    if msg.agent_id in msg.neighbours:
        raise ProtocolError(f"Ready.neighbours: contains own id {msg.agent_id}", "range")
    return msg


def _parse_control(f: _Fields) -> Control:
    kind = f.get_str("kind")
    if kind not in CONTROL_KINDS:
        raise ProtocolError(
            f"Control.kind: {_short(kind)} not one of {sorted(CONTROL_KINDS)}", "range"
        )
    clock = f.get_str("clock")
    if clock not in CLOCKS:
        raise ProtocolError(f"Control.clock: {_short(clock)} not one of {sorted(CLOCKS)}", "range")
    return Control(kind=kind, roster=f.get_ids("roster"), reason=f.get_str("reason"), clock=clock)


_PARSERS: dict[type, Callable[[_Fields], Any]] = {
    Announce: _parse_announce,
    State: _parse_state,
    Plan: _parse_plan,
    Command: _parse_command,
    Ready: _parse_ready,
    Control: _parse_control,
}

_STEP_FIELD: dict[type, str] = {Plan: "step", State: "tick", Command: "tick"}


def _parse_top(obj: Any) -> Message:
    if type(obj) is not dict:
        raise ProtocolError(f"top level must be a map, got {_tname(obj)}", "malformed")
    if "v" not in obj:
        raise ProtocolError("missing schema version 'v'", "version")
    v = obj["v"]
    if type(v) is not int:
        raise ProtocolError(f"schema version must be int, got {_tname(v)}", "version")
    if v != SCHEMA_VERSION:
        raise ProtocolError(
            f"unsupported schema version {_short(v)} (expected {SCHEMA_VERSION})", "version"
        )
    if "k" not in obj:
        raise ProtocolError("missing message tag 'k'", "tag")
    tag = obj["k"]
    if type(tag) is not str:
        raise ProtocolError(f"message tag must be str, got {_tname(tag)}", "tag")
    cls = MESSAGE_TYPES.get(tag)
    if cls is None:
        raise ProtocolError(f"unknown message tag {_short(tag)}", "tag")
    _check_fields(obj, cls, cls.__name__, _RESERVED)
    return _PARSERS[cls](_Fields(obj, cls.__name__))


def _pairs_to_dict(pairs: list[tuple[Any, Any]]) -> dict[Any, Any]:
    d = dict(pairs)
    if len(d) != len(pairs):
        raise ProtocolError("duplicate key in map", "malformed")
    return d


def _unpack(data: bytes) -> Any:
    return msgpack.unpackb(
        data,
        raw=False,
        strict_map_key=True,
        use_list=True,
        object_pairs_hook=_pairs_to_dict,
        max_bin_len=MAX_PAYLOAD,
        max_str_len=MAX_PAYLOAD,
        max_array_len=MAX_PAYLOAD,
        max_map_len=MAX_PAYLOAD,
        max_ext_len=0,
    )


def _to_wire(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return {"shape": [int(d) for d in value.shape], "data": value.astype("<f8").tobytes()}
    if isinstance(value, SolveInfo):
        return {f.name: _to_wire(getattr(value, f.name)) for f in fields(value)}
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value)
    if isinstance(value, tuple):
        return [_to_wire(x) for x in value]
    return value


def encode(msg: Message) -> bytes:
    """Validate ``msg`` and return its msgpack encoding (deterministic)."""
    cls = type(msg)
    if cls not in _PARSERS:
        raise ProtocolError(f"cannot encode {cls.__name__}: not a top-level message", "type")
    try:
        wire: dict[str, Any] = {"v": SCHEMA_VERSION, "k": cls.TAG}
        for f in fields(msg):
            wire[f.name] = _to_wire(getattr(msg, f.name))
        _parse_top(wire)
        data = msgpack.packb(wire, use_bin_type=True, use_single_float=False)
    except ProtocolError:
        raise
    except Exception as e:
        raise ProtocolError(
            f"{cls.__name__}: cannot encode ({type(e).__name__}: {_clip(str(e))})", "type"
        ) from e
    if len(data) > MAX_PAYLOAD:
        raise ProtocolError(
            f"encoded {cls.__name__} is {len(data)} bytes, exceeds MAX_PAYLOAD {MAX_PAYLOAD}",
            "size",
        )
    return data


def decode(
    data: bytes,
    *,
    expect: type | None = None,
    key_agent_id: int | None = None,
    after: int | None = None,
) -> Message:
    """Decode and validate one message; raise :class:`ProtocolError` on any bad input.

    ``expect``: required message class. ``key_agent_id``: the agent id of the
    key the payload arrived on; the message's ``agent_id`` must match
    (ignored for Control). ``after``: last accepted Plan.step / State.tick /
    Command.tick; anything ``<= after`` is stale (ignored for other types).
    Pass Zenoh payloads as ``sample.payload.to_bytes()``.
    """
    if expect is not None and expect not in _PARSERS:
        raise TypeError(f"expect must be one of {[c.__name__ for c in _PARSERS]}, got {expect!r}")
    if isinstance(data, memoryview):
        data = data.tobytes()
    if not isinstance(data, (bytes, bytearray)):
        raise ProtocolError(f"payload must be bytes, got {_tname(data)}", "type")
    if len(data) > MAX_PAYLOAD:
        raise ProtocolError(
            f"payload of {len(data)} bytes exceeds MAX_PAYLOAD {MAX_PAYLOAD}", "size"
        )
    try:
        obj = _unpack(data)
    except ProtocolError:
        raise
    except Exception as e:
        detail = f": {_clip(str(e))}" if str(e) else ""
        raise ProtocolError(f"not valid msgpack ({type(e).__name__}{detail})") from e
    try:
        msg = _parse_top(obj)
    except ProtocolError:
        raise
    except Exception as e:
        raise ProtocolError(f"invalid message ({type(e).__name__}: {_clip(str(e))})") from e
    cls = type(msg)
    if expect is not None and cls is not expect:
        raise ProtocolError(f"expected {expect.__name__}, got {cls.__name__}", "tag")
    if key_agent_id is not None and hasattr(msg, "agent_id"):
        if msg.agent_id != key_agent_id:
            raise ProtocolError(
                f"agent id {msg.agent_id} arrived on key of agent {key_agent_id}", "agent_id"
            )
    if after is not None and cls in _STEP_FIELD:
        name = _STEP_FIELD[cls]
        step = getattr(msg, name)
        if step <= after:
            raise ProtocolError(f"stale {name} {step} <= last accepted {after}", "stale")
    return msg


class RejectCounter:
    """Thread-safe tally of rejected messages.

    ``total``: all rejections; ``by_reason``: count per ProtocolError category
    (exception class name for other errors), bounded in size; ``last_reason``
    and ``last_key``: the most recent rejection.
    """

    __slots__ = ("total", "by_reason", "last_reason", "last_key", "_lock")

    def __init__(self) -> None:
        self.total = 0
        self.by_reason: dict[str, int] = {}
        self.last_reason: str | None = None
        self.last_key: str | None = None
        self._lock = threading.Lock()

    def reject(self, key: str, err: BaseException) -> None:
        """Record that the message received on ``key`` was rejected with ``err``."""
        if isinstance(err, ProtocolError):
            category, reason = err.category, err.reason
        else:
            category, reason = type(err).__name__, str(err)
        with self._lock:
            self.total += 1
            self.by_reason[category] = self.by_reason.get(category, 0) + 1
            self.last_reason = reason
            self.last_key = str(key)

    def as_dict(self) -> dict[str, Any]:
        """Snapshot suitable for logging or JSON."""
        with self._lock:
            return {
                "total": self.total,
                "by_reason": dict(self.by_reason),
                "last_reason": self.last_reason,
                "last_key": self.last_key,
            }

    def __repr__(self) -> str:
        return f"RejectCounter(total={self.total}, by_reason={self.by_reason!r})"
