"""The nominal DFHOCP of agent i, eqs. (19a)-(19d), built once as a compiled CasADi solver.

Multiple shooting over N = T / delta intervals with an RK4 step of the nominal
dynamics (19b); decision variables stage by stage w = [x_0, u_0, x_1, ..., u_{N-1}, x_N].
Constraints: x_k in x_des + E_bar_i and u_k in U_bar_i (19c) as simple bounds,
V_i(x_N - x_des) <= eta_i (19d), and per neighbour j the coupling
||x_k - y_{j,k}||^2 <= (d_i - eps - z_i - z_j)^2 at every predicted stage,
with the neighbour's predicted trajectory y_j as a parameter (Algorithm 1).
With `slots` = M > 0 (collision avoidance), M more rows per stage: ||P x_k - c_{s,k}||^2 >= s_ij^2 with
P x the position and c_s the trajectory of the agent in slot s, a parameter; an empty slot is relaxed
through its bound (-inf), like an inactive coupling row.
"""
from __future__ import annotations

import time
import zlib
from dataclasses import dataclass
from typing import NamedTuple

import casadi as ca
import numpy as np

from tubempc.agents import codegen
from tubempc.agents.codegen import nlp_key
from tubempc.problem import cache
from tubempc.problem import scenario
from tubempc.problem.dynamics import rk4_fixed_u

FEAS_TOL = 1e-6

# The Lagrangian's Hessian is convexified by clipping its negative eigenvalues (per block) to a margin; where it
# is positive definite, as on the paper's transient, the step is the exact Newton step. "regularize" (the
# earlier choice) shifts the whole Hessian by a multiple of I whenever a Gershgorin bound cannot exclude a
# negative eigenvalue, which damps the steps: agent 2 of paper.toml took 230 QPs over the 100-step loop (11 at
# step 0) against 150 (5) clipped, to the same plans (BENCHMARKS.md, "QPs of the transient").
# calc_lam_p False: the parameters' multipliers (nlp_grad after every solve, a fifth of the generated code) are
# never read.  qrqp's max_iter is set per OCP (NominalOCP) to nw + ng, one active-set change per bound and
# constraint: qrqp can cycle, enforcing and dropping one nearly degenerate constraint without reducing |du|, until
# its default 1000 iterations (paper's agent 2 at step 6: 38-52 ms; crossing.toml: one 5.7 s solve).  The cost:
# one IPOPT rescue more on the generated seed 34 (bench/rescue_scan.py); 2 (nw + ng) had none, but made
# crossing's slowest solve 0.5 s (BENCHMARKS.md, "qrqp's cycling").
SOLVERS = {
    "sqpmethod": ("sqpmethod", {"qpsol": "qrqp", "qpsol_options": {"print_iter": False, "print_header": False,
                                                                   "print_info": False, "error_on_fail": False},
                                "print_header": False, "print_iteration": False, "print_status": False,
                                "print_time": False, "max_iter": 50, "tol_pr": 1e-8, "tol_du": 1e-6,
                                "min_step_size": 1e-12, "convexify_strategy": "eigen-clip",
                                "error_on_fail": False, "calc_lam_p": False}),
    "sqpmethod-osqp": ("sqpmethod", {"qpsol": "osqp", "qpsol_options": {"osqp": {"verbose": False, "eps_abs": 1e-9,
                                                                                   "eps_rel": 1e-9, "polish": True},
                                                                          "error_on_fail": False},
                                     "print_header": False, "print_iteration": False, "print_status": False,
                                     "print_time": False, "max_iter": 50, "convexify_strategy": "eigen-clip",
                                     "error_on_fail": False}),
    "ipopt": ("ipopt", {"ipopt": {"print_level": 0, "sb": "yes", "tol": 1e-8, "max_iter": 200,
                                  "warm_start_init_point": "yes", "warm_start_bound_push": 1e-9,
                                  "warm_start_mult_bound_push": 1e-9, "mu_init": 1e-4},
                        "print_time": False, "error_on_fail": False}),
}
SOLVERS["sqpmethod-c"] = SOLVERS["sqpmethod"]  # the same method, its functions compiled (see agents/codegen.py)
SOLVERS["sqpmethod-auto"] = SOLVERS["sqpmethod"]  # the default: sqpmethod until the compiled library is ready
COMPILED = {"sqpmethod-c", "sqpmethod-auto"}
assert tuple(SOLVERS) == scenario.SOLVERS


