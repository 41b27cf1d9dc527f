"""Tests for protocol: keys, messages, codec."""

from __future__ import annotations

import dataclasses
import math
import pickle
import struct
from typing import Annotated, Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import tubempc.protocol as protocol
from tubempc.protocol import (
    MAX_PAYLOAD,
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    Announce,
    Command,
    Commands,
    Control,
    Plan,
    ProtocolError,
    Ready,
    SolveInfo,
    State,
    States,
    agent_id_of,
    codec,
    decode,
    encode,
    keys,
    validate_run_name,
)
from tubempc.protocol.messages import Excludes, FloatArray, Gt, Shape, Unchanged, _Message, message

SETTINGS = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
FEW = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])

SPECIAL = [0.0, -0.0, 5e-324, -5e-324, 2.2250738585072014e-308, 1.7976931348623157e308,
           -1.7976931348623157e308, 1e-310, 1.0, -1.0, math.pi]

finite = st.one_of(
    st.floats(allow_nan=False, allow_infinity=False, width=64),
    st.sampled_from(SPECIAL),
)
nonneg = finite.map(abs)
positive = st.floats(min_value=5e-324, allow_nan=False, allow_infinity=False) | st.sampled_from(
    [5e-324, 1e-300, 1.0, 1.7976931348623157e308]
)
ids = st.integers(min_value=1, max_value=2**63 - 1) | st.integers(min_value=1, max_value=50)
counts = st.integers(min_value=0, max_value=2**63 - 1) | st.integers(min_value=0, max_value=1000)
dims = st.integers(min_value=1, max_value=6)


def arrays(shape: Any) -> st.SearchStrategy[np.ndarray]:
    return hnp.arrays(np.float64, shape, elements=finite)


@st.composite
def announces(draw: st.DrawFn) -> Announce:
    x0 = draw(arrays(draw(dims)))
    return Announce(draw(ids), x0, draw(positive), draw(positive), draw(finite))


@st.composite
def states(draw: st.DrawFn) -> State:
    return State(draw(ids), draw(counts), draw(finite), draw(arrays(draw(dims))))


solve_infos = st.builds(
    SolveInfo, counts, st.text(max_size=20), counts, nonneg, st.booleans(), counts, counts
)


@st.composite
def plans(draw: st.DrawFn) -> Plan:
    h = draw(st.integers(min_value=1, max_value=25))
    n, m = draw(dims), draw(dims)
    return Plan(draw(ids), draw(counts), draw(finite), draw(finite),
                draw(arrays((h + 1, n))), draw(arrays((h, m))), draw(counts), draw(st.none() | solve_infos))


@st.composite
def commands(draw: st.DrawFn) -> Command:
    n, m = draw(dims), draw(dims)
    return Command(draw(ids), draw(counts), draw(arrays(m)), draw(arrays(n)), draw(arrays(m)), draw(counts))


@st.composite
def readies(draw: st.DrawFn) -> Ready:
    me = draw(ids)
    nb = draw(st.lists(ids.filter(lambda x: x != me), unique=True, max_size=10))
    return Ready(me, tuple(nb))


controls = st.builds(
    Control,
    st.sampled_from(sorted(protocol.CONTROL_KINDS)),
    st.lists(ids, unique=True, max_size=10).map(tuple),
    st.text(max_size=40),
)

@st.composite
def states_all(draw: st.DrawFn) -> States:
    return States(draw(counts), draw(finite), draw(arrays(draw(dims))), draw(counts))


@st.composite
def commands_all(draw: st.DrawFn) -> Commands:
    agents = draw(st.lists(ids, unique=True, min_size=1, max_size=5))
    n, m = sum(draw(dims) for _ in agents), sum(draw(dims) for _ in agents)
    return Commands(draw(counts), tuple(agents), draw(arrays(m)), draw(arrays(n)), draw(arrays(m)), draw(counts))


def test_commands_pack_and_unpack_are_inverse_and_keep_each_agents_values():
    cs = [Command(3, 7, np.array([1.0]), np.array([2.0, 3.0]), np.array([4.0]), 9),
          Command(5, 7, np.array([5.0, 6.0]), np.array([7.0]), np.array([8.0, 9.0]), 9)]
    msg = decode(encode(Commands.pack(cs)), expect=Commands)
    assert msg.ids == (3, 5) and msg.tick == 7 and msg.u.tolist() == [1.0, 5.0, 6.0]
    assert msg.unpack([(2, 1), (1, 2)]) == cs
    with pytest.raises(ValueError, match="different ticks"):
        Commands.pack([cs[0], dataclasses.replace(cs[1], tick=8)])


messages = st.one_of(announces(), states(), states_all(), plans(), commands(), commands_all(), readies(), controls)


def assert_bit_exact(a: Any, b: Any) -> None:
    assert type(a) is type(b)
    assert a == b
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert y.dtype == np.float64 and x.shape == y.shape and not y.flags.writeable
            assert x.astype("<f8").tobytes() == y.astype("<f8").tobytes()
        elif isinstance(x, float):
            assert type(y) is float and math.copysign(1.0, x) == math.copysign(1.0, y)
        elif isinstance(x, SolveInfo):
            assert_bit_exact(x, y)


# ---------------------------------------------------------------- round trips


@SETTINGS
@given(messages)
def test_round_trip_exact(msg: Any) -> None:
    data = encode(msg)
    assert len(data) <= MAX_PAYLOAD
    own = decode(bytes(bytearray(data)), expect=type(msg))  # a plan: the message encode's check made (codec._own)
    codec._own.clear()
    out = decode(bytes(bytearray(data)), expect=type(msg))  # parsed
    assert_bit_exact(msg, out)
    assert_bit_exact(out, own)
    assert encode(out) == data


@SETTINGS
@given(messages)
def test_encoding_deterministic(msg: Any) -> None:
    copy = dataclasses.replace(msg)
    assert encode(msg) == encode(msg) == encode(copy)


@SETTINGS
@given(messages)
def test_key_and_after_accept_valid(msg: Any) -> None:
    aid = getattr(msg, "agent_id", None)
    step = getattr(msg, "step", getattr(msg, "tick", None))
    after = None if step is None or step == 0 else step - 1
    assert decode(encode(msg), key_agent_id=aid, after=after) == msg


