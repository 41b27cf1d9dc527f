"""Zenoh key expressions. This table is the reference for every key.

Every key is rooted at ``tubempc/<run>`` so two runs never mix. ``<run>`` is
1-64 characters of ``[A-Za-z0-9_-]``; ``<i>``, ``<s>``, ``<p>`` are agent ids
(positive ints, decimal, no leading zeros).

==================  ============================  ==========  ===========  ===============  ========
Key (after root)    Functions                     Kind        Declared by  Used by          Payload
==================  ============================  ==========  ===========  ===============  ========
alive/agent/<i>     agent_alive, agent_alive_all  liveliness  agent i      plant, agents    --
alive/plant         plant_alive                   liveliness  plant        agents           --
alive/sub/<s>/<p>   subscribed, subscribed_to     liveliness  agent s      agent p          --
agent/<i>/announce  announce, announce_all        queryable   agent i      agents (get)     Announce
agent/<i>/plan      plan, plan_all                pub/sub     agent i      neighbours of i  Plan, Unchanged
states              states                        pub/sub     plant        every agent      States
cmds/<ids>          cmds, cmds_all                pub/sub     process      plant            Commands
agent/<i>/ready     ready, ready_all              pub/sub     agent i      plant            Ready
control             control                       pub/sub     plant        all agents       Control
near/<cx>/<cy>/<i>  near, near_cell               pub/sub     agent i      agents near      Plan
==================  ============================  ==========  ===========  ===============  ========

``<ids>`` names the agents one process hosts, ascending, runs of consecutive ids as ``a-b``, joined
by ``_`` (``3``, ``1-25``, ``1_4_7-9``): a process publishes its agents' commands of one pass as one
message there, and the plant accepts on it only commands of those agents (with ``--secure``, the ACL
lets each process put on its own ``cmds/<ids>`` only).  The plant publishes every state of a tick as
one message: per-agent messages cost the plant 156 µs per agent and tick (bench/bench_tick_cost.py).

``Unchanged`` (``exchange = "triggered"`` only) is agent i's "my last sent plan, shifted, is my plan of
step k": it shares the plan key so that, published in order by one publisher, it never overtakes the plan
it refers to, and the subscription tokens and access lists of plans cover it.

The root is ``tubempc/<run>/``. ``alive/sub/<s>/<p>`` means "agent s has
declared its subscriber on ``plan(p)``"; agent p watches
``subscribed_to(run, p)`` to learn who will receive its plans. A ``*_all``
function returns the single-chunk wildcard (``*``) form of its key.
``near/<cx>/<cy>/<i>`` (collision avoidance): agent i's plan of step k, also published under the grid
cell (cx, cy) (signed decimal ints) of its nominal position at t_k; an agent subscribes to
``near_cell`` (``near/<cx>/<cy>/*``) of every cell its reach touches (tubempc.problem.spatial).
:func:`agent_id_of` recovers ``<i>`` (or ``<s>`` for ``alive/sub``) from any
concrete agent key.
"""

from __future__ import annotations

import functools
import numbers
import re

from .codec import ProtocolError

ROOT = "tubempc"
MAX_AGENT_ID = 2**63 - 1

_RUN_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")
_ID = r"[1-9][0-9]{0,18}"
_AGENT_KEY_RE = re.compile(
    rf"{ROOT}/[A-Za-z0-9_-]{{1,64}}/"
    rf"(?:alive/agent/(?P<a>{_ID})"
    rf"|alive/sub/(?P<s>{_ID})/{_ID}"
    rf"|agent/(?P<i>{_ID})/(?:announce|plan|ready)"
    rf"|near/-?[0-9]{{1,19}}/-?[0-9]{{1,19}}/(?P<n>{_ID}))"
)
_CMDS_RE = re.compile(rf"{ROOT}/[A-Za-z0-9_-]{{1,64}}/cmds/{_ID}(?:-{_ID})?(?:_{_ID}(?:-{_ID})?)*")
_NEAR_RE = re.compile(rf"{ROOT}/[A-Za-z0-9_-]{{1,64}}/near/(?P<x>-?(?:0|[1-9][0-9]{{0,17}}))/"
                      rf"(?P<y>-?(?:0|[1-9][0-9]{{0,17}}))/{_ID}")