def solver_entry(key: str) -> str:
    return f"solver-{key}.casadi"


def cached_nlpsol(name: str, plugin: str, nlp: dict, opts: dict, key: str | None = None) -> ca.Function:
    """ca.nlpsol, or the same solver deserialized from the disk cache (built once per problem:
    its derivatives and sparsity patterns are not computed again).  key: nlp_key(nlp, plugin, opts)."""
    entry = solver_entry(key or nlp_key(nlp, plugin, opts))
    blob = cache.load(entry)
    if blob is not None:
        try:
            return ca.Function.deserialize(zlib.decompress(blob).decode())
        except Exception:  # noqa: BLE001 - a damaged entry is rebuilt
            pass
    solver = ca.nlpsol(name, plugin, nlp, opts)
    cache.store(entry, zlib.compress(solver.serialize().encode(), 1))  # 2.6 MB -> 0.35 MB for the paper's OCP
    return solver


class _CasadiSolver:
    """A casadi nlpsol, called with lists (numpy -> DM conversion costs more than the solve itself)."""

    def __init__(self, fn: ca.Function):
        self.fn = fn

    def call(self, args: list[np.ndarray]) -> np.ndarray:
        """The results in one array: x, g, lam_x, lam_g, 0.0 (the layout NominalOCP reads)."""
        r = self.fn.call([a.tolist() for a in args])
        out = np.array(r[0].nonzeros() + r[2].nonzeros() + r[3].nonzeros() + r[4].nonzeros() + [0.0])
        out.setflags(write=False)  # as codegen.CompiledSolver's
        return out

    @staticmethod
    def violation(args, w: np.ndarray, g: np.ndarray) -> float:
        """max(lbx - x, x - ubx, lbg - g, g - ubg, 0), NaN if x or g is not finite (codegen does it in C)."""
        if not (np.isfinite(w).all() and np.isfinite(g).all()):
            return float("nan")
        lbw, ubw, lbg, ubg = args[2:6]
        # ndarray.max, not np.max: the wrapper costs more than the reduction on these sizes
        return max(float((lbw - w).max()), float((w - ubw).max()), float((lbg - g).max()),
                   float((g - ubg).max()), 0.0)

    def status(self) -> tuple[str, int]:
        st = self.fn.stats()
        return str(st.get("return_status", "")), int(st.get("iter_count", -1))

    def solve(self, args: list[np.ndarray]) -> tuple:
        """One solve: (the results in one array, None (its views: the caller's), violation, status, iterations,
        the solve's time in seconds, None (no followers)); codegen.CompiledSolver.solve in one call into C."""
        t0 = time.perf_counter()  # instrumentation only: never feeds back into the control
        r = self.call(args)  # w, g, lam_x, lam_g, 0.0
        elapsed = time.perf_counter() - t0
        nx = args[0].size
        status, iters = self.status()
        return r, None, self.violation(args, r[:nx], r[nx:nx + args[4].size]), status, iters, elapsed, None


RESCUE = "ipopt-rescue"  # the ladder's second rung: IPOPT from the primal guess alone, restoration phase on
RESCUE_OPTS = ("ipopt", {"ipopt": {"print_level": 0, "sb": "yes", "tol": 1e-8, "max_iter": 500},
                         "print_time": False, "error_on_fail": False})
COLD_STARTS = ("hold", "rollout", "line")


class Attempt(NamedTuple):  # a NamedTuple: built once per solve, several times cheaper than a frozen dataclass
    solver: str
    status: str
    iterations: int
    time_s: float
    accepted: bool