def test_wire_layout() -> None:
    p = Plan(3, 7, 1.5, 0.1, np.zeros((3, 2)), np.ones((2, 1)))
    wire = msgpack.unpackb(encode(p), raw=False)
    assert list(wire)[:2] == ["v", "k"]
    assert wire["v"] == SCHEMA_VERSION and wire["k"] == "plan"
    assert wire["x_bar"] == {"shape": [3, 2], "data": np.zeros((3, 2)).astype("<f8").tobytes()}
    assert set(MESSAGE_TYPES) == {"announce", "state", "states", "plan", "unchanged", "cmd", "cmds", "ready", "control"}


def _f8(*values: float) -> bytes:
    return struct.pack(f"<{len(values)}d", *values)


def test_plain_msgpack_sees_documented_structure() -> None:
    cmd = Command(2, 4, np.array([0.1]), np.array([1.0, 2.0]), np.array([-0.0]))
    wire = msgpack.unpackb(encode(cmd), raw=False, strict_map_key=True)
    assert wire == {
        "v": SCHEMA_VERSION, "k": "cmd", "agent_id": 2, "tick": 4,
        "u": {"shape": [1], "data": _f8(0.1)}, "x_bar": {"shape": [2], "data": _f8(1.0, 2.0)},
        "u_bar": {"shape": [1], "data": _f8(-0.0)}, "run_id": 0,
    }
    assert list(wire) == ["v", "k", *(f.name for f in dataclasses.fields(Command))]
    plan = Plan(3, 7, 1.5, 0.1, np.arange(6.0).reshape(3, 2), np.array([[1.0], [2.0]]),
                solve=SolveInfo(7, "solved", 12, 0.003, False, 0, 1))
    assert msgpack.unpackb(encode(plan), raw=False) == {
        "v": SCHEMA_VERSION, "k": "plan", "agent_id": 3, "step": 7, "t": 1.5, "z_tilde": 0.1,
        "x_bar": {"shape": [3, 2], "data": _f8(0.0, 1.0, 2.0, 3.0, 4.0, 5.0)},
        "u_bar": {"shape": [2, 1], "data": _f8(1.0, 2.0)}, "run_id": 0,
        "solve": {"step": 7, "status": "solved", "iterations": 12, "solve_time_s": 0.003, "fallback": False,
                  "late_plans": 0, "rejected": 1, "solver": "", "attempt_times_s": []},
    }
    assert msgpack.unpackb(encode(Ready(1, (3, 2), 9)), raw=False) == {"v": SCHEMA_VERSION, "k": "ready",
                                                                        "agent_id": 1, "neighbours": [3, 2], "run_id": 9,
                                                                        "from_step": 0}
    assert msgpack.unpackb(encode(Control("start", (1, 2))), raw=False) == {
        "v": SCHEMA_VERSION, "k": "control", "kind": "start", "roster": [1, 2], "reason": "", "clock": "lockstep",
        "run_id": 0}


def test_hand_built_payload_decodes() -> None:
    payload = msgpack.packb({  # fields in another order than declared, as another implementation may send
        "u_bar": {"data": _f8(5.0, 6.0), "shape": [2, 1]}, "x_bar": {"shape": [3, 1], "data": _f8(1.0, 2.0, 3.0)},
        "z_tilde": 0.25, "t": 2, "step": 9, "agent_id": 4, "k": "plan", "v": SCHEMA_VERSION, "run_id": 5,
        "solve": None,
    }, use_bin_type=True)
    out = decode(payload, expect=Plan, key_agent_id=4, after=8)
    assert_bit_exact(out, Plan(4, 9, 2.0, 0.25, [[1.0], [2.0], [3.0]], [[5.0], [6.0]], 5))
    state = msgpack.packb({"v": SCHEMA_VERSION, "k": "state", "agent_id": 1, "tick": 0, "t": 0.0, "run_id": 0,
                           "x": {"shape": [2], "data": _f8(math.pi, -1e-310)}}, use_bin_type=True)
    assert_bit_exact(decode(state), State(1, 0, 0.0, np.array([math.pi, -1e-310])))


def test_docs_rendered_from_declaration() -> None:
    for cls in [*MESSAGE_TYPES.values(), SolveInfo]:
        lines = cls.__doc__.splitlines()
        for f in dataclasses.fields(cls):
            assert any(line.startswith(f"    {f.name}: ") for line in lines), (cls, f.name)
    assert "    x_bar: float64[H+1, n]" in Plan.__doc__.splitlines()
    assert "    agent_id: int >= 1" in Plan.__doc__.splitlines()
    assert "    solve: SolveInfo map or nil (default None)" in Plan.__doc__.splitlines()
    assert "    neighbours: list of (int >= 1), distinct, without agent_id" in Ready.__doc__.splitlines()


@message(None)
class _Probe(_Message):
    """A declaration exercising the markers no message uses yet."""

    count: Annotated[int, Gt(2)]
    maybe: int | None
    a: Annotated[FloatArray, Shape("k+2")]
    b: Annotated[FloatArray, Shape("k", "k")]
    ids: Annotated[tuple[int, ...], Excludes("count")]


def test_generic_codec_of_a_new_declaration() -> None:
    schema = codec._Schema(_Probe, "Probe")
    good = {"count": 3, "maybe": None, "a": _arr([4], [1, 2, 3, 4]), "b": _arr([2, 2], [1, 2, 3, 4]), "ids": [1, 1]}
    out = schema.decode_map(good)
    assert out == _Probe(3, None, [1, 2, 3, 4], [[1, 2], [3, 4]], (1, 1))
    assert schema.decode_map({**good, "maybe": 5}).maybe == 5
    cases = [
        ({**good, "count": 2}, "Probe.count: 2 out of range [3, 2**63-1]", "range"),
        ({**good, "maybe": "x"}, "Probe.maybe: expected int, got str", "type"),
        ({**good, "b": _arr([2, 3], [0] * 6)}, "Probe: a has shape (4,), b has shape (2, 3): not (k+2,) and (k, k)",
         "shape"),
        ({**good, "a": _arr([3], [0] * 3)}, "Probe: a has shape (3,), b has shape (2, 2)", "shape"),
        ({**good, "ids": [1, 3]}, "Probe.ids: contains count 3", "range"),
        ({**good, "extra": 1}, "Probe: unexpected field 'extra'", "field"),
        ([], "Probe: expected _Probe map, got list", "type"),
    ]
    for wire, fragment, category in cases:
        with pytest.raises(ProtocolError) as info:
            schema.decode_map(wire)
        assert fragment in info.value.reason and info.value.category == category, info.value.reason


