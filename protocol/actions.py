"""What a protocol session asks its shell to do: plain data, no I/O.

A session (`AgentSession`, `PlantSession`) takes decoded events and the time and
returns a list of these; the Zenoh shell carries them out in order.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class Subscribe:
    """urgent: the feedback path (states to an agent, commands to the plant): the shell hands these
    messages over before anything else that is waiting. lazy: nothing waits on these messages (the plant's
    plans and their solve records): a shell may keep them for its loop's next pass instead of waking it."""
    key: str
    urgent: bool = False
    lazy: bool = False


@dataclass(frozen=True)
class Unsubscribe:
    """Undo one Subscribe of `key` (collision avoidance's cells, as the agent moves)."""
    key: str


@dataclass(frozen=True)
class Watch:
    """Follow the liveliness tokens under `key` (with history)."""
    key: str


@dataclass(frozen=True)
class Token:
    """Declare a liveliness token."""
    key: str


@dataclass(frozen=True)
class Serve:
    """Declare a queryable on `key` that answers with `data`."""
    key: str
    data: bytes


@dataclass(frozen=True)
class Query:
    """Get `selector` (the liveliness tokens under it, with liveliness=True); the replies go back
    through `receive_replies`."""
    selector: str
    liveliness: bool = False


@dataclass(frozen=True)
class Publish:
    """droppable: in realtime a late message is worth nothing, and waiting for a full queue (a
    partitioned peer) would stall everyone; lockstep loses nothing.  urgent: the feedback path (states,
    commands), sent at once on its own; the rest may share a batch (a burst of plans is one write)."""
    key: str
    data: bytes
    droppable: bool = False
    urgent: bool = False


@dataclass(frozen=True)
class Answer:
    """An agent's command for the plant; the shell sends the answers of one pass together, as
    `commands_message` makes them (one Commands message per process and pass)."""
    run: str
    command: Any  # messages.Command
    droppable: bool = False


@dataclass(frozen=True)
class Log:
    level: str  # "INFO" | "WARN"
    text: str
    observe: bool = True  # also an event in the Rerun log (plant)
    t: float | None = None  # simulated time of the event, if known


@dataclass(frozen=True)
class Observe:
    """For the plant's observer: ("plan", plan, solve) or ("tick", tick, t, states, outputs)."""
    what: str
    args: tuple = field(default_factory=tuple)


@dataclass(frozen=True)
class Finish:
    """The session is over: `status` is "completed", "aborted" or "failed"."""
    status: str
    reason: str = ""
    detail: Any = None


Action = Subscribe | Unsubscribe | Watch | Token | Serve | Query | Publish | Answer | Log | Observe | Finish
