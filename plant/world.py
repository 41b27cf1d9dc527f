"""The world: a sans-I/O object integrating the true dynamics x' = f_i(x, u) + w_i(t), eq. (1).

`step(commands)` advances every agent over one feedback tick h = delta / feedback_rate
with `world_substeps` RK4 substeps; the disturbance is evaluated inside the
integrator at every stage time.  A missing command holds the previous one.  A state that becomes
NaN or infinite is a `WorldError`, never a value passed on.

The hot path is arrays: the states of all agents are one vector `X` (in the scenario's order), the held
inputs one vector, and a tick is one evaluation of one compiled CasADi function (every agent, and the
disturbance at the next tick's start for the logs) on preallocated buffers, with no conversion.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from tubempc.problem.disturbances import ball_draws
from tubempc.problem.dynamics import agent_dynamics, rk4
from tubempc.problem.scenario import Scenario


_all, _isfinite = np.logical_and.reduce, np.isfinite


class WorldError(RuntimeError):
    """The true state became NaN or infinite: the run cannot go on."""


class World:
    def __init__(self, scn: Scenario):
        self.scn = scn
        self.h = scn.delta / scn.feedback_rate
        self.tick = 0
        self.ticks = scn.steps * scn.feedback_rate  # the last tick is observed, not integrated
        self.ids = tuple(a.id for a in scn.agents)
        self._slices, self._uslices = {}, {}
        o = q = 0
        for a in scn.agents:
            self._slices[a.id], self._uslices[a.id] = slice(o, o + a.n), slice(q, q + a.m)
            o, q = o + a.n, q + a.m
        self.X = np.concatenate([a.x0.astype(float) for a in scn.agents])  # a fresh array every tick
        self.U = np.zeros(q)  # the held inputs
        self._x: dict[int, np.ndarray] | None = None
        self._outward = [a.id for a in scn.agents if a.disturbance.name == "worst_case"]
        self.steers = bool(self._outward)  # step() needs the commands' x_bar
        t0, t1 = ca.SX.sym("t0"), ca.SX.sym("t1")
        ins, outs_x, outs_w = [], [], []
        for a in scn.agents:
            f = agent_dynamics(a)
            x, u = ca.SX.sym(f"x{a.id}", a.n), ca.SX.sym(f"u{a.id}", a.m)
            p, p1 = ca.SX.sym(f"p{a.id}", a.n), ca.SX.sym(f"q{a.id}", a.n)
            dist = a.disturbance

            def rhs(xx, tt, f=f, u=u, p=p, dist=dist):
                return f(xx, u) + dist.expr(tt, p)  # eq. (1)
            outs_x.append(rk4(rhs, x, t0, self.h, scn.world_substeps))
            outs_w.append(dist.expr(t1, p1))
            ins += [x, u, p, p1]
        X, Uin, Pin, P1in = (ca.vertcat(*ins[k::4]) for k in range(4))
        # all agents in one compiled call: x(t0 + h) from x(t0), and w(t1) with the next tick's parameters;
        # cse: the terms every agent shares (a common w(t)) are evaluated once, to the same bits
        fn = ca.Function("world", [X, Uin, t0, Pin, t1, P1in], [ca.vertcat(*outs_x), ca.vertcat(*outs_w)],
                         {"cse": True})
        self._wfn = ca.Function("w", [t1, P1in], [ca.vertcat(*outs_w)], {"cse": True})
        # the random disturbances' draws, per state dimension: agents, seeds, bounds and where they go in p
        random = [a for a in scn.agents if a.disturbance.name == "uniform_ball"]
        self._draws = []
        for n in sorted({a.n for a in random}):
            grp = [a for a in random if a.n == n]
            idx = np.concatenate([np.arange(self._slices[a.id].start, self._slices[a.id].stop) for a in grp])
            self._draws.append((n, np.array([a.id for a in grp]),
                                np.array([int(a.disturbance.params.get("seed", 0)) for a in grp]),
                                np.array([float(a.disturbance.params["bound"]) for a in grp]), idx))
        self._p_tick, self._p = -1, np.zeros(o)
        self._p_next = self._params(0)
        self.W = np.asarray(self._wfn(0.0, self._p_next)).ravel()  # w at the current tick's start (the logs)
        # the buffers of the compiled call: inputs written in place, outputs read back
        self._buf, self._eval = fn.buffer()
        self._in_X, self._in_t0, self._in_P = np.zeros(o), np.zeros(1), np.zeros(o)
        self._in_t1, self._in_P1 = np.zeros(1), np.zeros(o)
        self._out_X, self._out_W = np.zeros(o), np.zeros(o)
        for k, a in enumerate((self._in_X, self.U, self._in_t0, self._in_P, self._in_t1, self._in_P1)):
            self._buf.set_arg(k, memoryview(a))
        self._buf.set_res(0, memoryview(self._out_X))
        self._buf.set_res(1, memoryview(self._out_W))
        self._p_fixed = not self._draws and not self._outward

    def _params(self, tick: int) -> np.ndarray:
        """p of every agent at `tick` (the random disturbances' samples; zero for the others)."""
        p = np.zeros(self._p.size)
        for n, ids, seeds, bounds, idx in self._draws:
            p[idx] = ball_draws(seeds, ids, bounds, n, tick).ravel()
        return p

    @property
    def x(self) -> dict[int, np.ndarray]:
        """Each agent's state: read-only views of this tick's X."""
        if self._x is None:
            X = self.X
            self._x = {i: X[s] for i, s in self._slices.items()}
        return self._x

    @property
    def u_held(self) -> dict[int, np.ndarray]:
        return {i: self.U[s].copy() for i, s in self._uslices.items()}

    @property
    def t(self) -> float:
        return self.tick * self.h

    @property
    def done(self) -> bool:
        return self.tick >= self.ticks

    def state_slice(self, i: int) -> slice:
        return self._slices[i]

    def disturbance(self, i: int) -> np.ndarray:
        """w_i at the current tick's start (for the logs)."""
        return self.W[self._slices[i]].copy()

    def step(self, commands: dict[int, np.ndarray], x_bar: dict[int, np.ndarray] | None = None) -> dict[int, np.ndarray]:
        """Integrate all agents over [t, t + h] with the commands held; return the new states. x_bar (the
        commands' nominal states) steers the worst_case disturbance outward from the tube's centre."""
        for i in self._outward:
            s = self._slices[i]
            z = self.X[s] - x_bar[i] if x_bar is not None and i in x_bar else np.zeros(s.stop - s.start)
            self._p_next[s] = self.scn.agent(i).disturbance.outward(z)
        U, us = self.U, self._uslices
        if len(commands) == len(us):  # every agent's: one gather
            U[:] = np.concatenate([commands[i] for i in self.ids])
        else:
            for i, u in commands.items():
                U[us[i]] = u
        self.step_held()
        return self.x

    def step_held(self) -> None:
        """`step` with the inputs already in `U` (written in place by the caller); the new states in X (and x)."""
        self._in_X[:] = self.X
        self._in_t0[0] = self.tick * self.h  # = self.t
        self._in_t1[0] = (self.tick + 1) * self.h  # = the next tick's self.t
        if self._p_fixed:  # no random or steered disturbance: p stays 0 (the buffers' zeros)
            p1 = self._p_next
        else:
            self._in_P[:] = self._p_next  # this tick's parameters, drawn when it began
            p1 = self._params(self.tick + 1)
            for i in self._outward:  # held until the next tick's x_bar sets it: the logged w of the next tick
                p1[self._slices[i]] = self._p_next[self._slices[i]]
            self._in_P1[:] = p1
        self._eval()
        xn = self._out_X
        if not _all(_isfinite(xn)):  # = np.isfinite(xn).all(), without ndarray.all's Python layer
            i = next(i for i, s in self._slices.items() if not np.isfinite(xn[s]).all())
            s, u = self._slices[i], self.U[self._uslices[i]]
            raise WorldError(f"agent {i}: state became non-finite at t = {self.t + self.h:.6g} s "
                             f"(x = {self.X[s].tolist()} at t = {self.t:.6g} s, u = {u.tolist()})")
        self.tick += 1
        self.X = xn.copy()
        self.X.flags.writeable = False
        self._x = None
        self._p_next = p1
        self.W = self._out_W.copy()