def test_but_changes_fields_shares_the_rest_and_encode_still_checks() -> None:
    s = State(1, 4, 0.4, [1.0, 2.0])
    t = s.but(tick=5, run_id=9)
    assert (t.tick, t.run_id, t.t) == (5, 9, 0.4) and t.x is s.x and s.tick == 4  # the original unchanged
    assert decode(encode(t)) == t
    with pytest.raises(ProtocolError):
        encode(s.but(tick=-1))  # no checks in but; encode validates the whole


def test_messages_copy_and_freeze() -> None:
    x = np.array([1.0, 2.0])
    s = State(1, 0, 0.0, x)
    x[0] = 99.0
    assert s.x[0] == 1.0
    with pytest.raises(ValueError):
        s.x[0] = 5.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.tick = 3  # type: ignore[misc]
    assert State(1, 0, 0.0, [1, 2]) == State(1, 0, 0.0, np.array([1.0, 2.0]))
    assert State(1, 0, 0.0, [1, 2]) != State(1, 0, 0.0, [1, 2, 3])
    assert State(1, 0, 0.0, [1, 2]) != State(2, 0, 0.0, [1, 2])


def test_int_for_float_field_accepted() -> None:
    wire = _wire(State(1, 0, 0.0, [1.0]))
    wire["t"] = 3
    out = decode(_pack(wire))
    assert type(out.t) is float and out.t == 3.0


# --------------------------------------------------------------- robustness


@SETTINGS
@given(st.binary(max_size=600))
def test_random_bytes_only_protocol_error(data: bytes) -> None:
    try:
        msg = decode(data)
    except ProtocolError as e:
        assert e.reason
    else:
        assert encode(msg)


msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(min_value=-(2**63), max_value=2**64 - 1)
    | st.floats(width=64) | st.text(max_size=10) | st.binary(max_size=24),
    lambda inner: st.lists(inner, max_size=5)
    | st.dictionaries(
        st.text(max_size=8) | st.sampled_from(["v", "k", "shape", "data"]), inner, max_size=5
    ),
    max_leaves=20,
)


@SETTINGS
@given(msgpack_values)
def test_random_msgpack_only_protocol_error(obj: Any) -> None:
    with pytest.raises(ProtocolError):
        decode(msgpack.packb(obj))


@SETTINGS
@given(messages, st.data())
def test_field_garbage_only_protocol_error(msg: Any, data: st.DataObject) -> None:
    wire = _wire(msg)
    name = data.draw(st.sampled_from(sorted(wire)))
    wire[name] = data.draw(msgpack_values)
    try:
        out = decode(_pack(wire))
    except ProtocolError:
        return
    # accepted: a valid message of the same type, the garbage (a value the field accepts) in that field alone, and
    # one that survives its own round trip
    assert type(out) is type(msg)
    kept = dataclasses.replace(msg, **{name: getattr(out, name)}) if hasattr(msg, name) else msg
    assert_bit_exact(kept, out)
    assert_bit_exact(out, decode(encode(out), expect=type(msg)))


mutation = st.one_of(
    st.tuples(st.just("flip"), st.integers(min_value=0), st.integers(min_value=0, max_value=7)),
    st.tuples(st.just("set"), st.integers(min_value=0), st.integers(min_value=0, max_value=255)),
    st.tuples(st.just("insert"), st.integers(min_value=0), st.integers(min_value=0, max_value=255)),
    st.tuples(st.just("delete"), st.integers(min_value=0), st.just(0)),
    st.tuples(st.just("truncate"), st.integers(min_value=0), st.just(0)),
)


def _mutate(data: bytearray, op: tuple[str, int, int]) -> bytearray:
    kind, pos, val = op
    if not data:
        return data
    i = pos % len(data)
    if kind == "flip":
        data[i] ^= 1 << val
    elif kind == "set":
        data[i] = val
    elif kind == "insert":
        data.insert(i, val)
    elif kind == "delete":
        del data[i]
    else:
        del data[i:]
    return data


@SETTINGS
@given(messages, st.lists(mutation, min_size=1, max_size=4))
def test_mutated_payloads(msg: Any, ops: list[tuple[str, int, int]]) -> None:
    data = bytearray(encode(msg))
    for op in ops:
        data = _mutate(data, op)
    try:
        out = decode(bytes(data))
    except ProtocolError as e:
        assert isinstance(e.reason, str) and e.reason
        return
    assert type(out) in MESSAGE_TYPES.values()
    assert decode(encode(out)) == out


@SETTINGS
@given(messages, st.lists(mutation, min_size=0, max_size=4))
def test_the_compiled_decoder_accepts_what_the_field_decoders_accept_and_nothing_else(msg: Any, ops) -> None:
    """The generated fast path of each schema (codec._compile_fast) takes every message encode emits, and on
    any map it either gives way (None) or returns what decode_fields returns, bit for bit."""
    from tubempc.protocol.codec import _SCHEMAS
    data = bytearray(encode(msg))
    if not ops:
        obj = msgpack.unpackb(bytes(data), raw=False)
        fast = _SCHEMAS[type(msg)].fast(obj)
        assert fast is not None and fast == msg  # the common case is the fast one
        return
    for op in ops:
        data = _mutate(data, op)
    try:
        obj = msgpack.unpackb(bytes(data), raw=False)
        schema = _SCHEMAS[MESSAGE_TYPES[obj["k"]]]
    except Exception:  # noqa: BLE001 - not a map of a known tag: the fast path is never asked
        return
    if not isinstance(obj, dict) or obj.keys() != schema.keys | {"v", "k"}:
        return
    try:
        slow = schema.decode_fields(obj)
    except ProtocolError:
        slow = None
    try:
        fast = schema.fast(obj)
    except ProtocolError:  # a field decoder it delegates to: the same error as decode_fields'
        assert slow is None
        return
    assert fast is None or (slow is not None and fast == slow)