@dataclass(slots=True)
class Solution:
    w: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray
    x_bar: np.ndarray  # (N+1, n)
    u_bar: np.ndarray  # (N, m)
    status: str
    iterations: int
    solve_time_s: float  # all attempts
    violation: float
    accepted: bool
    solver: str = ""  # the rung whose solution this is
    attempts: tuple[Attempt, ...] = ()
    flat: np.ndarray | None = None  # the solver's results, w, g, lam_x, lam_g, 0.0 (the arrays above are views)
    follow: list | None = None  # the OCP's followers at this w, evaluated by the compiled solve (see follower)


@dataclass(frozen=True)
class JobBuffer:
    """One solve's inputs in one preallocated float64 array `flat` (its bytes are the job a solver process
    receives), and views of it.  p = [Y, C, ref] is itself one view: the solver's parameter argument.  In `flat`,
    w0, lam_x, lam_g, x_init are adjacent (the warm start's one gather) and so are active, Y (the neighbours')."""
    flat: np.ndarray
    w0: np.ndarray  # (nw,) the primal warm start
    lam_x: np.ndarray  # (nw,) the multipliers' warm start (zeros: none)
    lam_g: np.ndarray  # (ng,)
    Y: np.ndarray  # (n_nb, N+1, n) the neighbours' predictions
    C: np.ndarray  # (M, N+1, 2) the collision slots' trajectories
    p: np.ndarray  # the NLP's parameter vector: Y, C, ref
    x_init: np.ndarray  # (n,) x_bar(t_k), eq. (19b)
    active: np.ndarray  # (n_nb,) 1.0 where the pair constrains the solve
    limits: np.ndarray  # (n_nb,) the coupling limits
    lower: np.ndarray  # (M,) the collision rows' lower bounds
    active_Y: np.ndarray  # active, then Y flat: one view


def job_buffer(nw: int, ng: int, n: int, m: int, N: int, n_nb: int, slots: int, ref: np.ndarray) -> JobBuffer:
    sizes = (("w0", nw), ("lam_x", nw), ("lam_g", ng), ("x_init", n), ("active", n_nb), ("Y", n_nb * (N + 1) * n),
             ("C", slots * (N + 1) * 2), ("ref", n + m), ("limits", n_nb), ("lower", slots))
    flat = np.zeros(sum(k for _, k in sizes))
    at, v = 0, {}
    for name, k in sizes:
        v[name] = flat[at:at + k]
        at += k
    v["ref"][:] = ref
    at = 2 * nw + ng + n
    p = flat[at + n_nb:at + n_nb + v["Y"].size + v["C"].size + n + m]
    return JobBuffer(flat, v["w0"], v["lam_x"], v["lam_g"], v["Y"].reshape(n_nb, N + 1, n),
                     v["C"].reshape(slots, N + 1, 2), p, v["x_init"], v["active"], v["limits"], v["lower"],
                     flat[at:at + n_nb + v["Y"].size])


_COLD_FNS: dict[tuple, tuple] = {}  # cold-start functions, one per model, horizon and input box


