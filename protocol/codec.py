"""Strict msgpack codec for :mod:`protocol.messages`, derived from the message declarations.

Wire format: one msgpack map ``{"v": SCHEMA_VERSION, "k": tag, <fields>}``, fields by name, every field
present (defaults included). Float scalars are msgpack float64. Float arrays are maps
``{"shape": [d0, ...], "data": <bin, little-endian float64, C order>}``, so encoding is exact and
bit-reproducible. A nested message is a map of its fields; ``X | None`` is X or nil; a tuple is a list.
The field types and constraints of each message are in its class docstring (rendered from the same
declaration this codec is compiled from).

Besides the declared constraints: every number is finite; ints are real ints (bool is not an int) in
``[0, 2**63-1]`` unless declared with another lower bound; an int given for a float field is accepted and
converted; no map has a duplicate key; the payload is at most ``MAX_PAYLOAD`` bytes.

:class:`ProtocolError` is the only exception :func:`decode` raises for bad input, whatever the input
is. :func:`encode` runs the same validation, so anything encode emits, decode accepts, and vice versa.
"""

from __future__ import annotations

import functools
import math
import struct
import threading
import typing
from typing import Any, Callable, Iterator

import msgpack
import numpy as np

from .messages import (
    MESSAGE_TYPES,
    Below,
    Distinct,
    Excludes,
    Ge,
    Gt,
    Message,
    OneOf,
    Seq,
    Shape,
    _Message,
    optional_of,
    split,
)

SCHEMA_VERSION = 5
"""Raised on every change of the wire layout (2: Plan lost its delta field; 3: SolveInfo gained solver and
attempt_times_s, every message a run_id, Ready a from_step, and the solve record moved from Command to Plan;
4: Announce gained trigger and speed, the Unchanged notice of the event-triggered exchange, States and Commands)."""
MAX_PAYLOAD = 65536

_INT_MAX = 2**63 - 1
_ARRAY_KEYS = frozenset({"shape", "data"})
_F8 = np.dtype("<f8")
_F8_NATIVE = _F8 == np.float64
_set = object.__setattr__