@SETTINGS
@given(messages, messages, st.lists(mutation, min_size=0, max_size=4))
def test_a_template_takes_what_decode_takes_and_renders_what_encode_emits(first: Any, msg: Any, ops) -> None:
    """codec.Template, made of one message, decodes a later payload to what `decode` returns, or gives way
    (None); it renders a message to `encode`'s bytes, or gives way. A message that differs from the first in
    its varying fields only (sequence number, unbounded floats, arrays' values) takes the template both ways."""
    from tubempc.protocol.codec import _TEMPLATE_FIELDS, Template
    template = Template.of(first, encode(first))
    if template is None:
        assert not _TEMPLATE_FIELDS[type(first)]
        return
    if type(msg) is type(first) and all(_same_shape(getattr(msg, n), getattr(first, n)) for n, _ in msg.SCHEMA):
        msg = msg.but(**{n: getattr(first, n) for n, _ in msg.SCHEMA if n in template.fixed})
        assert template.render(msg) == encode(msg)
        assert template.match(encode(msg)) == msg
    rendered = template.render(msg)
    assert rendered is None or rendered == encode(msg)
    data = bytearray(encode(msg))
    for op in ops:
        data = _mutate(data, op)
    data = bytes(data)
    try:
        want = decode(data)
    except ProtocolError:
        want = None
    got = template.match(bytes(bytearray(data)))  # another object: decode's cache of its last payload is not asked
    assert got is None or (want is not None and got == want and type(got) is type(want))
    values = template.scan(data, floats=True)  # the feedback path's: Python floats in, the same bytes out
    assert (values is None) == (got is None)
    assert values is None or template.render_values(values) == data
    kinds = _TEMPLATE_FIELDS[type(first)]
    varied = first.but(**{n: getattr(first, n) + 1 if k == "i" else -getattr(first, n) for n, k in kinds.items()
                          if n in kinds})  # the next tick's: only the varying fields change
    if all(np.isfinite(getattr(varied, n)).all() and (k != "i" or getattr(varied, n) < 2**63)
           for n, k in kinds.items()):
        assert template.render(varied) == encode(varied)
        assert template.match(encode(varied)) == varied


@SETTINGS
@given(messages, st.lists(mutation, min_size=0, max_size=4))
def test_a_templates_scan_in_c_reads_what_its_python_scan_reads_value_for_value(msg: Any, ops) -> None:
    """protocol/scan.c behind `Template.match` (codec._native_scan): on any payload, it gives way exactly where
    `Template.scan` does, and else returns the same values: ints as ints, floats as floats (bit for bit), arrays
    of the same shape and bits, read-only. Every kind of message a template is made of has such a scanner."""
    from tubempc.protocol import native
    from tubempc.protocol.codec import Template, _native_scan
    if native.library() is None:
        pytest.skip("no C compiler: the templates scan in Python")
    template = Template.of(msg, encode(msg))
    if template is None:
        return
    nat = _native_scan(template)
    assert nat  # every template field kind (ints, floats, floats >= 0, arrays of any shape) is taken in C
    data = bytearray(encode(msg))
    for op in ops:
        data = _mutate(data, op)
    data = bytes(data)
    want, got = template.scan(data), nat(data)
    assert (want is None) == (got is None)
    for w, g in zip(want or (), got or ()):
        assert type(w) is type(g)
        if isinstance(w, np.ndarray):
            assert w.shape == g.shape and w.tobytes() == g.tobytes() and not g.flags.writeable
        else:
            assert struct.pack(">d", w) == struct.pack(">d", g) if type(w) is float else w == g


def _same_shape(a: Any, b: Any) -> bool:
    return not isinstance(a, np.ndarray) or a.shape == b.shape


def test_pathological_inputs() -> None:
    cases = [
        b"", b"\xc1", b"\x91" * 60000, b"\xdd\xff\xff\xff\xff", b"\xdf\xff\xff\xff\xff",
        b"\xc6\xff\xff\xff\xff", b"\xd4\x01\x00", b"\xd6\xff\x00\x00\x00\x00",
        msgpack.packb(2**64 - 1), msgpack.packb({b"v": 1}), msgpack.packb({1: 2}),
        encode(Control("start", (1,))) + b"\x00",
    ]
    for data in cases:
        with pytest.raises(ProtocolError):
            decode(data)
    for bad in [None, "text", 3, [1, 2]]:
        with pytest.raises(ProtocolError):
            decode(bad)  # type: ignore[arg-type]
    assert decode(memoryview(encode(Control("stop", ())))) == Control("stop", ())
    assert decode(bytearray(encode(Control("stop", ())))) == Control("stop", ())


# ---------------------------------------------------------- specific rejects


def _wire(msg: Any) -> dict[str, Any]:
    return msgpack.unpackb(encode(msg), raw=False)


def _pack(wire: Any) -> bytes:
    return msgpack.packb(wire, use_bin_type=True)


def _arr(shape: list[int], values: list[float]) -> dict[str, Any]:
    return {"shape": shape, "data": np.array(values, dtype="<f8").tobytes()}


PLAN = Plan(2, 4, 0.4, 0.05, np.arange(6.0).reshape(3, 2), np.ones((2, 1)),
            solve=SolveInfo(4, "solved", 12, 0.003, False, 0, 1))
STATE = State(2, 4, 0.4, np.array([1.0, 2.0]))
CMD = Command(2, 4, np.array([0.1]), np.array([1.0, 2.0]), np.array([0.0]))


def _reject(
    wire_or_bytes: Any, fragment: str, category: str | None = None, **kw: Any
) -> ProtocolError:
    data = wire_or_bytes if isinstance(wire_or_bytes, bytes) else _pack(wire_or_bytes)
    with pytest.raises(ProtocolError) as info:
        decode(data, **kw)
    assert fragment in info.value.reason, info.value.reason
    assert str(info.value) == info.value.reason
    if category is not None:
        assert info.value.category == category
    return info.value