def validate_run_name(run: str) -> str:
    """Return ``run`` if it is 1-64 chars of ``[A-Za-z0-9_-]``, else raise ValueError."""
    if not isinstance(run, str) or _RUN_RE.fullmatch(run) is None:
        raise ValueError(
            f"invalid run name {run!r}: must be 1-64 characters from [A-Za-z0-9_-]"
        )
    return run


def _root(run: str) -> str:
    return f"{ROOT}/{validate_run_name(run)}"


def _id(i: int) -> int:
    if isinstance(i, bool) or not isinstance(i, numbers.Integral) or not 1 <= i <= MAX_AGENT_ID:
        raise ValueError(f"invalid agent id {i!r}: must be a positive int")
    return int(i)


def agent_alive(run: str, i: int) -> str:
    """Liveliness token of agent ``i``."""
    return f"{_root(run)}/alive/agent/{_id(i)}"


def agent_alive_all(run: str) -> str:
    """Liveliness tokens of all agents."""
    return f"{_root(run)}/alive/agent/*"


def plant_alive(run: str) -> str:
    """Liveliness token of the plant."""
    return f"{_root(run)}/alive/plant"


def subscribed(run: str, subscriber: int, publisher: int) -> str:
    """Token: agent ``subscriber`` has declared its subscriber on ``plan(publisher)``."""
    return f"{_root(run)}/alive/sub/{_id(subscriber)}/{_id(publisher)}"


def subscribed_to(run: str, publisher: int) -> str:
    """Tokens of every agent subscribed to the plans of ``publisher``."""
    return f"{_root(run)}/alive/sub/*/{_id(publisher)}"


def announce(run: str, i: int) -> str:
    """Queryable of agent ``i`` answering with its Announce."""
    return f"{_root(run)}/agent/{_id(i)}/announce"


def announce_all(run: str) -> str:
    """Selector reaching every agent's announce queryable."""
    return f"{_root(run)}/agent/*/announce"


def plan(run: str, i: int) -> str:
    """Plans published by agent ``i``."""
    return f"{_root(run)}/agent/{_id(i)}/plan"


def plan_all(run: str) -> str:
    """Plans of all agents."""
    return f"{_root(run)}/agent/*/plan"


def states(run: str) -> str:
    """The states of every agent at a tick, published by the plant."""
    return f"{_root(run)}/states"


def ids_spec(ids) -> str:
    """The ``<ids>`` chunk of a process hosting ``ids``: ``1-3_7_9-11``."""
    xs = sorted({_id(i) for i in ids})
    if not xs:
        raise ValueError("no agent ids")
    runs, start = [], xs[0]
    for a, b in zip(xs, xs[1:] + [None]):
        if b != a + 1:
            runs.append(str(start) if start == a else f"{start}-{a}")
            start = b
    return "_".join(runs)


def cmds(run: str, ids) -> str:
    """Commands of the agents ``ids`` hosted by one process."""
    return f"{_root(run)}/cmds/{ids_spec(ids)}"


def cmds_all(run: str) -> str:
    """Commands of every process."""
    return f"{_root(run)}/cmds/*"


MAX_KEY_LENGTH = 512  # characters: longer than any key this protocol makes (64-char run, 19-digit ids)
MAX_CMDS_IDS = 4096  # agents one commands key may speak for (with a roster, at most its size)


def ids_of_cmds(key: str, roster=None) -> tuple[int, ...]:
    """The agent ids a ``cmds/<ids>`` key speaks for; ProtocolError unless it is one, in canonical form.

    Bounded work before trust (B12): the key's length is checked first, the ranges are checked as
    numbers (ascending, canonical, their total at most MAX_CMDS_IDS or the roster's size) before any
    id is listed, and with ``roster`` every id must be in it."""
    text = key if isinstance(key, str) else str(key)
    if roster:
        ids = _ids_of_cmds(text, min(roster), max(roster), len(roster))
        if not all(i in roster for i in ids):
            raise ProtocolError(f"commands key {text[:120]!r} names agents outside the roster", "agent_id")
        return ids
    return _ids_of_cmds(text, 1, MAX_AGENT_ID, MAX_CMDS_IDS)