class NominalOCP:
    """One agent's tightened nominal OCP with `n_nb` neighbour trajectories as parameters."""

    def __init__(self, f: ca.Function, *, n: int, m: int, N: int, delta: float, x_des, u_ss, Q, R, P, eta: float,
                 x_box, u_box, limits, cost: str = "tracking", solver: str = "sqpmethod", K=None,
                 ladder: bool = True, slots: int = 0, position=(0, 1), follow: tuple = ()):
        """follow: (casadi Function, offsets into w of its inputs) each: functions of a solution's w that the
        compiled solver evaluates with the solve (`followers`, their values: `follower`)."""
        self.n, self.m, self.N, self.n_nb = n, m, N, len(limits)
        self.slots, self.position = slots, list(position)
        self.limits = np.asarray(limits, dtype=float)
        xs = [ca.SX.sym(f"x{k}", n) for k in range(N + 1)]
        us = [ca.SX.sym(f"u{k}", m) for k in range(N)]
        Y = ca.SX.sym("Y", self.n_nb * (N + 1) * n)
        # x_des and the input reference are parameters, so that agents that differ only in them share one solver
        ref = ca.SX.sym("ref", n + m)
        xd, uref = ref[:n], ref[n:]
        self._ref = np.concatenate([np.asarray(x_des, float).ravel(),
                                    np.asarray(u_ss, float).ravel() if cost == "tracking" else np.zeros(m)])
        C = ca.SX.sym("C", slots * (N + 1) * 2)  # the trajectories (positions) of the M collision slots
        Qd, Rd, Pd = ca.DM(Q), ca.DM(R), ca.DM(P)
        J = 0
        g, lbg, ubg = [], [], []
        for k in range(N):
            e, du = xs[k] - xd, us[k] - uref
            J += delta * (ca.bilin(Qd, e, e) + ca.bilin(Rd, du, du))  # F_i, eq. (19a)
            g.append(xs[k + 1] - rk4_fixed_u(f, xs[k], us[k], delta))  # eq. (19b)
            lbg += [0.0] * n
            ubg += [0.0] * n
            for j in range(self.n_nb):  # coupling with the neighbour's prediction at stage k+1
                y = Y[(j * (N + 1) + k + 1) * n:(j * (N + 1) + k + 2) * n]
                d = xs[k + 1] - y
                g.append(ca.dot(d, d))
                lbg.append(-ca.inf)
                ubg.append(float(self.limits[j]) ** 2)
            for c in range(slots):  # collision avoidance with slot c at stage k+1: ||p - c||^2 >= s^2
                d = xs[k + 1][self.position] - C[(c * (N + 1) + k + 1) * 2:(c * (N + 1) + k + 2) * 2]
                g.append(ca.dot(d, d))
                lbg.append(-ca.inf)
                ubg.append(ca.inf)
        eN = xs[N] - xd
        J += ca.bilin(Pd, eN, eN)  # V_i, eq. (19a)
        g.append(ca.bilin(Pd, eN, eN))  # terminal set F_i, eq. (19d)
        lbg.append(-ca.inf)
        ubg.append(float(eta))
        w = []
        for k in range(N):
            w += [xs[k], us[k]]
        w.append(xs[N])
        self._lbg, self._ubg = np.array(lbg), np.array(ubg)
        sg = n + self.n_nb + slots
        self._coupling_rows = np.array([[k * sg + n + j for j in range(self.n_nb)] for k in range(N)],
                                       dtype=int).reshape(N, self.n_nb)
        self._collision_rows = np.array([[k * sg + n + self.n_nb + c for c in range(slots)] for k in range(N)],
                                        dtype=int).reshape(N, slots)
        x_box, u_box = np.asarray(x_box, float), np.asarray(u_box, float)
        self.f, self.x_box = f, x_box
        lbw, ubw = [], []
        for _ in range(N):
            lbw += list(x_box[:, 0]) + list(u_box[:, 0])
            ubw += list(x_box[:, 1]) + list(u_box[:, 1])
        lbw += list(x_box[:, 0])
        ubw += list(x_box[:, 1])
        self._lbw, self._ubw = np.array(lbw), np.array(ubw)
        self._bounds_x = np.concatenate([self._lbw, self._ubw])  # lbw | ubw with x_0 fixed, per solve (_solve)
        self._lbw_x, self._ubw_x = self._bounds_x[:len(lbw)], self._bounds_x[len(lbw):]
        self._x0_bounds = np.r_[0:n, len(lbw):len(lbw) + n].astype(np.intp)  # x_0's entries of both
        self.nw, self.ng = len(lbw), len(lbg)
        self._ubg_active: dict[bytes, np.ndarray] = {}  # active pattern -> ubg
        self._zeros = (np.zeros(self.nw), np.zeros(self.ng))
        if solver not in SOLVERS:
            raise ValueError(f"unknown solver '{solver}' (known: {', '.join(SOLVERS)})")
        plugin, opts = SOLVERS[solver]
        if opts.get("qpsol") == "qrqp":  # qrqp's iterations capped at one active-set change per bound and constraint
            opts = {**opts, "qpsol_options": {**opts["qpsol_options"], "max_iter": self.nw + self.ng}}
        self.solver_opts = (plugin, opts)
        P = ca.vertcat(Y, C, ref) if slots else ca.vertcat(Y, ref)
        self._p_split = (Y.numel(), Y.numel() + (C.numel() if slots else 0))
        self._p = np.concatenate([np.zeros(self._p_split[1]), self._ref])
        self.jb = job_buffer(self.nw, self.ng, n, m, N, self.n_nb, slots, self._ref)  # prepare writes the job here
        self.jb.limits[:] = self.limits  # kept by set_limits
        sw = n + m
        self._x_idx = np.array([[k * sw + i for i in range(n)] for k in range(N + 1)], dtype=np.intp)
        self._u_idx = np.array([[k * sw + n + i for i in range(m)] for k in range(N)], dtype=np.intp)
        self._xu_idx = np.concatenate([self._x_idx.ravel(), self._u_idx.ravel()])  # unpack: both in one gather
        # shift_duals: stage k+1's multipliers at stage k, the last stage's repeated
        self._shift_x = np.r_[sw:N * sw, (N - 1) * sw:N * sw, N * sw:self.nw].astype(np.intp)
        self._shift_g = np.r_[sg:N * sg, (N - 1) * sg:N * sg, N * sg:self.ng].astype(np.intp)
        # the warm start (AgentController.prepare): [w0 | lam_x | lam_g | x_init] of the job buffer gathered from a
        # result [w, g, lam_x, lam_g, 0]
        # at once: w shifted by a stage (its last stage left to the caller: u_loc, x_N+), the multipliers by
        # shift_duals, x_init = the shifted w's x_0 (Algorithm 2, step 3: the nominal successor)
        nw, ng, zero = self.nw, self.ng, 2 * self.nw + 2 * self.ng
        self._warm_idx = np.concatenate([np.arange(sw, nw), np.full(sw, zero),  # w0 (its last stage: the caller's)
                                         np.full(n, zero), nw + ng + self._shift_x[n:],  # lam_x (x_0's: zero)
                                         2 * nw + ng + self._shift_g, np.arange(sw, sw + n)]).astype(np.intp)
        self._warm_out = self.jb.flat[:self._warm_idx.size]  # the warm start's destination
        self._r_parts = (slice(0, nw), slice(nw + ng, 2 * nw + ng), slice(2 * nw + ng, -1))  # w, lam_x, lam_g of r
        self._lbg_lower: tuple[bytes, np.ndarray] | None = None  # the last collision lbg, by its lower bounds
        self._nlp = {"x": ca.vertcat(*w), "f": J, "g": ca.vertcat(*g), "p": P}
        name = "ocp_sqpmethod" if solver in COMPILED else f"ocp_{solver.replace('-', '_')}"
        key = nlp_key(self._nlp, plugin, opts)
        self.solver = _CasadiSolver(cached_nlpsol(name, plugin, self._nlp, opts, key))
        self.solver_name = solver
        self.followers = [self.fast(fn) for fn, _ in follow]  # called as the controller's small functions
        self._follow = codegen.Followers([(f, fn, offs) for f, (fn, offs) in zip(self.followers, follow)])
        if solver in COMPILED:  # the same solver, compiled (sqpmethod-c: before its first solve; auto: when ready)
            self.solver = codegen.switching_solver(self.solver, self.solver.fn, key, wait=solver == "sqpmethod-c",
                                                   source=cache.path(solver_entry(key)), unpack=self._xu_idx,
                                                   follow=self._follow, blocks=[(N + 1, n), (N, m)])
        self._g = ca.Function("g", [self._nlp["x"], P], [self._nlp["g"]])
        self.ladder = ladder
        self._rescue: ca.Function | None = None  # built on first need, once
        self._cold_args = (f, n, m, N, delta, u_box)
        self._cold_params = (np.asarray(x_des, float), np.asarray(u_ss, float), None if K is None else np.asarray(K, float))

    @staticmethod
    def _cold_start_fn(kind: str, f, n, m, N, delta, u_box) -> ca.Function | None:
        """w0 for the t=0 problem as a function of (x0, x_des, u_ss, K), an SX function built once per
        model, horizon and input box and shared by every agent with them:
        hold: x0 repeated with u_ss; rollout: the terminal controller u = u_ss - K (x - x_des) clipped
        to U_bar, integrated by the OCP's own RK4 (so the guess satisfies (19b) exactly); line: the
        straight line to x_des with inverse-dynamics inputs (3 Newton steps on f(x_k, u) = dx/delta)
        projected into U_bar."""
        key = (kind, id(f), n, m, N, delta, np.asarray(u_box, float).tobytes())
        if key in _COLD_FNS:
            return _COLD_FNS[key][1]
        x0, xd, us, Kd = ca.SX.sym("x0", n), ca.SX.sym("x_des", n), ca.SX.sym("u_ss", m), ca.SX.sym("K", m, n)
        lo, hi = ca.DM(u_box[:, 0]), ca.DM(u_box[:, 1])
        fn = None
        if kind == "hold":
            fn = ca.vertcat(*([x0, us] * N), x0)
        elif kind == "rollout":
            x, w = x0, []
            for _ in range(N):
                u = ca.fmin(ca.fmax(us - Kd @ (x - xd), lo), hi)
                w += [x, u]
                x = rk4_fixed_u(f, x, u, delta)
            fn = ca.vertcat(*w, x)
        elif kind == "line" and m == n:
            xs, uu = ca.SX.sym("xs", n), ca.SX.sym("uu", m)
            fx = f(xs, uu)
            newton = ca.Function("newton", [xs, uu], [ca.jacobian(fx, uu), fx])
            w = []
            for k in range(N):
                xk, xn = x0 + (k / N) * (xd - x0), x0 + ((k + 1) / N) * (xd - x0)
                u, v = us, (xn - xk) / delta
                for _ in range(3):
                    Ju, fv = newton(0.5 * (xk + xn), u)
                    u = u - ca.solve(Ju, fv - v)
                w += [xk, ca.fmin(ca.fmax(u, lo), hi)]
            fn = ca.vertcat(*w, xd)
        if fn is not None:
            fn = ca.Function(f"cold_{kind}", [x0, xd, us, Kd], [fn])
        _COLD_FNS[key] = (f, fn)  # f kept alive, so that its id stays its own
        return fn

    @staticmethod
    def follower(sol: "Solution", k: int) -> np.ndarray | None:
        """Follower k's output at sol.w as the compiled solve evaluated it (shaped like np.asarray of its DM, a
        read-only view: codegen.CompiledSolver.solve), or None (not evaluated)."""
        return None if sol.follow is None else sol.follow[k]

    def fast(self, fn: ca.Function):
        """fn itself, or fn compiled (codegen.CompiledFunction, switched to like the solver) when this OCP's
        solver is a compiled one: for the controller's small per-step functions."""
        return codegen.switching_function(fn, self.solver_name == "sqpmethod-c") if self.solver_name in COMPILED else fn

    def cold_start(self, x0: np.ndarray, kind: str = "rollout") -> np.ndarray:
        """The t=0 initial guess w0 (see _cold_start_fn)."""
        xd, us, K = self._cold_params
        fn = None if kind == "rollout" and K is None else self._cold_start_fn(kind, *self._cold_args)
        if fn is None:
            raise ValueError(f"cold start '{kind}' unavailable (known: {', '.join(COLD_STARTS)}; rollout needs K, "
                             "line needs m = n)")
        return np.asarray(fn(x0, xd, us, np.zeros((self.m, self.n)) if K is None else K)).ravel()

    def rescue(self) -> "_CasadiSolver":
        if self._rescue is None:
            plugin, opts = RESCUE_OPTS
            self._rescue = _CasadiSolver(cached_nlpsol("ocp_ipopt_rescue", plugin, self._nlp, opts))
        return self._rescue

    def set_limits(self, limits) -> None:
        """New coupling limits (they enter only the constraint bounds, so nothing is rebuilt)."""
        self.limits = np.asarray(limits, dtype=float)
        self.jb.limits[:] = self.limits
        if self.n_nb:
            self._ubg[self._coupling_rows] = self.limits[None, :] ** 2
        self._ubg_active = {}

    def unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(x_bar (N+1, n), u_bar (N, m)) of w: read-only views of one new array (one gather)."""
        xu = w.take(self._xu_idx)
        xu.setflags(write=False)
        a = (self.N + 1) * self.n
        return xu[:a].reshape(self.N + 1, self.n), xu[a:].reshape(self.N, self.m)

    @staticmethod
    def pack(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.concatenate([np.hstack([x[:-1], u]).ravel(), x[-1]])

    def shift_duals(self, lam_x: np.ndarray, lam_g: np.ndarray, out: tuple[np.ndarray, np.ndarray] | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
        """Shift stage-wise multipliers by one stage (last stage repeated) for the warm start (into `out`)."""
        lx, lg = out if out is not None else (np.empty(self.nw), np.empty(self.ng))
        np.take(lam_x, self._shift_x, out=lx)
        lx[:self.n] = 0.0  # x_0 is fixed by its bounds
        np.take(lam_g, self._shift_g, out=lg)
        return lx, lg

    def collision_bounds(self, lower: np.ndarray) -> np.ndarray:
        """lbg with the collision rows' lower bounds `lower` (M,): s_ij^2 of the agent in each slot, -inf when empty."""
        lbg = self._lbg.copy()
        lbg[self._collision_rows] = np.asarray(lower, dtype=float)[None, :]
        return lbg

    def _params(self, Y: np.ndarray, C: np.ndarray | None) -> np.ndarray:
        """The NLP's parameters: the neighbour predictions, the collision slots' trajectories (if any), then
        x_des and the input reference (written into one preallocated buffer)."""
        p, a, b = self._p, self._p_split[0], self._p_split[1]
        if self.n_nb:
            p[:a] = np.asarray(Y, dtype=float).reshape(-1)
        if self.slots:
            p[a:b] = np.asarray(C, dtype=float).reshape(-1)
        return p

    def solve(self, x_init: np.ndarray, Y: np.ndarray, active: np.ndarray, w0: np.ndarray,
              lam_x0: np.ndarray | None = None, lam_g0: np.ndarray | None = None, collide=None) -> Solution:
        """Y: (n_nb, N+1, n) neighbour predictions; active: which pairs constrain this solve;
        collide: (C (M, N+1, 2) slot trajectories, (M,) lower bounds of their rows), when M > 0.
        The inputs are copied into the job buffer `jb` (AgentController.prepare writes them there: solve_job)."""
        jb = self.jb
        jb.x_init[:] = x_init
        if self.n_nb:
            jb.Y[:] = Y
        jb.active[:] = active
        jb.w0[:] = w0
        jb.lam_x[:] = 0.0 if lam_x0 is None else lam_x0
        jb.lam_g[:] = 0.0 if lam_g0 is None else lam_g0
        if self.slots:
            jb.C[:], jb.lower[:] = collide
        return self._solve()

    def _solve(self) -> Solution:
        """The solve of the job in `jb`.

        The ladder: the configured solver; if its result is not accepted (not finite, or a
        constraint violated by more than FEAS_TOL, whatever its status says), IPOPT from the same
        primal guess (RESCUE).  The returned Solution is the first accepted attempt, else the first
        one (whose point names the violated constraints as without the ladder), and lists every attempt.  Deterministic: the same inputs give the same attempts."""
        jb = self.jb
        self._bounds_x.put(self._x0_bounds, jb.x_init)  # eq. (19b): x_bar(t_k) given, in lbw and ubw (preallocated)
        ubg = self._ubg
        if self.n_nb:  # the coupling rows of inactive pairs relaxed, one ubg per pattern
            key = jb.active.tobytes()
            ubg = self._ubg_active.get(key)
            if ubg is None:
                ubg = self._ubg.copy()
                ubg[self._coupling_rows[:, jb.active == 0.0]] = np.inf
                self._ubg_active[key] = ubg
        lbg = self._lbg
        if self.slots:
            lower = jb.lower.tobytes()
            if self._lbg_lower is None or self._lbg_lower[0] != lower:
                self._lbg_lower = (lower, self.collision_bounds(jb.lower))
            lbg = self._lbg_lower[1]
        args = [jb.w0, jb.p, self._lbw_x, self._ubw_x, lbg, ubg, jb.lam_x, jb.lam_g]  # the same arrays every solve
        sol = self._attempt(self.solver, self.solver_name, args)
        if sol.accepted or not self.ladder:
            return sol
        first = sol
        args[6:8] = self._zeros  # IPOPT starts from the primal guess; its multipliers start at zero
        sol = self._attempt(self.rescue(), RESCUE, args)
        if not sol.accepted:
            sol, first = first, sol  # every rung failed: the first rung's point, as without the ladder
        sol.attempts = first.attempts + sol.attempts if sol.accepted else sol.attempts + first.attempts
        sol.solve_time_s += first.solve_time_s
        return sol

    def solve_job(self, job) -> Solution:
        """Solve an `AgentController.prepare` job (in any process holding this OCP): written into this OCP's
        job buffer (prepare, or the solver process's decoding) or copied there."""
        if job.limits.tobytes() != self.limits.tobytes():
            self.set_limits(job.limits.copy())
        if job.buf is self.jb.flat:
            return self._solve()
        collide = {"collide": job.collide} if job.collide is not None else {}
        return self.solve(job.x_init, job.Y, job.active, job.w0, job.lam_x, job.lam_g, **collide)

    def _attempt(self, solver, name: str, args: list) -> Solution:
        r, views, viol, status, iters, elapsed, fo = solver.solve(args)  # r: w, g, lam_x, lam_g, 0.0; viol NaN: not finite
        if views is None:
            w, lam_x, lam_g = map(r.__getitem__, self._r_parts)
            x, u = self.unpack(w)
        else:  # views of r and of x_bar, u_bar gathered in C
            w, lam_x, lam_g, x, u = views
        accepted = viol <= FEAS_TOL  # judge by feasibility, not the status string
        return Solution(w, lam_x, lam_g, x, u, status, iters, elapsed, viol, accepted, name,
                        (Attempt(name, status, iters, elapsed, accepted),), r, fo)

    def violations(self, w: np.ndarray, Y: np.ndarray, active: np.ndarray, x_init: np.ndarray,
                   collide=None) -> list[tuple[float, str]]:
        """Named constraint violations at w, largest first (for the t=0 infeasibility message)."""
        n, N = self.n, self.N
        out = []
        g = np.asarray(self._g(w, self._params(Y, collide[0] if self.slots else None))).ravel()
        lbw, ubw = self._lbw.copy(), self._ubw.copy()
        lbw[:n] = ubw[:n] = x_init
        sg = n + self.n_nb + self.slots
        for k in range(N):
            dv = np.abs(g[k * sg:k * sg + n]).max()
            if dv > FEAS_TOL:
                out.append((dv, f"dynamics (19b) at stage {k}"))
            for j in range(self.n_nb):
                v = g[k * sg + n + j] - self.limits[j] ** 2
                if active[j] and v > FEAS_TOL:
                    out.append((float(np.sqrt(g[k * sg + n + j]) - self.limits[j]),
                                f"coupling with neighbour #{j} at stage {k + 1}: distance beyond "
                                f"{self.limits[j]:.4g}"))
            for c in range(self.slots):
                lo = collide[1][c]
                v = lo - g[k * sg + n + self.n_nb + c]
                if v > FEAS_TOL:
                    out.append((float(np.sqrt(lo) - np.sqrt(max(g[k * sg + n + self.n_nb + c], 0.0))),
                                f"collision with slot #{c} at stage {k + 1}: distance below {np.sqrt(lo):.4g}"))
        v = g[-1] - self._ubg[-1]
        if v > FEAS_TOL:
            out.append((float(v), f"terminal set (19d): V(e_bar(T)) = {g[-1]:.4g} > eta = {self._ubg[-1]:.4g}"))
        bv = np.maximum(lbw - w, w - ubw)
        if bv.max() > FEAS_TOL:
            idx = int(np.argmax(bv))
            k, r = divmod(idx, n + self.m)
            kind = "state box E_bar (19c)" if r < n or k == N else "input box U_bar (19c)"
            out.append((float(bv.max()), f"{kind} at stage {k}"))
        return sorted(out, reverse=True)