def test_reject_wrong_version() -> None:
    v = SCHEMA_VERSION
    _reject({**_wire(PLAN), "v": v + 1}, f"unsupported schema version {v + 1} (expected {v})", "version")
    _reject({**_wire(PLAN), "v": v - 1}, f"unsupported schema version {v - 1} (expected {v})", "version")
    _reject({k: v for k, v in _wire(PLAN).items() if k != "v"}, "missing schema version", "version")
    _reject({**_wire(PLAN), "v": True}, "schema version must be int, got bool", "version")


def test_reject_unknown_tag() -> None:
    _reject({**_wire(PLAN), "k": "solve"}, "unknown message tag 'solve'", "tag")
    _reject({k: v for k, v in _wire(PLAN).items() if k != "k"}, "missing message tag", "tag")


def test_reject_wrong_expect() -> None:
    _reject(encode(PLAN), "expected State, got Plan", "tag", expect=State)
    with pytest.raises(TypeError):
        decode(encode(PLAN), expect=SolveInfo)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_reject_non_finite(bad: float) -> None:
    w = _wire(PLAN)
    w["x_bar"] = _arr([3, 2], [0, 1, 2, bad, 4, 5])
    _reject(w, f"Plan.x_bar: non-finite value {bad} at index (1, 1)", "nonfinite")
    _reject({**_wire(PLAN), "t": bad}, f"Plan.t: non-finite value {bad}", "nonfinite")
    w = _wire(PLAN)
    w["solve"]["solve_time_s"] = bad
    _reject(w, "Plan.solve.solve_time_s: non-finite", "nonfinite")
    with pytest.raises(ProtocolError, match="non-finite"):
        encode(dataclasses.replace(STATE, x=np.array([1.0, bad])))
    with pytest.raises(ProtocolError, match="non-finite"):
        encode(dataclasses.replace(STATE, t=bad))


def test_reject_wrong_shape() -> None:
    _reject({**_wire(PLAN), "x_bar": _arr([3], [1, 2, 3])},
            "Plan.x_bar: expected 2-D float64 array, got shape (3,)", "shape")
    _reject({**_wire(PLAN), "x_bar": _arr([3, 2], [1, 2, 3])},
            "Plan.x_bar: shape (3, 2) needs 48 bytes, got 24", "shape")
    _reject({**_wire(PLAN), "x_bar": _arr([2, 2], [1, 2, 3, 4])},
            "Plan: x_bar has shape (2, 2), u_bar has shape (2, 1): not (H+1, n) and (H, m)", "shape")
    _reject({**_wire(PLAN), "x_bar": _arr([0, 2], [])}, "empty or negative dimension", "shape")
    _reject({**_wire(PLAN), "x_bar": [1.0, 2.0]}, "Plan.x_bar: expected array map", "type")
    _reject({**_wire(PLAN), "x_bar": {"shape": [1, True], "data": b"\0" * 8}},
            "shape must be a list of ints", "type")
    _reject({**_wire(PLAN), "x_bar": {"shape": [3, 2], "data": "x" * 48}},
            "data must be bin", "type")
    _reject({**_wire(PLAN), "x_bar": {"shape": [3, 2], "data": b"\0" * 48, "dtype": "f8"}},
            "expected array map", "type")
    _reject({**_wire(CMD), "u_bar": _arr([2], [1, 2])},
            "Command: u has shape (1,), u_bar has shape (2,)", "shape")
    with pytest.raises(ProtocolError, match="expected 1-D"):
        encode(dataclasses.replace(STATE, x=np.zeros((2, 2))))


def test_reject_agent_id_vs_key() -> None:
    _reject(encode(PLAN), "agent id 2 arrived on key of agent 3", "agent_id", key_agent_id=3)
    assert decode(encode(PLAN), key_agent_id=2) == PLAN
    assert decode(encode(Control("abort", (1,))), key_agent_id=9) == Control("abort", (1,))
    _reject({**_wire(PLAN), "agent_id": 0}, "Plan.agent_id: 0 out of range", "range")
    _reject({**_wire(PLAN), "agent_id": -1}, "Plan.agent_id: -1 out of range", "range")


def test_reject_stale_step() -> None:
    _reject(encode(PLAN), "stale step 4 <= last accepted 4", "stale", after=4)
    _reject(encode(PLAN), "stale step 4 <= last accepted 9", "stale", after=9)
    _reject(encode(STATE), "stale tick 4 <= last accepted 4", "stale", after=4)
    _reject(encode(CMD), "stale tick 4 <= last accepted 5", "stale", after=5)
    assert decode(encode(PLAN), after=3) == PLAN
    assert decode(encode(Ready(1, (2,))), after=100) == Ready(1, (2,))


def test_reject_negative_step() -> None:
    _reject({**_wire(PLAN), "step": -1}, "Plan.step: -1 out of range", "range")
    _reject({**_wire(STATE), "tick": 2**63},
            "State.tick: 9223372036854775808 out of range", "range")


def test_reject_oversize() -> None:
    _reject(b"\x00" * (MAX_PAYLOAD + 1), "payload of 65537 bytes exceeds MAX_PAYLOAD 65536", "size")
    big = Plan(1, 0, 0.0, 0.0, np.zeros((1001, 10)), np.zeros((1000, 1)))
    with pytest.raises(ProtocolError, match="exceeds MAX_PAYLOAD") as info:
        encode(big)
    assert info.value.category == "size"


def test_reject_bool_as_int() -> None:
    _reject({**_wire(PLAN), "agent_id": True}, "Plan.agent_id: expected int, got bool", "type")
    _reject({**_wire(STATE), "tick": False}, "State.tick: expected int, got bool", "type")
    _reject({**_wire(STATE), "t": True}, "State.t: expected float, got bool", "type")
    with pytest.raises(ProtocolError, match="expected int, got bool"):
        encode(dataclasses.replace(STATE, agent_id=True))
    w = _wire(PLAN)
    w["solve"]["fallback"] = 0
    _reject(w, "Plan.solve.fallback: expected bool, got int", "type")


