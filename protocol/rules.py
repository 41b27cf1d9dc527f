"""The small rules both ends of the protocol keep: how long to wait for a join, a plan's shape, log throttling."""
from __future__ import annotations

import os
import signal

from tubempc.problem.scenario import Scenario
from tubempc.protocol.codec import ProtocolError
from tubempc.protocol.messages import Plan

JOIN_TIMEOUT = 120.0  # s: for the plant, the other agents and their subscriptions


def die_with_parent(parent: int | None = None) -> None:
    """SIGTERM to this process when the one that started it ends, however it ends (Linux's PR_SET_PDEATHSIG),
    so that a run leaves no process behind; `parent`: that process's pid, to catch an end before this call."""
    try:
        import ctypes
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):  # not Linux: the signal handlers still cover every catchable signal
        return
    if parent is not None and os.getppid() != parent:
        os.kill(os.getpid(), signal.SIGTERM)


def worth_logging(count: int) -> bool:
    """Log the first ten rejected messages, then every hundredth: a flood must not flood the log."""
    return count <= 10 or count % 100 == 0


def check_plan_shape(scn: Scenario, p: Plan) -> None:
    """A plan has its agent's dimensions over the horizon: x_bar (N+1, n), u_bar (N, m)."""
    want = scn.plan_shapes[p.agent_id]  # KeyError for an unknown id, as scn.agent
    if (p.x_bar.shape, p.u_bar.shape) != want:
        raise ProtocolError(f"plan of shapes {p.x_bar.shape}, {p.u_bar.shape}; agent {p.agent_id} has {want}", "shape")
