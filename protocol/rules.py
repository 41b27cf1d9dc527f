"""The small rules both ends of the protocol keep: how long to wait for a join, a plan's shape, log throttling."""
from __future__ import annotations

from tubempc.problem.scenario import Scenario
from tubempc.protocol.codec import ProtocolError
from tubempc.protocol.messages import Plan

JOIN_TIMEOUT = 120.0  # s: for the plant, the other agents and their subscriptions


def worth_logging(count: int) -> bool:
    """Log the first ten rejected messages, then every hundredth: a flood must not flood the log."""
    return count <= 10 or count % 100 == 0


def check_plan_shape(scn: Scenario, p: Plan) -> None:
    """A plan has its agent's dimensions over the horizon: x_bar (N+1, n), u_bar (N, m)."""
    spec = scn.agent(p.agent_id)
    want = ((scn.N + 1, spec.n), (scn.N, spec.m))
    if (p.x_bar.shape, p.u_bar.shape) != want:
        raise ProtocolError(f"plan of shapes {p.x_bar.shape}, {p.u_bar.shape}; agent {p.agent_id} has {want}", "shape")