def test_reject_missing_field() -> None:
    w = _wire(PLAN)
    del w["u_bar"]
    _reject(w, "Plan: missing field 'u_bar'", "field")
    w = _wire(PLAN)
    del w["solve"]["status"]
    _reject(w, "Plan.solve: missing field 'status'", "field")


def test_reject_extra_field() -> None:
    _reject({**_wire(PLAN), "extra": 1}, "Plan: unexpected field 'extra'", "field")
    w = _wire(PLAN)
    w["solve"]["oops"] = 1
    _reject(w, "Plan.solve: unexpected field 'oops'", "field")


def test_reject_misc() -> None:
    _reject(_pack([1, 2]), "top level must be a map, got list", "malformed")
    _reject(b"\xc1", "not valid msgpack", "malformed")
    _reject(b"\x82\xa1v\x01\xa1v\x01", "duplicate key in map", "malformed")
    _reject({**_wire(Control("start", (1,))), "kind": "pause"}, "Control.kind: 'pause' not one of")
    _reject({**_wire(Control("start", (1,))), "roster": [1, 1]},
            "Control.roster: duplicate values", "range")
    _reject({**_wire(Ready(1, (2,))), "neighbours": [2, 1]}, "Ready.neighbours: contains agent_id 1", "range")
    _reject({**_wire(Ready(1, (2,))), "neighbours": [2, "3"]}, "Ready.neighbours[1]: expected int, got str", "type")
    _reject({**_wire(Ready(1, (2,))), "neighbours": [2, 0]}, "Ready.neighbours[1]: 0 out of range", "range")
    _reject({**_wire(Ready(1, (2,))), "neighbours": 2}, "Ready.neighbours: expected list, got int", "type")
    ann = Announce(1, np.zeros(2), 0.5, 2.0, 0.1)
    _reject({**_wire(ann), "radius": 0.0}, "Announce.radius: must be > 0", "range")
    _reject({**_wire(ann), "sensing_range": -1.0}, "Announce.sensing_range: must be > 0", "range")
    _reject({**_wire(PLAN), "solve": [1]}, "Plan.solve: expected SolveInfo map or nil", "type")
    with pytest.raises(ProtocolError, match="not a top-level message"):
        encode(SolveInfo(0, "ok", 0, 0.0, False, 0, 0))  # type: ignore[arg-type]
    assert decode(encode(dataclasses.replace(PLAN, solve=None))).solve is None


def test_error_pickles() -> None:
    err = ProtocolError("Plan.t: bad", "nonfinite")
    again = pickle.loads(pickle.dumps(err))
    assert (again.reason, again.category) == (err.reason, err.category)


# ---------------------------------------------------------------------- keys

run_names = st.text(alphabet="abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-",
                    min_size=1, max_size=64)
AGENT_KEYS = [keys.agent_alive, keys.announce, keys.plan, keys.ready]


@SETTINGS
@given(run_names, ids, ids)
def test_keys_round_trip(run: str, i: int, j: int) -> None:
    for fn in AGENT_KEYS:
        key = fn(run, i)
        assert key.startswith(f"tubempc/{run}/")
        assert agent_id_of(key) == i
    assert agent_id_of(keys.subscribed(run, i, j)) == i
    assert keys.subscribed(run, i, j) == f"tubempc/{run}/alive/sub/{i}/{j}"


def test_key_strings() -> None:
    r = "run-1"
    assert keys.agent_alive(r, 3) == "tubempc/run-1/alive/agent/3"
    assert keys.agent_alive_all(r) == "tubempc/run-1/alive/agent/*"
    assert keys.plant_alive(r) == "tubempc/run-1/alive/plant"
    assert keys.subscribed_to(r, 4) == "tubempc/run-1/alive/sub/*/4"
    assert keys.announce(r, 3) == "tubempc/run-1/agent/3/announce"
    assert keys.announce_all(r) == "tubempc/run-1/agent/*/announce"
    assert keys.plan(r, 3) == "tubempc/run-1/agent/3/plan"
    assert keys.plan_all(r) == "tubempc/run-1/agent/*/plan"
    assert keys.states(r) == "tubempc/run-1/states"
    assert keys.cmds(r, [3]) == "tubempc/run-1/cmds/3"
    assert keys.cmds(r, [9, 1, 2, 3, 7, 10, 11]) == "tubempc/run-1/cmds/1-3_7_9-11"
    assert keys.cmds_all(r) == "tubempc/run-1/cmds/*"
    assert keys.ready(r, 3) == "tubempc/run-1/agent/3/ready"
    assert keys.ready_all(r) == "tubempc/run-1/agent/*/ready"
    assert keys.control(r) == "tubempc/run-1/control"


def test_agent_id_of_rejects() -> None:
    r = "r"
    bad = [keys.agent_alive_all(r), keys.plant_alive(r), keys.subscribed_to(r, 2),
           keys.announce_all(r), keys.plan_all(r), keys.cmds_all(r), keys.ready_all(r), keys.states(r),
           keys.control(r), "tubempc/r/agent/0/plan", "tubempc/r/agent/03/plan",
           "tubempc/r/agent/-1/plan", "tubempc/r/agent/3/other", "other/r/agent/3/plan",
           "tubempc/r/agent/3/plan/extra", "tubempc/r/agent/99999999999999999999/plan",
           "tubempc/r/agent/9223372036854775808/plan", "", "tubempc/a/b/agent/3/plan"]
    for key in bad:
        with pytest.raises(ProtocolError):
            agent_id_of(key)
    assert agent_id_of("tubempc/r/agent/9223372036854775807/plan") == 2**63 - 1


@SETTINGS
@given(run_names, st.lists(ids, min_size=1, max_size=30, unique=True))
def test_commands_keys_name_exactly_their_agents(run: str, group: list[int]) -> None:
    key = keys.cmds(run, group)
    assert keys.ids_of_cmds(key) == tuple(sorted(group))


