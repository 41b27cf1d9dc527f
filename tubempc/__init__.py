"""tubempc: decentralized tube-based MPC of uncertain nonlinear multi-agent systems (Nikou & Dimarogonas).

The Python API, the command line's twin (docs/api.md)::

    import tubempc
    scn = tubempc.load("scenarios/paper.toml")   # or tubempc.Scenario.from_dict({...})
    d = tubempc.design(scn)                       # d.certified, d.agents[i].z_tilde; repr = the design's table
    res = tubempc.simulate(scn)                   # in-process: res.trajectory[i].x, res.solves, res.summary
    res.plot()                                    # the report's figures, as matplotlib Figures
    res = tubempc.run(scn, clock="lockstep")      # the same through real processes on localhost

`import tubempc` itself is cheap (every agent process imports the package): the names below load
tubempc.api, and with it NumPy and CasADi, on first use.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

__all__ = ["Design", "Result", "RunError", "Scenario", "ScenarioError", "Trajectory", "design", "load", "run",
           "simulate"]

if TYPE_CHECKING:
    from tubempc.api import (Design, Result, RunError, Scenario, ScenarioError, Trajectory, design, load, run,
                             simulate)


def __getattr__(name: str):
    if name in __all__:
        from tubempc import api
        return getattr(api, name)
    raise AttributeError(f"module 'tubempc' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
