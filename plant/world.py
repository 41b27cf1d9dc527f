"""The world: a sans-I/O object integrating the true dynamics x' = f_i(x, u) + w_i(t), eq. (1).

`step(commands)` advances every agent over one feedback tick h = delta / feedback_rate
with `world_substeps` RK4 substeps; the disturbance is evaluated inside the
integrator at every stage time.  A missing command holds the previous one.  A state that becomes
NaN or infinite is a `WorldError`, never a value passed on.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from tubempc.problem.dynamics import agent_dynamics, rk4
from tubempc.problem.scenario import Scenario


class WorldError(RuntimeError):
    """The true state became NaN or infinite: the run cannot go on."""


class World:
    def __init__(self, scn: Scenario):
        self.scn = scn
        self.h = scn.delta / scn.feedback_rate
        self.tick = 0
        self.ticks = scn.steps * scn.feedback_rate  # the last tick is observed, not integrated
        self.x = {a.id: a.x0.astype(float).copy() for a in scn.agents}
        self.u_held = {a.id: np.zeros(a.m) for a in scn.agents}
        outs_x, outs_w, ins = [], [], []
        t0 = ca.SX.sym("t0")
        self._random = [a.id for a in scn.agents if a.disturbance.name == "uniform_ball"]
        self._outward = [a.id for a in scn.agents if a.disturbance.name == "worst_case"]
        for a in scn.agents:
            f = agent_dynamics(a)
            x, u, p = ca.SX.sym(f"x{a.id}", a.n), ca.SX.sym(f"u{a.id}", a.m), ca.SX.sym(f"p{a.id}", a.n)
            dist = a.disturbance

            def rhs(xx, tt, f=f, u=u, p=p, dist=dist):
                return f(xx, u) + dist.expr(tt, p)  # eq. (1)
            xk = rk4(rhs, x, t0, self.h, scn.world_substeps)
            ins += [x, u, p]
            outs_x.append(xk)
            outs_w.append(dist.expr(t0, p))
        X, Uin, Pin = (ca.vertcat(*ins[k::3]) for k in range(3))
        # all agents in one compiled call: next states and w(t0)
        self._fn = ca.Function("world", [X, Uin, t0, Pin], [ca.vertcat(*outs_x)])
        self._wfn = ca.Function("w", [t0, Pin], [ca.vertcat(*outs_w)])
        self._slices = {}
        o = 0
        for a in scn.agents:
            self._slices[a.id] = slice(o, o + a.n)
            o += a.n
        self._p = np.zeros(o)
        self._w_now = np.asarray(self._wfn(0.0, self._params())).ravel()

    def _stack(self, d: dict) -> np.ndarray:
        return np.concatenate([d[i] for i in self.x])

    def _params(self) -> np.ndarray:
        for i in self._random:
            self._p[self._slices[i]] = self.scn.agent(i).disturbance.tick_params(i, self.tick)
        return self._p

    @property
    def t(self) -> float:
        return self.tick * self.h

    @property
    def done(self) -> bool:
        return self.tick >= self.ticks

    def disturbance(self, i: int) -> np.ndarray:
        """w_i at the current tick's start (for the logs)."""
        return self._w_now[self._slices[i]].copy()

    def step(self, commands: dict[int, np.ndarray], x_bar: dict[int, np.ndarray] | None = None) -> dict[int, np.ndarray]:
        """Integrate all agents over [t, t + h] with the commands held; return the new states. x_bar (the
        commands' nominal states) steers the worst_case disturbance outward from the tube's centre."""
        for i in self._outward:
            z = self.x[i] - x_bar[i] if x_bar is not None and i in x_bar else np.zeros(self.scn.agent(i).n)
            self._p[self._slices[i]] = self.scn.agent(i).disturbance.outward(z)
        for i, u in commands.items():
            self.u_held[i] = np.asarray(u, dtype=float)
        # lists, not arrays, into CasADi: the conversion is cheaper than from numpy
        xn = np.array(self._fn.call([self._stack(self.x).tolist(), self._stack(self.u_held).tolist(), self.t,
                                     self._params().tolist()])[0].nonzeros())
        for i in self.x:
            if not np.isfinite(xn[self._slices[i]]).all():
                raise WorldError(f"agent {i}: state became non-finite at t = {self.t + self.h:.6g} s "
                                 f"(x = {self.x[i].tolist()} at t = {self.t:.6g} s, u = {self.u_held[i].tolist()})")
        self.tick += 1
        self._w_now = np.array(self._wfn.call([self.t, self._params().tolist()])[0].nonzeros())
        for i in self.x:
            self.x[i] = xn[self._slices[i]]
        return {i: x.copy() for i, x in self.x.items()}