def test_commands_keys_reject_what_is_not_canonical() -> None:
    for bad in ["tubempc/r/cmds/3-1", "tubempc/r/cmds/1-1", "tubempc/r/cmds/1_2", "tubempc/r/cmds/2_1",
                "tubempc/r/cmds/1-3_3", "tubempc/r/cmds/01", "tubempc/r/cmds/", "tubempc/r/cmds/1-",
                "tubempc/r/cmds/1-2000000", "tubempc/r/cmds/x", "tubempc/r/agent/1/cmd", "tubempc/r/cmds/1/2",
                "tubempc/r/cmds/9223372036854775808"]:
        with pytest.raises(ProtocolError):
            keys.ids_of_cmds(bad)


def test_run_name_validation() -> None:
    for ok in ["a", "A-b_9", "x" * 64]:
        assert validate_run_name(ok) == ok
    for bad in ["", "x" * 65, "a/b", "a*", "a b", "é", "a\n", "$*", None, 3]:
        with pytest.raises(ValueError, match="invalid run name"):
            validate_run_name(bad)  # type: ignore[arg-type]
        with pytest.raises(ValueError):
            keys.plan(bad, 1)  # type: ignore[arg-type]
    for bad_id in [0, -1, True, 1.0, "1", 2**63]:
        with pytest.raises(ValueError, match="invalid agent id"):
            keys.plan("r", bad_id)  # type: ignore[arg-type]
    assert keys.plan("r", np.int64(5)) == "tubempc/r/agent/5/plan"


@FEW
@given(run_names, ids)
def test_keys_valid_for_zenoh(run: str, i: int) -> None:
    zenoh = pytest.importorskip("zenoh")
    pairs = [(keys.agent_alive_all, keys.agent_alive), (keys.announce_all, keys.announce),
             (keys.plan_all, keys.plan), (keys.ready_all, keys.ready),
             (keys.cmds_all, lambda r, i: keys.cmds(r, [i])), (keys.cmds_all, lambda r, i: keys.cmds(r, [i, max(i - 2, 1)]))]
    for wild, concrete in pairs:
        w, c = zenoh.KeyExpr(wild(run)), zenoh.KeyExpr(concrete(run, i))
        assert str(c) == concrete(run, i)
        assert w.includes(c)
        assert not zenoh.KeyExpr(wild(run + "x")).intersects(c)
    sub = zenoh.KeyExpr(keys.subscribed(run, 7, i))
    assert zenoh.KeyExpr(keys.subscribed_to(run, i)).includes(sub)
    assert agent_id_of(zenoh.KeyExpr(keys.plan(run, i))) == i
    zenoh.KeyExpr(keys.control(run))
    zenoh.KeyExpr(keys.plant_alive(run))


def test_solve_info_carries_the_ladder_attempts():
    info = SolveInfo(3, "Solve_Succeeded", 12, 0.02, False, 0, 0, solver="ipopt-rescue",
                     attempt_times_s=(0.008, 0.012))
    plan = Plan(2, 3, 0.3, 0.1, np.zeros((3, 2)), np.zeros((2, 2)), solve=info)
    back = decode(encode(plan))
    assert back == plan and back.solve.attempts == 2 and back.solve.solver == "ipopt-rescue"
    wire = msgpack.unpackb(encode(plan), raw=False)
    wire["solve"]["attempt_times_s"] = [0.1, -1.0]
    _reject(wire, "attempt_times_s", "range")


def _strict_unpack(data: bytes):
    from tubempc.protocol.codec import _LIMITS, _pairs_to_dict
    return msgpack.unpackb(data, object_pairs_hook=_pairs_to_dict, **_LIMITS)


def test_a_duplicate_key_nested_or_hidden_by_repacking_is_still_refused() -> None:
    """The C fast path accepts only payloads that pack back to themselves: a duplicate key anywhere fails it."""
    from tubempc.protocol.codec import _unpack
    states = _wire(States(tick=3, t=0.03, x=np.arange(4.0)))
    good = msgpack.packb(states, use_bin_type=True)
    assert _unpack(good) == _strict_unpack(good)
    # the same map with the array's "shape" entry written twice: msgpack alone would keep the last one
    x = states["x"]
    dup = good.replace(msgpack.packb(x, use_bin_type=True),
                       b"\x83" + msgpack.packb("shape") + msgpack.packb([9]) + msgpack.packb(x, use_bin_type=True)[1:])
    assert msgpack.unpackb(dup)["x"]["shape"] == [4]  # what a plain unpack would accept
    _reject(dup, "duplicate key in map", "malformed")
    # a non-canonical encoding of a valid message (an int in 8 bytes) is still accepted, by the strict path
    wide = good.replace(msgpack.packb("tick") + msgpack.packb(3), msgpack.packb("tick") + b"\xcf" + (3).to_bytes(8, "big"))
    assert wide != good and decode(wide, expect=States) == decode(good, expect=States)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.recursive(st.none() | st.booleans() | st.integers(-2**64, 2**64) | st.floats() | st.text(max_size=5)
                    | st.binary(max_size=16),
                    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=3), kids, max_size=4),
                    max_leaves=12), st.binary(max_size=8))
