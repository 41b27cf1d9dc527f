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
agent/<i>/plan      plan, plan_all                pub/sub     agent i      neighbours of i  Plan
agent/<i>/state     state, state_all              pub/sub     plant        agent i          State
agent/<i>/cmd       cmd, cmd_all                  pub/sub     agent i      plant            Command
agent/<i>/ready     ready, ready_all              pub/sub     agent i      plant            Ready
control             control                       pub/sub     plant        all agents       Control
near/<cx>/<cy>/<i>  near, near_cell               pub/sub     agent i      agents near      Plan
==================  ============================  ==========  ===========  ===============  ========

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
    rf"|agent/(?P<i>{_ID})/(?:announce|plan|state|cmd|ready)"
    rf"|near/-?[0-9]{{1,19}}/-?[0-9]{{1,19}}/(?P<n>{_ID}))"
)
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


def state(run: str, i: int) -> str:
    """States of agent ``i``, published by the plant."""
    return f"{_root(run)}/agent/{_id(i)}/state"


def state_all(run: str) -> str:
    """States of all agents."""
    return f"{_root(run)}/agent/*/state"


def cmd(run: str, i: int) -> str:
    """Commands published by agent ``i``."""
    return f"{_root(run)}/agent/{_id(i)}/cmd"


def cmd_all(run: str) -> str:
    """Commands of all agents."""
    return f"{_root(run)}/agent/*/cmd"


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
    m = _NEAR_RE.fullmatch(key if isinstance(key, str) else str(key))
    return None if m is None else (int(m.group("x")), int(m.group("y")))


def agent_id_of(key: str) -> int:
    """Agent id embedded in a concrete agent key (the subscriber for ``alive/sub``).

    Accepts a str or anything whose ``str()`` is the key (e.g. a zenoh KeyExpr).
    Raises ProtocolError if the key carries no agent id.
    """
    text = key if isinstance(key, str) else str(key)
    m = _AGENT_KEY_RE.fullmatch(text)
    if m is None:
        raise ProtocolError(f"no agent id in key {text[:120]!r}", "agent_id")
    value = int(m.group("a") or m.group("s") or m.group("i") or m.group("n"))
    if value > MAX_AGENT_ID:
        raise ProtocolError(f"agent id {value} out of range in key {text[:120]!r}", "agent_id")
    return value