@functools.lru_cache(maxsize=256)  # a process sends on one key all run long: parsed once (a refused key is not kept)
def _ids_of_cmds(text: str, lo_ok: int, hi_ok: int, limit: int) -> tuple[int, ...]:
    if len(text) > MAX_KEY_LENGTH or not _CMDS_RE.fullmatch(text):
        raise ProtocolError(f"not a commands key: {text[:120]!r}", "malformed")
    bounds, total, prev = [], 0, -1
    for part in text.rpartition("/")[2].split("_"):
        lo, dash, hi = part.partition("-")
        a, b = int(lo), int(hi or lo)
        if dash and b <= a or a <= prev + 1 and prev >= 0:  # "3-3", "5-2", "1_2", "1-3_2": not canonical
            raise ProtocolError(f"commands key {text[:120]!r} is not in canonical form", "malformed")
        if a < lo_ok or b > hi_ok:
            raise ProtocolError(f"commands key {text[:120]!r}: range {part} outside the roster's ids", "agent_id")
        total += b - a + 1
        if total > limit:
            raise ProtocolError(f"commands key {text[:120]!r} speaks for more than {limit} agents", "malformed")
        bounds.append((a, b))
        prev = b
    return tuple(i for a, b in bounds for i in range(a, b + 1))


def ready(run: str, i: int) -> str:
    """Ready message of agent ``i``."""
    return f"{_root(run)}/agent/{_id(i)}/ready"


def ready_all(run: str) -> str:
    """Ready messages of all agents."""
    return f"{_root(run)}/agent/*/ready"


def control(run: str) -> str:
    """Run control broadcast."""
    return f"{_root(run)}/control"


def _cell(c: int) -> int:
    if isinstance(c, bool) or not isinstance(c, numbers.Integral) or abs(c) >= 10**18:
        raise ValueError(f"invalid cell coordinate {c!r}: must be an int below 10**18 in magnitude")
    return int(c)


def near(run: str, cx: int, cy: int, i: int) -> str:
    """Plans of agent ``i`` published under the grid cell (cx, cy) of its position."""
    return f"{_root(run)}/near/{_cell(cx)}/{_cell(cy)}/{_id(i)}"


def near_cell(run: str, cx: int, cy: int) -> str:
    """Plans of every agent in the grid cell (cx, cy)."""
    return f"{_root(run)}/near/{_cell(cx)}/{_cell(cy)}/*"


def cell_of_key(key: str) -> tuple[int, int] | None:
    """(cx, cy) of a concrete near key, None for any other key."""
    return _cell_of(key if type(key) is str else str(key))


@functools.lru_cache(maxsize=4096)  # a process sees the same few hundred keys all run; bounded against a flood
def _cell_of(text: str) -> tuple[int, int] | None:
    m = _NEAR_RE.fullmatch(text) if len(text) <= MAX_KEY_LENGTH else None
    return None if m is None else (int(m.group("x")), int(m.group("y")))


def agent_id_of(key: str) -> int:
    """Agent id embedded in a concrete agent key (the subscriber for ``alive/sub``).

    Accepts a str or anything whose ``str()`` is the key (e.g. a zenoh KeyExpr).
    Raises ProtocolError if the key carries no agent id.
    """
    return _agent_id_of(key if type(key) is str else str(key))


@functools.lru_cache(maxsize=4096)  # an error is raised, not kept: a bad key is parsed each time it comes
def _agent_id_of(text: str) -> int:
    m = _AGENT_KEY_RE.fullmatch(text) if len(text) <= MAX_KEY_LENGTH else None
    if m is None:
        raise ProtocolError(f"no agent id in key {text[:120]!r}", "agent_id")
    value = int(m.group("a") or m.group("s") or m.group("i") or m.group("n"))
    if value > MAX_AGENT_ID:
        raise ProtocolError(f"agent id {value} out of range in key {text[:120]!r}", "agent_id")
    return value