def test_the_fast_unpack_agrees_with_the_strict_one(value, junk) -> None:
    from tubempc.protocol.codec import _unpack
    try:
        data = msgpack.packb(value, use_bin_type=True)
    except (OverflowError, ValueError):
        return
    for payload in (data, data + junk, junk + data, data[: len(data) // 2]):
        try:
            want = ("ok", _strict_unpack(payload))
        except Exception as exc:  # noqa: BLE001
            want = ("err", type(exc))
        try:
            got = ("ok", _unpack(payload))
        except Exception as exc:  # noqa: BLE001
            got = ("err", type(exc))
        assert repr(got) == repr(want)


@settings(max_examples=200, deadline=None)
@given(st.one_of(commands_all(), states_all()), st.sampled_from([None, math.nan, math.inf, -math.inf]))
def test_encode_trusted_gives_encodes_bytes_and_its_refusals(msg, bad) -> None:
    """The feedback path's encoder is `encode`, faster: the same bytes, and a non-finite value refused alike."""
    from tubempc.protocol.codec import encode_trusted
    if bad is not None:
        name = "u" if isinstance(msg, Commands) else "x"
        arr = getattr(msg, name).copy()
        arr[len(arr) // 2] = bad
        msg = type(msg).trusted(**{f: getattr(msg, f) for f, _ in type(msg).SCHEMA} | {name: arr})
        with pytest.raises(ProtocolError) as want:
            encode(msg)
        with pytest.raises(ProtocolError) as got:
            encode_trusted(msg)
        assert (got.value.reason, got.value.category) == (want.value.reason, want.value.category)
    else:
        assert encode_trusted(msg) == encode(msg)
    assert encode_trusted(Control("start", (1,))) == encode(Control("start", (1,)))  # not flat: encode itself


@settings(max_examples=200, deadline=None)
@given(states_all(), st.integers(0, 3))
def test_the_array_fast_path_decodes_as_the_exact_one(msg, how) -> None:
    from tubempc.protocol.codec import _array, _array_exact
    wire = _wire(msg)["x"]
    if how == 1:
        wire = {**wire, "shape": [wire["shape"][0], 1]}
    elif how == 2:
        wire = {**wire, "data": wire["data"][:-1]}
    elif how == 3:
        wire = {"data": wire["data"], "shape": [True]}
    for ndim in (1, 2):
        outs = []
        for dec in (_array("x", ndim), _array_exact("x", ndim)):
            try:
                a = dec(wire)
                outs.append(("ok", a.shape, a.tobytes(), a.flags.writeable))
            except ProtocolError as exc:
                outs.append(("err", exc.reason, exc.category))
        assert outs[0] == outs[1]


def test_a_plan_this_process_encoded_decodes_to_the_message_its_check_made_and_nothing_else_does() -> None:
    """codec._own: the bytes of a plan encoded here decode (a new bytes object, as Zenoh hands them back) to the
    message encode's check built, equal bit for bit to the parsed one; a payload one byte away is parsed (and
    rejected); only plans and notices are kept, at most _OWN_MAX of them."""
    codec._own.clear()
    data = encode(PLAN)
    own = decode(bytes(bytearray(data)), expect=Plan, key_agent_id=2)
    assert own is codec._own[data]
    codec._own.clear()
    assert_bit_exact(decode(bytes(bytearray(data)), expect=Plan), own)
    encode(PLAN)
    with pytest.raises(ProtocolError, match="agent id 2 arrived on key of agent 3"):  # the checks after the parse
        decode(bytes(bytearray(data)), expect=Plan, key_agent_id=3)
    bad = bytearray(data)
    at = bad.index(struct.pack("<d", 5.0))  # x_bar[2, 1]
    bad[at:at + 8] = struct.pack("<d", math.nan)
    with pytest.raises(ProtocolError, match="non-finite"):
        decode(bytes(bad))
    encode(STATE)
    encode(CMD)
    assert all(type(m) is Plan for m in codec._own.values())
    for k in range(codec._OWN_MAX + 10):
        encode(dataclasses.replace(PLAN, step=k + 1, solve=dataclasses.replace(PLAN.solve, step=k + 1)))
    assert len(codec._own) == codec._OWN_MAX
    assert data not in codec._own  # the oldest went first


def test_a_keys_template_decodes_the_next_plan_there_as_decode_does_and_nothing_else() -> None:
    """codec.KeyTemplates: the next plan on a key (a new step, new values, new solve times and counts) is read by
    the key's template, equal bit for bit to `decode`'s message; another agent's plan on that key, a non-finite
    or negative solve time, another shape or a foreign run fall to `decode` (which rejects or accepts as always,
    and the key's template follows the payload decode took); at most `cap` keys are kept."""
    from tubempc.protocol.codec import KeyTemplates, Template
    codec._own.clear()
    kt, key = KeyTemplates(cap=4), "tubempc/t/agent/2/plan"
    taken = []
    match = Template.match
    try:
        Template.match = lambda self, data: taken.append(match(self, data)) or taken[-1]
        plan = dataclasses.replace(PLAN, solve=dataclasses.replace(PLAN.solve, attempt_times_s=(0.003,)))
        first = encode(plan)
        codec._own.clear()  # as another process's plan: parsed, not recognised
        kt.decode(key, bytes(bytearray(first)), (Plan, Unchanged), 2)
        later = dataclasses.replace(plan, step=PLAN.step + 1, t=PLAN.t + 0.1, x_bar=PLAN.x_bar + 1.0,
                                    solve=dataclasses.replace(plan.solve, step=PLAN.step + 1, iterations=7,
                                                              solve_time_s=0.25, attempt_times_s=(0.25,)))
        data = encode(later)
        codec._own.clear()
        codec._last = (None, None)
        got = kt.decode(key, bytes(bytearray(data)), (Plan, Unchanged), 2)
        assert taken and taken[-1] is got  # by the template
        codec._last = (None, None)
        assert_bit_exact(got, decode(bytes(bytearray(data)), expect=Plan))
        assert got.solve.attempt_times_s == (0.25,) and type(got.solve.attempt_times_s[0]) is float
        other = encode(dataclasses.replace(later, agent_id=3))
        codec._own.clear()
        with pytest.raises(ProtocolError, match="agent id 3 arrived on key of agent 2"):
            kt.decode(key, bytes(bytearray(other)), Plan, 2)
        for bad in (math.nan, -1.0):
            raw = bytearray(data)
            at = raw.index(b"\xcb" + struct.pack(">d", 0.25))  # solve_time_s, then attempt_times_s[0]
            raw[at + 1:at + 9] = struct.pack(">d", bad)
            taken.clear()
            with pytest.raises(ProtocolError):
                kt.decode(key, bytes(raw), Plan, 2)
            assert taken == [None]  # the template gave way; decode rejected it
        foreign = encode(dataclasses.replace(later, run_id=later.run_id + 1))
        codec._own.clear()
        assert kt.decode(key, bytes(bytearray(foreign)), Plan, 2).run_id == later.run_id + 1  # decode's, kept anew
        for k in range(10):
            kt.decode(f"tubempc/t/agent/{k + 10}/plan", encode(dataclasses.replace(PLAN, agent_id=k + 10)), Plan, k + 10)
        assert len(kt._by_key) == 4 and key not in kt._by_key
    finally:
        Template.match = match
        codec._own.clear()