class ProtocolError(ValueError):
    """A message is malformed, invalid or unacceptable.

    ``reason`` is a short human-readable description; ``category`` is one of a
    small fixed set (``size``, ``malformed``, ``version``, ``tag``, ``field``,
    ``type``, ``shape``, ``nonfinite``, ``range``, ``agent_id``, ``stale``, ``run_id``)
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


Decoder = Callable[[Any], Any]
"""Wire value -> field value; raises ProtocolError."""


def _int(w: str, marks: tuple[Any, ...]) -> Decoder:
    lo = 0
    for m in marks:
        lo = m.bound if isinstance(m, Ge) else m.bound + 1 if isinstance(m, Gt) else lo

    def dec(v: Any) -> int:
        if type(v) is not int:
            raise ProtocolError(f"{w}: expected int, got {_tname(v)}", "type")
        if not lo <= v <= _INT_MAX:
            raise ProtocolError(f"{w}: {v} out of range [{lo}, 2**63-1]", "range")
        return v

    return dec


def _float(w: str, marks: tuple[Any, ...]) -> Decoder:
    bounds = [(m.bound, isinstance(m, Gt)) for m in marks if isinstance(m, (Ge, Gt))]

    def dec(v: Any) -> float:
        if type(v) is int:
            v = float(v)
        elif type(v) is not float:
            raise ProtocolError(f"{w}: expected float, got {_tname(v)}", "type")
        if not math.isfinite(v):
            raise ProtocolError(f"{w}: non-finite value {v}", "nonfinite")
        for bound, strict in bounds:
            if not (v > bound if strict else v >= bound):
                raise ProtocolError(f"{w}: must be {'>' if strict else '>='} {bound}, got {v}", "range")
        return v

    return dec


def _exact(base: type) -> Callable[[str, tuple[Any, ...]], Decoder]:
    """Decoder maker for a type given exactly (str, bool), optionally restricted by OneOf."""

    def make(w: str, marks: tuple[Any, ...]) -> Decoder:
        allowed = next((m.values for m in marks if isinstance(m, OneOf)), None)

        def dec(v: Any) -> Any:
            if type(v) is not base:
                raise ProtocolError(f"{w}: expected {base.__name__}, got {_tname(v)}", "type")
            if allowed is not None and v not in allowed:
                raise ProtocolError(f"{w}: {_short(v)} not one of {sorted(allowed)}", "range")
            return v

        return dec

    return make


def _array(w: str, ndim: int) -> Decoder:
    exact = _array_exact(w, ndim)

    def dec(v: Any) -> np.ndarray:
        """The common case in a few checks; anything else (an error to name, a big-endian machine) by `exact`."""
        if _F8_NATIVE and type(v) is dict and len(v) == 2:
            shape, data = v.get("shape"), v.get("data")
            if type(shape) is list and len(shape) == ndim and type(data) is bytes:
                n = 8
                for d in shape:
                    if type(d) is not int or d < 1:
                        return exact(v)
                    n *= d
                if len(data) == n:
                    arr = np.frombuffer(data, _F8)
                    if ndim != 1:
                        arr = arr.reshape(shape)
                    if _finite(arr):
                        return arr
        return exact(v)

    return dec


def _array_exact(w: str, ndim: int) -> Decoder:
    def dec(v: Any) -> np.ndarray:
        if type(v) is not dict or v.keys() != _ARRAY_KEYS:
            raise ProtocolError(f"{w}: expected array map {{'shape', 'data'}}, got {_tname(v)}", "type")
        shape, data = v["shape"], v["data"]
        if type(shape) is not list or not all(type(d) is int for d in shape):
            raise ProtocolError(f"{w}: shape must be a list of ints", "type")
        if len(shape) != ndim:
            raise ProtocolError(f"{w}: expected {ndim}-D float64 array, got shape {tuple(shape)}", "shape")
        if min(shape, default=1) < 1:
            raise ProtocolError(f"{w}: empty or negative dimension in shape {tuple(shape)}", "shape")
        if type(data) is not bytes:
            raise ProtocolError(f"{w}: data must be bin, got {_tname(data)}", "type")
        if len(data) != 8 * math.prod(shape):
            raise ProtocolError(f"{w}: shape {tuple(shape)} needs {8 * math.prod(shape)} bytes, got {len(data)}",
                                "shape")
        arr = np.frombuffer(data, _F8).reshape(shape)  # read-only: a view of immutable bytes
        if not _F8_NATIVE:
            arr = arr.astype(np.float64)
            arr.setflags(write=False)
        finite = np.isfinite(arr)
        if not finite.all():
            idx = tuple(int(i) for i in np.argwhere(~finite)[0])
            raise ProtocolError(f"{w}: non-finite value {arr[idx]} at index {idx}", "nonfinite")
        return arr

    return dec


_isfinite, _all = np.isfinite, np.logical_and.reduce


def _finite(arr: np.ndarray) -> bool:
    return bool(_all(_isfinite(arr), axis=None))


def _tuple(w: str, tp: Any, marks: tuple[Any, ...]) -> Decoder:
    elem, dots = typing.get_args(tp)
    assert dots is Ellipsis, f"{w}: only tuple[T, ...] is supported"
    elem_dec = _field(f"{w}[]", elem)
    distinct = any(isinstance(m, Distinct) for m in marks)

    def dec(v: Any) -> tuple[Any, ...]:
        if type(v) is not list:
            raise ProtocolError(f"{w}: expected list, got {_tname(v)}", "type")
        out = []
        for i, x in enumerate(v):
            try:
                out.append(elem_dec(x))
            except ProtocolError as e:
                raise ProtocolError(e.reason.replace(f"{w}[]", f"{w}[{i}]", 1), e.category) from None
        if distinct and len(set(out)) != len(out):
            raise ProtocolError(f"{w}: duplicate values", "range")
        return tuple(out)

    return dec


def _optional(w: str, inner: Any) -> Decoder:
    dec = _field(w, inner)
    label = f"{inner.__name__} map" if _is_message(inner) else None

    def opt(v: Any) -> Any:
        if v is None:
            return None
        if label is not None and type(v) is not dict:
            raise ProtocolError(f"{w}: expected {label} or nil, got {_tname(v)}", "type")
        return dec(v)

    return opt


def _field(w: str, tp: Any) -> Decoder:
    """The decoder of one annotated type; ``w`` names the field in errors."""
    inner = optional_of(tp)
    if inner is not None:
        return _optional(w, inner)
    base, marks = split(tp)
    shape = next((m for m in marks if isinstance(m, Shape)), None)
    if shape is not None:
        return _array(w, len(shape.dims))
    if _is_message(base):
        return _Schema(base, w).decode_map
    if typing.get_origin(base) is tuple:
        return _tuple(w, base, marks)
    makers = {int: _int, float: _float, str: _exact(str), bool: _exact(bool)}
    if base not in makers:
        raise TypeError(f"{w}: no codec for field type {tp!r}")
    return makers[base](w, marks)


def _is_message(tp: Any) -> bool:
    return isinstance(tp, type) and issubclass(tp, _Message)


class _Schema:
    """One message type compiled from its declaration: field decoders and cross-field checks."""

    def __init__(self, cls: type, where: str) -> None:
        self.cls, self.where = cls, where
        declared: tuple[tuple[str, Any], ...] = cls.SCHEMA  # type: ignore[attr-defined]
        self.keys = frozenset(name for name, _ in declared)
        self.decoders = tuple((name, _field(f"{where}.{name}", tp)) for name, tp in declared)
        self.checks = tuple(_shape_checks(where, declared)) + tuple(_cross_checks(where, declared))
        self.fast = _compile_fast(self)

    def key_error(self, d: dict[Any, Any], reserved: frozenset[str] = frozenset()) -> ProtocolError:
        """The error for a map whose keys are not the declared fields (plus ``reserved``)."""
        for k in d:
            if type(k) is not str:
                return ProtocolError(f"{self.where}: non-string field name {_short(k)}", "field")
        present = set(d) - reserved
        missing = sorted(self.keys - present)
        if missing:
            plural = "s" if len(missing) > 1 else ""
            return ProtocolError(f"{self.where}: missing field{plural} {', '.join(map(repr, missing))}", "field")
        extra = sorted(present - self.keys)
        plural = "s" if len(extra) > 1 else ""
        return ProtocolError(f"{self.where}: unexpected field{plural} {', '.join(map(_short, extra[:3]))}", "field")

    def decode_fields(self, d: dict[str, Any]) -> Any:
        """The message of a map whose keys are checked."""
        msg = object.__new__(self.cls)
        for name, dec in self.decoders:
            _set(msg, name, dec(d[name]))
        for check in self.checks:
            check(msg)
        return msg

    def decode_map(self, v: Any) -> Any:
        if type(v) is not dict:
            raise ProtocolError(f"{self.where}: expected {self.cls.__name__} map, got {_tname(v)}", "type")
        if v.keys() != self.keys:
            raise self.key_error(v)
        msg = self.fast(v)  # a nested message (Plan.solve) by its generated function too
        return msg if msg is not None else self.decode_fields(v)


def _compile_fast(schema: "_Schema") -> Callable[[dict[str, Any]], Any]:
    """The schema's common case as one generated function of a map whose keys are checked: ints, floats and
    arrays checked inline, the other fields by their decoders; None at the first doubt (a value to convert or
    an error to name), and `decode_fields` decides.  So it accepts exactly what `decode_fields` accepts
    unchanged, with far fewer Python calls (the feedback path decodes a message per tick and agent)."""
    env: dict[str, Any] = {"new": object.__new__, "cls": schema.cls, "put": _set, "frombuffer": np.frombuffer,
                           "F8": _F8, "isfinite": math.isfinite, "allfinite": np.isfinite,
                           "checks": schema.checks}
    body, arrays = [], []
    for k, ((name, tp), (_, dec)) in enumerate(zip(schema.cls.SCHEMA, schema.decoders)):  # type: ignore[attr-defined]
        base, marks = split(tp)
        shape = next((m for m in marks if isinstance(m, Shape)), None)
        v = f"f{k}"
        body.append(f"{v} = o[{name!r}]")
        if optional_of(tp) is None and base is int and shape is None:
            lo = 0
            for m in marks:
                lo = m.bound if isinstance(m, Ge) else m.bound + 1 if isinstance(m, Gt) else lo
            body.append(f"if type({v}) is not int or not {lo} <= {v} <= {_INT_MAX}: return None")
        elif optional_of(tp) is None and base is float and shape is None:
            cond = " and ".join([f"{v} {'>' if isinstance(m, Gt) else '>='} {m.bound!r}" for m in marks
                                 if isinstance(m, (Ge, Gt))] + [f"isfinite({v})"])
            body.append(f"if type({v}) is not float or not ({cond}): return None")
        elif shape is not None and _F8_NATIVE:
            nd = len(shape.dims)
            dims = ", ".join(f"{v}s[{i}]" for i in range(nd))
            body += [f"if type({v}) is not dict or len({v}) != 2: return None",
                     f"{v}s = {v}.get('shape'); {v}d = {v}.get('data')",
                     f"if type({v}s) is not list or len({v}s) != {nd} or type({v}d) is not bytes: return None"]
            body += [f"if type({v}s[{i}]) is not int or {v}s[{i}] < 1: return None" for i in range(nd)]
            body += [f"if len({v}d) != 8 * {' * '.join(f'{v}s[{i}]' for i in range(nd))}: return None",
                     f"{v} = frombuffer({v}d, F8)" + (f".reshape(({dims},))" if nd > 1 else "")]
            arrays.append(v)
        else:
            env[f"dec{k}"] = dec
            body.append(f"{v} = dec{k}({v})")
    if arrays:  # all arrays' values checked as one
        flat = f"{arrays[0]}d" if len(arrays) == 1 else " + ".join(f"{a}d" for a in arrays)
        body.append(f"if not allfinite(frombuffer({flat}, F8)).all(): return None")
    body.append("m = new(cls)")
    body += [f"put(m, {name!r}, f{k})" for k, (name, _) in enumerate(schema.cls.SCHEMA)]  # type: ignore[attr-defined]
    body += ["for c in checks:", "    c(m)", "return m"]
    src = "def fast(o):\n" + "".join(f"    {line}\n" for line in body)
    exec(compile(src, f"<fast decoder of {schema.where}>", "exec"), env)  # noqa: S102 - our own declarations
    return env["fast"]


def _shape_checks(where: str, declared: Any) -> Iterator[Callable[[Any], None]]:
    """One check per shape symbol that occurs more than once among the array fields."""
    dims = {name: m.dims for name, tp in declared for m in split(tp)[1] if isinstance(m, Shape)}
    uses: dict[str, list[tuple[str, int, int]]] = {}
    for name, axes in dims.items():
        for axis, text in enumerate(axes):
            sym, _, k = text.partition("+")
            uses.setdefault(sym.strip(), []).append((name, axis, int(k or 0)))
    for group in (g for g in uses.values() if len(g) > 1):
        names = tuple(dict.fromkeys(n for n, _, _ in group))
        expected = " and ".join(str(tuple(dims[n])).replace("'", "") for n in names)

        def check(msg: Any, group: list[tuple[str, int, int]] = group, names: tuple[str, ...] = names,
                  expected: str = expected) -> None:
            if len({getattr(msg, n).shape[axis] - k for n, axis, k in group}) > 1:
                shapes = ", ".join(f"{n} has shape {getattr(msg, n).shape}" for n in names)
                raise ProtocolError(f"{where}: {shapes}: not {expected}", "shape")

        yield check


def _cross_checks(where: str, declared: Any) -> Iterator[Callable[[Any], None]]:
    """One check per field declared against another: Excludes (a tuple without it), Below (an int below it)."""
    names = {name for name, _ in declared}
    for name, tp in declared:
        for m in split(tp)[1]:
            if isinstance(m, (Excludes, Below)):
                assert m.other in names, f"{where}.{name}: {type(m).__name__} names no field {m.other!r}"

                def check(msg: Any, name: str = name, other: str = m.other, below: bool = isinstance(m, Below)) -> None:
                    mine, value = getattr(msg, name), getattr(msg, other)
                    if below and not mine < value:
                        raise ProtocolError(f"{where}.{name}: {mine} is not below {other} {value}", "range")
                    if not below and value in mine:
                        raise ProtocolError(f"{where}.{name}: contains {other} {value}", "range")

                yield check


def _to_wire(value: Any) -> Any:
    """A field value as msgpack data, before validation."""
    if isinstance(value, np.ndarray):
        return {"shape": list(value.shape), "data": value.astype(_F8, copy=False).tobytes()}
    if isinstance(value, _Message):
        return {name: _to_wire(getattr(value, name)) for name, _ in value.SCHEMA}
    if isinstance(value, tuple):
        return [_to_wire(x) for x in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


_RESERVED = frozenset({"v", "k"})
_SCHEMAS: dict[type, _Schema] = {cls: _Schema(cls, cls.__name__) for cls in MESSAGE_TYPES.values()}
_TOP_KEYS: dict[type, frozenset[str]] = {cls: s.keys | _RESERVED for cls, s in _SCHEMAS.items()}
assert all(not s.keys & _RESERVED for s in _SCHEMAS.values()), "a field is named v or k"
_SEQ_FIELD: dict[type, str] = {
    cls: name for cls in _SCHEMAS for name, tp in cls.SCHEMA if any(isinstance(m, Seq) for m in split(tp)[1])
}


def _parse_top(obj: Any) -> Message:
    if type(obj) is not dict:
        raise ProtocolError(f"top level must be a map, got {_tname(obj)}", "malformed")
    if "v" not in obj:
        raise ProtocolError("missing schema version 'v'", "version")
    v = obj["v"]
    if type(v) is not int:
        raise ProtocolError(f"schema version must be int, got {_tname(v)}", "version")
    if v != SCHEMA_VERSION:
        raise ProtocolError(f"unsupported schema version {_short(v)} (expected {SCHEMA_VERSION})", "version")
    if "k" not in obj:
        raise ProtocolError("missing message tag 'k'", "tag")
    tag = obj["k"]
    if type(tag) is not str:
        raise ProtocolError(f"message tag must be str, got {_tname(tag)}", "tag")
    cls = MESSAGE_TYPES.get(tag)
    if cls is None:
        raise ProtocolError(f"unknown message tag {_short(tag)}", "tag")
    schema = _SCHEMAS[cls]
    if obj.keys() != _TOP_KEYS[cls]:
        raise schema.key_error(obj, _RESERVED)
    msg = schema.fast(obj)
    return msg if msg is not None else schema.decode_fields(obj)


def _pairs_to_dict(pairs: list[tuple[Any, Any]]) -> dict[Any, Any]:
    d = dict(pairs)
    if len(d) != len(pairs):
        raise ProtocolError("duplicate key in map", "malformed")
    return d


_LIMITS = dict(raw=False, strict_map_key=True, use_list=True, max_bin_len=MAX_PAYLOAD, max_str_len=MAX_PAYLOAD,
               max_array_len=MAX_PAYLOAD, max_map_len=MAX_PAYLOAD, max_ext_len=0)


def _unpack(data: bytes) -> Any:
    """The payload's msgpack value; a map with a duplicate key is an error.  Fast path: unpacked in C, it is
    accepted when it packs back to the same bytes (what `encode` emits always does), which no payload with a
    duplicate key can (one of its entries is gone); anything else is unpacked again entry by entry."""
    try:
        obj = msgpack.unpackb(data, **_LIMITS)
        if msgpack.packb(obj, use_bin_type=True, use_single_float=False) == data:
            return obj
    except Exception:  # noqa: BLE001 - the strict path below raises the error to report
        pass
    return msgpack.unpackb(data, object_pairs_hook=_pairs_to_dict, **_LIMITS)


def encode(msg: Message) -> bytes:
    """Validate ``msg`` and return its msgpack encoding (deterministic)."""
    cls = type(msg)
    schema = _SCHEMAS.get(cls)
    if schema is None:
        raise ProtocolError(f"cannot encode {cls.__name__}: not a top-level message", "type")
    try:
        wire: dict[str, Any] = {"v": SCHEMA_VERSION, "k": cls.TAG, **_to_wire(msg)}
        checked = schema.fast(wire)  # accepts exactly what decode_fields accepts unchanged
        if checked is None:
            schema.decode_fields(wire)
        data = msgpack.packb(wire, use_bin_type=True, use_single_float=False)
    except ProtocolError:
        raise
    except Exception as e:
        raise ProtocolError(f"{cls.__name__}: cannot encode ({type(e).__name__}: {_clip(str(e))})", "type") from e
    if len(data) > MAX_PAYLOAD:
        raise ProtocolError(
            f"encoded {cls.__name__} is {len(data)} bytes, exceeds MAX_PAYLOAD {MAX_PAYLOAD}", "size"
        )
    if checked is not None and cls.TAG in _OWN_TAGS:
        _own_put(data, checked)
    return data  # type: ignore[no-any-return]


# Plans this process encoded, and the messages encode's check made of them: `decode` of the same bytes returns that
# message (the one decode would build: the check is decode's own function, on the map the bytes unpack to). A
# process hosting an agent and its neighbours receives its own plans back from Zenoh: 25 of the 71 plans an agent
# process of grid100 decoded per step were its own.
_OWN_TAGS = frozenset({"plan", "unchanged"})
_OWN_MAX = 256
_own: dict[bytes, Any] = {}
_own_lock = threading.Lock()


def _own_put(data: bytes, msg: Any) -> None:
    # plans are encoded by an agent process's loop and by its feedback handler (candidates)
    _bounded_put(_own, _own_lock, data, msg, _OWN_MAX)


def _bounded_put(d: dict, lock: threading.Lock, key: Any, value: Any, cap: int) -> None:
    """d[key] = value as its newest entry, the oldest ones dropped past cap (a cache that input cannot grow)."""
    with lock:
        d.pop(key, None)
        d[key] = value
        while len(d) > cap:
            del d[next(iter(d))]


def encode_trusted(msg: Message) -> bytes:
    """`encode(msg)`, the same bytes, for a flat message built from checked values (`Message.trusted` on the
    feedback path): its types hold by construction, so only its floats are checked here (finite); anything
    else, or a failed check, goes through `encode`, which names the error."""
    cls = type(msg)
    plan = _FLAT.get(cls)
    if plan is None:
        return encode(msg)
    wire: dict[str, Any] = {"v": SCHEMA_VERSION, "k": cls.TAG}
    for name, kind in plan:
        v = getattr(msg, name)
        if kind == "a":
            if type(v) is not np.ndarray or v.dtype != _F8 or not _finite(v):
                return encode(msg)
            wire[name] = {"shape": list(v.shape), "data": v.tobytes()}
        elif kind == "t":
            wire[name] = list(v)
        else:
            if kind == "f" and not (type(v) is float and math.isfinite(v)):
                return encode(msg)
            wire[name] = v
    try:
        data = msgpack.packb(wire, use_bin_type=True, use_single_float=False)
    except Exception:  # noqa: BLE001 - e.g. a NumPy integer: encode converts or names it
        return encode(msg)
    return data if len(data) <= MAX_PAYLOAD else encode(msg)  # type: ignore[no-any-return]


def _flat_plan(cls: type) -> tuple[tuple[str, str], ...] | None:
    """(field, kind) of a message of arrays ('a'), unbounded floats ('f'), tuples ('t') and ints ('i') only;
    None for any other (nested, optional, str, bounded float): `encode_trusted` then is `encode`."""
    out = []
    for name, tp in cls.SCHEMA:
        if optional_of(tp) is not None:
            return None
        base, marks = split(tp)
        if any(isinstance(m, Shape) for m in marks):
            out.append((name, "a"))
        elif base is float and not any(isinstance(m, (Ge, Gt)) for m in marks):
            out.append((name, "f"))
        elif typing.get_origin(base) is tuple:
            out.append((name, "t"))
        elif base is int:
            out.append((name, "i"))
        else:
            return None
    return tuple(out)


_FLAT = {cls: plan for cls in MESSAGE_TYPES.values() if (plan := _flat_plan(cls)) is not None}


_last: tuple[Any, Any] = (None, None)  # the last payload parsed and its message (messages are never mutated)


def _parse(data: bytes | bytearray) -> Any:
    try:
        obj = _unpack(data)
    except ProtocolError:
        raise
    except Exception as e:
        detail = f": {_clip(str(e))}" if str(e) else ""
        raise ProtocolError(f"not valid msgpack ({type(e).__name__}{detail})") from e
    try:
        return _parse_top(obj)
    except ProtocolError:
        raise
    except Exception as e:
        raise ProtocolError(f"invalid message ({type(e).__name__}: {_clip(str(e))})") from e


def decode(
    data: bytes,
    *,
    expect: type | tuple[type, ...] | None = None,
    key_agent_id: int | None = None,
    after: int | None = None,
) -> Message:
    """Decode and validate one message; raise :class:`ProtocolError` on any bad input.

    ``expect``: required message class (or a tuple of the classes allowed). ``key_agent_id``: the agent id of the
    key the payload arrived on; the message's ``agent_id`` must match
    (ignored for types without one). ``after``: the last accepted value of the
    message's ``Seq`` field (Plan.step, State.tick, Command.tick); anything
    ``<= after`` is stale (ignored for types without one).
    Pass Zenoh payloads as ``sample.payload.to_bytes()``.
    """
    allowed = expect if isinstance(expect, tuple) else (expect,)
    if expect is not None and not all(c in _SCHEMAS for c in allowed):
        raise TypeError(f"expect must be one of {[c.__name__ for c in _SCHEMAS]}, got {expect!r}")
    if isinstance(data, memoryview):
        data = data.tobytes()
    if not isinstance(data, (bytes, bytearray)):
        raise ProtocolError(f"payload must be bytes, got {_tname(data)}", "type")
    if len(data) > MAX_PAYLOAD:
        raise ProtocolError(f"payload of {len(data)} bytes exceeds MAX_PAYLOAD {MAX_PAYLOAD}", "size")
    global _last
    if type(data) is bytes and data is _last[0]:
        msg = _last[1]  # the same payload handed to several hosted agents: parsed and checked once
    else:
        msg = _own.get(data) if type(data) is bytes and _own else None
        if msg is None:
            msg = _parse(data)
        if type(data) is bytes:
            _last = (data, msg)
    cls = type(msg)
    if expect is not None and cls not in allowed:
        raise ProtocolError(f"expected {' or '.join(c.__name__ for c in allowed)}, got {cls.__name__}", "tag")
    if key_agent_id is not None and hasattr(msg, "agent_id"):
        if msg.agent_id != key_agent_id:
            raise ProtocolError(f"agent id {msg.agent_id} arrived on key of agent {key_agent_id}", "agent_id")
    if after is not None and cls in _SEQ_FIELD:
        name = _SEQ_FIELD[cls]
        step = getattr(msg, name)
        if step <= after:
            raise ProtocolError(f"stale {name} {step} <= last accepted {after}", "stale")
    return msg



_UINT = {0xCC: (1, 0x80), 0xCD: (2, 0x100), 0xCE: (4, 0x10000), 0xCF: (8, 0x100000000)}  # tag: width, least value


class Template:
    """One message's encoding with its varying fields cut out (its sequence number, its unbounded floats, its
    arrays' values): a later payload that equals it byte for byte outside them is decoded by slicing. On the
    feedback path every tick's States and every process's Commands differ from the last only there.
    `match` returns what `decode` returns for the payloads it takes (canonical ints, finite floats and arrays
    in the same fields of the same shapes), and None for any other: `decode` then decides (the property test in
    tests/test_protocol.py)."""

    __slots__ = ("cls", "fixed", "parts", "tail", "names", "_top", "_nest", "_nest_render", "_native")

    def __init__(self, msg: Message, data: bytes):
        self.cls = type(msg)
        self.fixed = {name: getattr(msg, name) for name, _ in msg.SCHEMA}
        wire = {"v": SCHEMA_VERSION, "k": msg.TAG, **_to_wire(msg)}
        pack = lambda v: msgpack.packb(v, use_bin_type=True, use_single_float=False)  # noqa: E731
        body = b"".join(pack(k) + pack(v) for k, v in wire.items())
        if not data.endswith(body):
            raise ValueError("not the canonical encoding of this message")
        head = data[:len(data) - len(body)]
        kinds, nested = _TEMPLATE_FIELDS[self.cls], _TEMPLATE_NESTED[self.cls]
        self.parts: list[tuple[bytes, Any, str, Any]] = []  # (bytes before, field or (field, its field[, i]), kind, shape)
        for k, v in wire.items():
            kind = kinds.get(k)
            if kind is None and k in nested and type(v) is dict:  # a nested message's own varying fields (Plan.solve)
                inner = nested[k]
                head += pack(k) + _header(pack(v), b"".join(pack(a) + pack(b) for a, b in v.items()))
                for ik, iv in v.items():
                    ikind = inner.get(ik)
                    if ikind is None or (ikind[-1] == "*" and type(iv) is not list):
                        head += pack(ik) + pack(iv)
                    elif ikind[-1] == "*":  # a tuple of floats: its length fixed, each value varying
                        head += pack(ik) + _header(pack(iv), b"".join(pack(x) for x in iv))
                        for j in range(len(iv)):
                            self.parts.append((head, (k, ik, j), ikind[0], None))
                            head = b""
                    else:
                        self.parts.append((head + pack(ik), (k, ik), ikind, None))
                        head = b""
            elif kind is None:
                head += pack(k) + pack(v)
            elif kind == "a":
                whole = pack(v)
                head += pack(k) + whole[:len(whole) - len(v["data"])]
                shape = tuple(v["shape"])
                count = math.prod(shape)  # small arrays checked finite through struct: no NumPy call
                self.parts.append((head, k, kind, (shape, count, struct.Struct(f"<{count}d").unpack_from
                                                   if count <= 32 else None)))
                head = b""
            else:
                self.parts.append((head + pack(k), k, kind, None))
                head = b""
        self.tail = head
        for _, name, _, _ in self.parts:
            if type(name) is str:
                del self.fixed[name]  # a nested message stays in `fixed` whole: render takes only that one
        self.names = tuple(name for _, name, _, _ in self.parts)  # the varying fields, in order
        self._top = [(i, name) for i, name in enumerate(self.names) if type(name) is str]
        nest: dict = {}  # field -> (its class, its fixed values, [(its field, index or indices among the values)])
        for i, name in enumerate(self.names):
            if type(name) is tuple:
                k, ik = name[0], name[1]
                inner = getattr(msg, k)
                cls_in, fixed_in, fields = nest.setdefault(k, (type(inner), {n: getattr(inner, n)
                                                                         for n, _ in inner.SCHEMA}, {}))
                if len(name) == 3:
                    fields.setdefault(ik, []).append(i)
                else:
                    fields[ik] = i
        self._nest = [(k, c, f, [(n, tuple(ix) if type(ix) is list else ix) for n, ix in fields.items()])
                      for k, (c, f, fields) in nest.items()]
        # render's checks of a nested message: its class, its fixed fields, its tuples' lengths
        self._nest_render = {k: (c, [(n, v) for n, v in f.items() if n not in fields],
                                 [(n, len(ix)) for n, ix in fields.items() if type(ix) is list])
                             for k, (c, f, fields) in nest.items()}
        self._native = None  # match's scanner in C (_native_scan), made at the first match

    @classmethod
    def of(cls, msg: Message, data: bytes) -> "Template | None":
        """The template of a decoded message and its payload; None where none applies (no varying field, or a
        payload that is not `encode`'s)."""
        if not _TEMPLATE_FIELDS.get(type(msg)) or not _F8_NATIVE:
            return None
        try:
            return cls(msg, data)
        except ValueError:
            return None

    def match(self, data: bytes) -> Any:
        global _last
        if data is _last[0]:
            return _last[1] if type(_last[1]) is self.cls else None  # one payload for several hosted agents
        nat = self._native
        if nat is None:
            nat = self._native = _native_scan(self)
        values = nat(data) if nat else self.scan(data)
        if values is None:
            return None
        msg = object.__new__(self.cls)
        for name, v in self.fixed.items():
            _set(msg, name, v)
        for i, name in self._top:
            _set(msg, name, values[i])
        for k, cls_in, fixed_in, fields in self._nest:
            inner = object.__new__(cls_in)
            for name, v in fixed_in.items():
                _set(inner, name, v)
            for name, ix in fields:
                _set(inner, name, values[ix] if type(ix) is int else tuple([values[i] for i in ix]))
            _set(msg, k, inner)
        _last = (data, msg)
        return msg

    def scan(self, data: bytes, floats: bool = False) -> list | None:
        """The varying fields of a payload `match` takes, in the order of `parts` (arrays as read-only views of
        `data`; with floats, arrays of at most 32 values as tuples of Python floats), without the message; None
        for one it gives way on."""
        pos, n = 0, len(data)
        if n > MAX_PAYLOAD:
            return None
        values, arrays = [], []
        for before, name, kind, shape in self.parts:
            if not data.startswith(before, pos):
                return None
            pos += len(before)
            if pos >= n:
                return None
            if kind == "i":
                b = data[pos]
                if b < 0x80:
                    v, pos = b, pos + 1
                else:
                    w, least = _UINT.get(b, (0, 0))
                    v = int.from_bytes(data[pos + 1:pos + 1 + w], "big")
                    if not w or pos + 1 + w > n or v < least or v > _INT_MAX:
                        return None
                    pos += 1 + w
            elif kind == "f" or kind == "g":  # g: a float >= 0 (Ge(0))
                if data[pos] != 0xCB or pos + 9 > n:
                    return None
                v = _unpack_f8(data, pos + 1)[0]
                if not math.isfinite(v) or (kind == "g" and not v >= 0):
                    return None
                pos += 9
            else:
                shape, count, unpack = shape
                if pos + 8 * count > n:
                    return None
                if unpack is not None:
                    v = unpack(data, pos)
                    if not all(map(math.isfinite, v)):
                        return None
                    if not floats or len(shape) > 1:
                        v = np.frombuffer(data, _F8, count, pos)
                else:
                    v = np.frombuffer(data, _F8, count, pos)
                    arrays.append(v)
                if len(shape) > 1:
                    v = v.reshape(shape)
                pos += 8 * count
            values.append(v)
        if pos + len(self.tail) != n or not data.endswith(self.tail):
            return None
        for a in arrays:
            if not _finite(a):
                return None
        return values

    def render(self, msg: Message) -> bytes | None:
        """`encode(msg)`, the same bytes, for a message whose fixed fields are the template's and whose varying
        ones are of its shapes and valid; None for any other (`encode` then names what is wrong)."""
        if type(msg) is not self.cls:
            return None
        nest = self._nest_render
        for name, v in self.fixed.items():
            if name in nest:  # a nested message: its class and fixed fields; its numbers are rendered
                inner, (cls_in, fixed_in, tuples) = getattr(msg, name), nest[name]
                if type(inner) is not cls_in or any(getattr(inner, n) != fv for n, fv in fixed_in) \
                        or any(type(t := getattr(inner, n)) is not tuple or len(t) != k for n, k in tuples):
                    return None
            elif getattr(msg, name) != v:
                return None
        return self.render_values([getattr(msg, name) if type(name) is str else _nested_value(msg, name)
                                   for name in self.names])

    def render_values(self, values: list) -> bytes | None:
        """`render` of the message with the template's fixed fields and `values` as its varying ones, in the
        order of `parts`: arrays as float64 NumPy arrays of the template's shapes, or, for 1-D ones, as sequences
        of Python floats (no NumPy call); None for values it does not take."""
        if len(values) != len(self.parts):
            return None
        pieces = []
        for (before, _, kind, extra), v in zip(self.parts, values):
            pieces.append(before)
            if kind == "i":
                if type(v) is not int or not 0 <= v <= _INT_MAX:
                    return None
                pieces.append(_pack_int(v))
            elif kind == "f" or kind == "g":
                if type(v) is not float or not math.isfinite(v) or (kind == "g" and not v >= 0):
                    return None
                pieces.append(_pack_f8(v))
            elif type(v) is np.ndarray:
                shape, count, unpack = extra
                if v.dtype != _F8 or v.shape != shape:
                    return None
                b = v.tobytes()
                if not (all(map(math.isfinite, unpack(b))) if unpack is not None else _finite(v)):
                    return None
                pieces.append(b)
            else:
                shape, count, _ = extra
                try:
                    if len(shape) != 1 or len(v) != count or not all(map(math.isfinite, v)):
                        return None
                    pieces.append(_pack_f8s(count)(*v))
                except (TypeError, OverflowError, struct.error):  # not a sequence of floats
                    return None
        pieces.append(self.tail)
        data = b"".join(pieces)
        return data if len(data) <= MAX_PAYLOAD else None


def _template_fields(cls: type) -> dict[str, str]:
    """The fields a template lets vary: the sequence number ('i'), unbounded floats ('f'), arrays ('a')."""
    out = {}
    for name, tp in cls.SCHEMA:
        if optional_of(tp) is not None:
            continue
        base, marks = split(tp)
        if any(isinstance(m, Shape) for m in marks):
            out[name] = "a"
        elif base is int and any(isinstance(m, Seq) for m in marks) and not any(
                isinstance(m, (Ge, Gt, Below)) for m in marks):
            out[name] = "i"
        elif base is float and not any(isinstance(m, (Ge, Gt)) for m in marks):
            out[name] = "f"
    involved = {m.other for _, tp in cls.SCHEMA for m in split(tp)[1] if isinstance(m, (Excludes, Below))}
    return {k: v for k, v in out.items() if k not in involved}  # a cross-checked field stays fixed


def _native_scan(t: Template):
    """`t.scan(data)` in C (protocol/native.py's Scanner of protocol/scan.c: the same checks, the same values;
    arrays as read-only views of a copy of the call's own), or False where there is no C scanner (no compiler,
    TUBEMPC_TICK=python) or the template has a field scan.c does not take. Any thread may call it: each has its
    own Scanner (its buffers)."""
    from . import native  # here: native builds scan.c through the cache, at the first match of a process
    first = native.Scanner.of(t)
    if first is None:
        return False
    local = threading.local()
    local.sc = first
    steps = []  # per part, in order: (0, index) an int | (1, index) a float | (2, start, end, shape) an array
    for _, name, kind, extra in t.parts:
        where = first.at[name]
        steps.append((0, where[1]) if kind == "i" else (1, where[1]) if kind in ("f", "g")
                     else (2, where[1], where[1] + where[2], extra[0] if len(extra[0]) > 1 else None))

    def scan(data: bytes) -> list | None:
        if type(data) is not bytes:
            return t.scan(data)
        sc = getattr(local, "sc", None)
        if sc is None:
            sc = local.sc = native.Scanner.of(t)
        got = sc.scan(data)
        if got is None:
            return None
        il, f, values = got[0].tolist(), got[1].copy(), []
        for st in steps:
            if st[0] == 0:
                values.append(il[st[1]])
            elif st[0] == 1:
                values.append(float(f[st[1]]))
            else:
                v = f[st[1]:st[2]] if st[3] is None else f[st[1]:st[2]].reshape(st[3])
                v.flags.writeable = False
                values.append(v)
        return values
    return scan


class KeyTemplates:
    """The template of the last payload decoded on each key, for the next one there: a neighbour's plans have
    the same shape every step and new values (Plan.solve's times and counts among them), so `decode` of a later
    one is by its template (`Template.match`: what `decode` returns, or it gives way) and else by `decode`,
    whose message makes the key's template anew. Bounded (the oldest key goes first); one per process."""

    def __init__(self, cap: int = 1024):
        self._by_key: dict[str, Template] = {}
        self._cap = cap
        self._lock = threading.Lock()

    def decode(self, key: str, data: bytes, expect: type | tuple[type, ...], key_agent_id: int | None = None):
        t, missed = self._by_key.get(key), False
        if t is not None and type(data) is bytes and data is not _last[0] and data not in _own:
            msg = t.match(data)  # its fixed fields hold the agent id and the class decode checked on this key
            if msg is not None and (type(msg) is expect if isinstance(expect, type) else type(msg) in expect):
                return msg
            missed = True
        msg = decode(data, expect=expect, key_agent_id=key_agent_id)
        if type(data) is bytes and (t is None or t.cls is not type(msg) or missed):
            made = Template.of(msg, data)
            if made is not None:
                _bounded_put(self._by_key, self._lock, key, made, self._cap)
        return msg


def _float_kind(marks: tuple) -> str | None:
    """'f' for an unbounded float, 'g' for one >= 0, None for any other bound (it stays fixed)."""
    bounds = [m for m in marks if isinstance(m, (Ge, Gt, Below))]
    if not bounds:
        return "f"
    return "g" if all(type(m) is Ge and m.bound == 0 for m in bounds) else None


def _nested_fields(cls: type) -> dict[str, dict[str, str]]:
    """For each optional nested message field of `cls` (Plan.solve), the fields of it a template lets vary:
    ints of the default range ('i'), floats unbounded ('f') or >= 0 ('g'), tuples of such floats ('f*', 'g*':
    the length fixed, each value varying). Its other fields, and the nested message's presence, stay fixed."""
    out = {}
    for name, tp in cls.SCHEMA:
        inner = optional_of(tp)
        if not (isinstance(inner, type) and issubclass(inner, _Message)):
            continue
        kinds = {}
        for n, t in inner.SCHEMA:
            if optional_of(t) is not None:
                continue
            base, marks = split(t)
            if base is int and not any(isinstance(m, (Ge, Gt, Below)) for m in marks):
                kinds[n] = "i"
            elif base is float and (k := _float_kind(marks)) is not None:
                kinds[n] = k
            elif typing.get_origin(base) is tuple and len(args := typing.get_args(base)) == 2 and args[1] is Ellipsis:
                eb, em = split(args[0])
                if eb is float and (k := _float_kind(em)) is not None:
                    kinds[n] = k + "*"
        involved = {m.other for _, t in inner.SCHEMA for m in split(t)[1] if isinstance(m, (Excludes, Below))}
        kinds = {k: v for k, v in kinds.items() if k not in involved}
        if kinds:
            out[name] = kinds
    return out


def _nested_value(msg: Message, name: tuple) -> Any:
    v = getattr(getattr(msg, name[0]), name[1])
    return v[name[2]] if len(name) == 3 else v


def _header(whole: bytes, body: bytes) -> bytes:
    """A packed map's or array's header: its bytes before its entries'."""
    if not whole.endswith(body):
        raise ValueError("not the canonical encoding of this message")
    return whole[:len(whole) - len(body)]


_TEMPLATE_FIELDS = {cls: _template_fields(cls) for cls in MESSAGE_TYPES.values()}
_TEMPLATE_NESTED = {cls: _nested_fields(cls) for cls in MESSAGE_TYPES.values()}
_unpack_f8 = struct.Struct(">d").unpack_from
_F8_BE = struct.Struct(">d").pack


def _pack_f8(v: float) -> bytes:
    return b"\xcb" + _F8_BE(v)  # msgpack float 64, as packb(use_single_float=False) writes every float


_pack_int = msgpack.packb  # a non-negative int in its shortest form


@functools.lru_cache(maxsize=256)
def _pack_f8s(count: int):
    """A 1-D array's values from Python floats, as NumPy's "<f8" bytes."""
    return struct.Struct(f"<{count}d").pack
