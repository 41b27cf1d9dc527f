"""The agent's controller: a sans-I/O object (data in, data out), Algorithms 1 and 2.

Two halves, so that a feedback tick never waits for a solve:
`make_plan(step)` solves the DFHOCP of a sampling instant from the propagated nominal
state (Algorithm 2 never resets it to the measurement, so only step 0 needs x(0))
and can run during the previous sampling period; `feedback(tick, x)` evaluates
u = u_bar - k (x - x_bar), eqs. (15)/(20), from the plan of the tick's instant.
`candidate(step)` is the Appendix B replacement of a plan that is not ready in
time.  `on_tick` = plan if due + feedback, the in-process loop's one call.
Neighbour plans arrive through `receive_plan`; which plan is used for which
neighbour is decided here (Algorithm 1 with the priority `rank`), so the
in-process loop and the multi-process runtime behave identically.  So is the
event-triggered exchange (`exchange = "triggered"`): `outgoing` turns a new plan
into the message to send (the plan, or an `Unchanged` notice when it stays within
delta_j of the last sent plan, shifted) and `receive_unchanged` takes a neighbour's.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from tubempc.agents.ocp import NominalOCP, Solution
from tubempc.problem.tube import AgentDesign, Design
from tubempc.problem import models, spatial
from tubempc.problem.dynamics import agent_dynamics, rk4_fixed_u
from tubempc.problem.graph import coupling_limit
from tubempc.protocol.messages import Plan, SolveInfo, Unchanged, hold_shift
from tubempc.problem.scenario import Scenario


_PLAN, _SOLVE_INFO = Plan.positional(), SolveInfo.positional()  # the controller's own, checked, arrays (_adopt)
COLD_START = "rollout"  # the t=0 initial guess, see NominalOCP.cold_start (measured: BENCHMARKS.md)


class InfeasibleStart(RuntimeError):
    """The t=0 problem has no feasible point: Theorem 1 needs it feasible."""


class TooManyNear(InfeasibleStart):
    """More agents near than the OCP has collision slots (stops the run like an infeasible start)."""


@dataclass(slots=True)
class PlanJob:
    """The inputs of one DFHOCP solve, as data: `NominalOCP.solve_job` solves it anywhere (in this
    process or a solver worker), `AgentController.complete` adopts the result."""
    agent_id: int
    step: int
    epoch: int  # the controller's restart count: a job of an earlier epoch is stale
    x_init: np.ndarray  # x_bar(t_k), eq. (19b)
    Y: np.ndarray  # neighbour predictions (n_nb, N+1, n)
    active: np.ndarray  # 1.0 where the pair constrains the solve
    w0: np.ndarray
    lam_x: np.ndarray | None
    lam_g: np.ndarray | None
    limits: np.ndarray  # the coupling limits the OCP must have
    late: int  # higher-priority neighbours whose step-k plan was missing
    collide: tuple | None = None  # collision avoidance: (slot trajectories, their rows' lower bounds)
    buf: np.ndarray | None = None  # the OCP's job buffer (ocp.JobBuffer.flat) the arrays above are views of


@dataclass
class Output:
    tick: int
    u: np.ndarray
    x_bar: np.ndarray
    u_bar: np.ndarray
    plan: Plan | None = None
    solve: SolveInfo | None = None


def in_process(scn: Scenario, design: Design, solver: str | None = None) -> dict[int, "AgentController"]:
    """All controllers of a scenario, for the in-process loop."""
    ctrls = {i: AgentController(scn, d, {j: design.agents[j].z_tilde for j in d.neighbours}, solver, scn.rank)
             for i, d in design.agents.items()}
    if scn.collision_avoidance:
        bodies = {a.id: (a.x0, a.radius, design.agents[a.id].z_tilde, design.agents[a.id].speed) for a in scn.agents}
        for c in ctrls.values():
            c.set_bodies(bodies)
    return ctrls


def _dense(fn, *args: np.ndarray) -> np.ndarray:
    """fn's (dense) first output at numpy arguments; a casadi Function gets lists (the numpy -> DM -> numpy
    conversions cost more than these small evaluations: issue 18)."""
    if isinstance(fn, ca.Function) and fn.sparsity_out(0).is_dense():
        return np.array(fn.call([a.tolist() for a in args])[0].nonzeros()).reshape(fn.size_out(0), order="F")
    return np.asarray(fn(*args))


class AgentController:
    """Agent i's controller.  `neighbour_z` maps each j in N_i to its tube radius z_j
    (announced by j over the network, or taken from a full design in-process)."""

    def __init__(self, scn: Scenario, d: AgentDesign, neighbour_z: dict[int, float], solver: str | None = None,
                 rank: dict[int, int] | None = None, neighbour_trigger: dict[int, float] | None = None):
        agent_id = d.id
        self.rank = rank or scn.rank  # Algorithm 1's priority: a smaller rank solves first
        a = scn.agent(agent_id)
        self.id, self.scn, self.d = agent_id, scn, d
        self.neighbours = tuple(sorted(neighbour_z))
        self.rate, self.delta, self.N = scn.feedback_rate, scn.delta, scn.N
        self.k, self.z_tilde = d.k, d.z_tilde
        self.x_des, self.u_ss, self.n, self.m = a.x_des, d.u_ss, a.n, a.m
        f = agent_dynamics(a)
        x, u = ca.SX.sym("x", a.n), ca.SX.sym("u", a.m)
        h = self.delta / self.rate
        sub, xk = [], x
        for _ in range(self.rate - 1):  # x_bar at the feedback ticks between two instants
            xk = rk4_fixed_u(f, xk, u, h)
            sub.append(xk.T)
        K = ca.DM(d.terminal.K)
        interval = ca.Function("nominal_interval", [x, u], [ca.vertcat(x.T, *sub)])
        loc_step = ca.Function("loc_step", [x], [rk4_fixed_u(f, x, ca.DM(d.u_ss) - K @ (x - ca.DM(a.x_des)),
                                                             self.delta)])
        nw = self.N * (a.n + a.m) + a.n
        x_box = scn.workspace + np.array([d.z_tilde, -d.z_tilde])  # x_des + E_bar_i
        self.ocp = NominalOCP(f, n=a.n, m=a.m, N=self.N, delta=self.delta, x_des=a.x_des, u_ss=d.u_ss, Q=a.Q, R=a.R,
                              P=d.terminal.P, eta=d.terminal.eta, x_box=x_box, u_box=d.input_box_tightened,
                              limits=[np.inf] * len(self.neighbours), cost=scn.cost, solver=solver or scn.solver,
                              K=d.terminal.K, slots=scn.collision_slots,
                              position=spatial.position_of(models.resolve(a.model)),
                              follow=((interval, (0, a.n)), (loc_step, (nw - a.n,))))  # of x_bar_0, u_bar_0; x_N
        # the compiled solve evaluates both at its solution (ocp.follower): _adopt and prepare then read them
        self._interval, self._loc_step = self.ocp.followers
        if COLD_START != "rollout" or d.terminal.K is not None:  # the t=0 guess's function, built here, not at step 0
            self.ocp._cold_start_fn(COLD_START, *self.ocp._cold_args)
        self._w0_u, self._w0_x = self.ocp.jb.w0[-a.n - a.m:-a.n], self.ocp.jb.w0[-a.n:]  # w0's u_loc, x_N+
        self._w0_x_col = self._w0_x.reshape(a.n, 1)  # as loc_step's output (a column)
        # _neighbour_trajectories: row c of the job's Y (flat) and, per shift s, hold_shift's entries of a plan's x_bar
        jb, nb = self.ocp.jb, len(neighbour_z)
        self._Y_rows = [jb.Y[c].reshape(-1) for c in range(nb)]
        self._hold = [(np.minimum(np.arange(self.N + 1) + s, self.N)[:, None] * a.n + np.arange(a.n)).ravel()
                      for s in range(self.N + 1)]
        self._hold_all: dict[tuple, np.ndarray] = {}  # the neighbours' shifts -> the gather of active and Y
        self._Y_src_flat = np.empty(nb * (self.N + 1) * a.n + 1)  # their x_bar, stacked, then a 1.0 (active's)
        self._Y_src_flat[-1] = 1.0
        self._Y_src = self._Y_src_flat[:-1].reshape(nb * (self.N + 1), a.n)
        # K @ v for u_loc: ndarray.dot of a C-contiguous K runs the same BLAS gemv as matmul (the same bits:
        # compared on 120 000 random m x n cases, m <= 5, n <= 6) at half its call's cost
        K_np = np.asarray(d.terminal.K)
        self._K_dot = K_np.dot if K_np.flags.c_contiguous and K_np.dtype == np.float64 else K_np.__matmul__
        self.inbox: dict[int, dict[int, Plan]] = {j: {} for j in self.neighbours}  # j -> step -> plan
        self.plan: Plan | None = None  # the newest plan
        self.plans: dict[int, tuple[Plan, np.ndarray]] = {}  # step -> (plan, x_bar at its feedback ticks)
        self._floats: dict[int, tuple] = {}  # step -> (its plans entry, x_bar rows and u_bar[0] as floats)
        self._packed: dict[int, tuple] = {}  # step -> (its plans entry, x_bar rows then u_bar[0], its address)
        self._sol: Solution | None = None
        self.lost: set[int] = set()  # neighbours that left the run: no longer coupled
        self.first_step = 0
        self.epoch = 0
        self.fallbacks = 0
        self.late_plans = 0
        self.triggered = scn.exchange == "triggered"
        self.trigger = a.trigger  # delta_j: the band around the last sent plan
        self.sent: Plan | None = None  # the last plan sent in full (triggered exchange)
        self.basis: dict[int, Plan] = {}  # j -> the newest full plan received from j
        self.notices: dict[int, dict[int, int]] = {j: {} for j in self.neighbours}  # j -> step -> since, unresolved
        self.set_neighbour_z(neighbour_z, neighbour_trigger)
        self.collide = scn.collision_avoidance
        self.reach: spatial.Reach | None = None  # collision avoidance: every agent's (x0, r, z, v), see set_bodies
        self.near_inbox: dict[int, dict[int, Plan]] = {}  # j -> step -> plan, every other agent
        self.own_positions: dict[int, np.ndarray] = {}  # step k -> p_i^k
        self._near_version = 0  # bumped by each change of near_inbox, own_positions or lost: _watched's memo
        self._watched_memo: tuple = (None, None)

    # ------------------------------------------------------------ collision avoidance (docs/collision.md)
    def set_bodies(self, bodies: dict[int, tuple]) -> None:
        """Every agent's (x0, radius, z_tilde, speed), announced (or from the full design in-process)."""
        self.reach = spatial.Reach({j: (float(r), float(z), float(v)) for j, (_, r, z, v) in bodies.items()},
                                   self.scn.horizon, self.delta)
        self._pos = {j: spatial.position_of(models.resolve(self.scn.agent(j).model)) for j in bodies}
        self._x0 = {j: np.asarray(x0, dtype=float)[list(self._pos[j])] for j, (x0, *_) in bodies.items()}
        self.near_inbox = {j: {} for j in sorted(bodies) if j != self.id}  # by id: the slots' order
        self._near_version += 1

    def position(self, j: int, step: int) -> np.ndarray | None:
        """p_j^step: x0 before the first plan, else stage 1 of plan step-1 (None if it is not here)."""
        if step <= 0:
            return self._x0[j]
        if j == self.id:
            return self.own_positions.get(step)
        p = self.near_inbox[j].get(step - 1)
        return None if p is None else p.x_bar[1, list(self._pos[j])]

    def plan_position(self, plan: Plan, stage: int) -> np.ndarray:
        """The position p_j of stage `stage` of agent j's plan (j = plan.agent_id; after set_bodies)."""
        return plan.x_bar[stage, list(self._pos[plan.agent_id])]

    def _watched(self, step: int) -> list[int]:
        """The agents whose plan step-1 this one waits for: ||p_i^{k-E} - p_j^{k-E}|| < the watch radius.
        Remembered until what it reads changes: the loop asks can_work of every hosted agent at each event, and each
        ask measured the distance to every other agent of the run."""
        key = (step, self._near_version)
        if self._watched_memo[0] == key:
            return list(self._watched_memo[1])
        out = self._watched_now(step)
        self._watched_memo = (key, tuple(out))
        return out

    def _watched_now(self, step: int) -> list[int]:
        k = step - spatial.LAG
        pi = self.position(self.id, k)
        out = []
        for j in self.near_inbox:
            if j in self.lost:
                continue
            pj = self.position(j, k)
            if pi is not None and pj is not None and spatial.distance(pi, pj) < self.reach.watch(self.id, j):
                out.append(j)
        return out

    def near(self, step: int) -> list[int]:
        """The watched agents near at `step` (both positions from plans step-1): those this solve avoids."""
        pi = self.position(self.id, step)
        return [j for j in self._watched(step) if self.position(j, step) is not None
                and spatial.distance(pi, self.position(j, step)) < self.reach.near(self.id, j)]

    def _collision_waiting(self, step: int) -> list[int]:
        """Plan step-1 of every watched agent; then plan `step` of a higher-priority one near at `step`."""
        missing = [j for j in self._watched(step) if step >= 1 and (step - 1) not in self.near_inbox[j]]
        if missing:
            return missing
        return [j for j in self.near(step) if self._higher(j) and step not in self.near_inbox[j]]

    def _collision_trajectories(self, step: int):
        """(C, lower) for NominalOCP.solve: the step-k plan of a higher-priority agent near, the step-(k-1)
        plan of a lower one shifted (holding its last point); s_ij^2 as the rows' lower bound."""
        M, N = self.ocp.slots, self.N
        C, lower = np.zeros((M, N + 1, 2)), np.full(M, -np.inf)
        used = []
        for j in self.near(step):
            newest = step if self._higher(j) else step - 1
            steps = [s for s in self.near_inbox[j] if s <= newest]
            if not steps:  # step 0, lower priority: the pair is enforced by the lower one (Algorithm 1)
                continue
            used.append(j)
            if len(used) > M:
                raise TooManyNear(f"agent {self.id}: {len(self.near(step))} agents near at step {step} "
                                  f"({self.near(step)}), more than its M = {M} collision slots "
                                  "(problem.collision_slots)")
            p = self.near_inbox[j][max(steps)]
            idx = np.minimum(np.arange(N + 1) + step - p.step, N)
            C[len(used) - 1] = p.x_bar[idx][:, list(self._pos[j])]
            lower[len(used) - 1] = self.reach.safety(self.id, j) ** 2
        return C, lower

    def set_neighbour_z(self, neighbour_z: dict[int, float], neighbour_trigger: dict[int, float] | None = None) -> None:
        """The neighbours' announced tube radii (and triggers delta_j; None: the scenario's), for a controller
        built before they were known."""
        if set(neighbour_z) != set(self.neighbours):
            raise ValueError(f"neighbours {sorted(neighbour_z)} differ from {list(self.neighbours)}")
        a = self.scn.agent(self.id)
        if neighbour_trigger is None:
            neighbour_trigger = {j: self.scn.agent(j).trigger for j in self.neighbours}
        delta = {j: neighbour_trigger[j] if self.triggered else 0.0 for j in self.neighbours}
        self.ocp.set_limits([coupling_limit(a.sensing_range, self.scn.epsilon, self.z_tilde, neighbour_z[j], delta[j])
                             for j in self.neighbours])

    # ------------------------------------------------------------ inputs
    def reads(self, j: int) -> bool:
        """Whether agent j's plans are an input here: a neighbour's, or any other agent's with collision avoidance."""
        return j in self.inbox or (self.collide and j in self.near_inbox)

    def receive_plan(self, plan: Plan) -> None:
        """Keep the last few plans of each neighbour (plans of non-neighbours are ignored)."""
        j = plan.agent_id
        box = self.inbox.get(j)
        if box is not None:
            box[plan.step] = plan  # _keep, inlined: the plan 3 steps back goes, then any older one
            box.pop(plan.step - 3, None)
            if min(box) < plan.step - 2:
                self._keep(box, plan)
            if self.triggered and (j not in self.basis or plan.step > self.basis[j].step):
                self.basis[j] = plan
                for step, since in sorted(self.notices[j].items()):  # a notice that came before its plan
                    self._notice(j, step, since)
        if self.collide:
            self._keep_near(plan)

    @staticmethod
    def _keep(box: dict[int, Plan], plan: Plan) -> None:
        box[plan.step] = plan
        for old in [s for s in box if s < plan.step - 2]:
            del box[old]

    def receive_unchanged(self, note: Unchanged) -> None:
        """j's notice "unchanged at step k": its last sent plan (step `since`), shifted to k, is its step-k
        plan y_j (kept until that plan is here, if the notice overtook it).  Notices of non-neighbours are ignored."""
        if note.agent_id in self.notices:
            self._notice(note.agent_id, note.step, note.since)

    def _notice(self, j: int, step: int, since: int) -> None:
        pending, basis = self.notices[j], self.basis.get(j)
        if basis is None or basis.step != since:
            pending[step] = since
            for old in [s for s in pending if s < step - 2]:
                del pending[old]
            return
        pending.pop(step, None)
        self._keep(self.inbox[j], basis.shifted(step, step * self.delta))

    def receive(self, msg: Plan | Unchanged) -> None:
        """A neighbour's plan or notice."""
        (self.receive_plan if isinstance(msg, Plan) else self.receive_unchanged)(msg)

    def as_sent(self, msg: Plan | Unchanged) -> Plan:
        """What this agent's message says its plan is: the plan, or for a notice the last sent plan, shifted."""
        return msg if isinstance(msg, Plan) else self.sent.shifted(msg.step, msg.step * self.delta)

    def outgoing(self, plan: Plan, solve: SolveInfo) -> Plan | Unchanged:
        """What to send of a new plan: with exchange = "triggered", a notice if it stays within delta_j of
        y_j, the last sent plan shifted to its step (max_k ||x_bar_new(k) - y_j(k)|| <= delta_j), else the plan."""
        last = self.sent
        if not self.triggered:
            return plan
        if last is not None and last.step < plan.step:
            gap = np.linalg.norm(plan.x_bar - hold_shift(last.x_bar, plan.step - last.step), axis=1).max()
            if gap <= self.trigger:
                return Unchanged(agent_id=self.id, step=plan.step, since=last.step, solve=solve)
        self.sent = plan
        return plan

    def _keep_near(self, plan: Plan) -> None:
        """Collision avoidance: the plans of steps k-E-1 .. k+1 of any other agent (positions and trajectories)."""
        box = self.near_inbox.get(plan.agent_id)
        if box is not None:
            self._near_version += 1
            box[plan.step] = plan
            for old in [s for s in box if s < plan.step - spatial.LAG - 3]:
                del box[old]

    def _higher(self, j: int) -> bool:
        return self.rank[j] < self.rank[self.id]

    def _usable(self, j: int, step: int) -> Plan | None:
        """Algorithm 1: the step-k plan of a higher-priority neighbour, the newest plan before
        step k of a lower-priority one, whatever the order in which they arrived."""
        newest = step if self._higher(j) else step - 1
        box = self.inbox[j]
        p = box.get(newest)  # the newest allowed, when it is here
        if p is not None:
            return p
        steps = [s for s in box if s <= newest]
        return box[max(steps)] if steps else None

    def waiting_for(self, step: int) -> tuple[int, ...]:
        """Neighbours whose plan for this instant is missing: step k of higher-priority ones,
        step k-1 of lower-priority ones (published before the previous command). The first plan after a
        restart waits for the higher-priority ones only: a lower-priority neighbour that restarts at the same
        instant makes no plan of k-1, and would wait for this one's plan of k."""
        out = []
        restart = self.plan is None and self.first_step > 0
        rank, mine, inbox, lost = self.rank, self.rank[self.id], self.inbox, self.lost
        for j in self.neighbours:  # _higher, inlined: asked of every hosted agent at every pass of its host's loop
            if j in lost:
                continue
            higher = rank[j] < mine
            if restart and not higher:
                continue
            need = step if higher else step - 1
            if need >= 0 and need not in inbox[j]:
                out.append(j)
        if self.collide:
            out += [j for j in self._collision_waiting(step) if j not in out]
        return tuple(out)

    def drop(self, j: int) -> None:
        """Agent j left the run: a neighbour's coupling constraint is dropped, nobody waits for its plans, and
        with collision avoidance it is no longer avoided."""
        self.lost.add(j)
        self._near_version += 1
        for s in [s for s in self.inbox.get(j, ())]:
            del self.inbox[j][s]
        self.basis.pop(j, None)
        self.notices.get(j, {}).clear()  # a near-only agent has none (it raised KeyError)
        self.near_inbox.get(j, {}).clear()

    def rejoin(self, j: int) -> bool:
        """Agent j, dropped, is back (its plan came): coupled again from that plan on; False if it was not
        dropped."""
        if j not in self.lost:
            return False
        self.lost.discard(j)
        self._near_version += 1
        return True

    # ------------------------------------------------------------ the loop
    def on_tick(self, tick: int, x: np.ndarray) -> Output:
        """The in-process loop's call: the plan of this instant if it is due, then the feedback."""
        step, sub = divmod(tick, self.rate)
        solve = None
        if sub == 0 and step not in self.plans:
            _, solve = self.make_plan(step, x)
        out = self.feedback(tick, x)
        if solve is not None:
            out.plan, out.solve = self.plans[step][0], solve
        return out

    @property
    def next_step(self) -> int:
        """The next instant to plan for."""
        return self.first_step if self.plan is None else self.plan.step + 1

    def restart_at(self, step: int) -> None:
        """Join a running run: the first plan is of instant `step`, from the measurement then
        (Algorithm 2's step 0 for this agent alone)."""
        self.plan, self._sol, self.plans = None, None, {}  # after an outage: start over from the measurement
        self.sent = None  # and its first plan goes out in full
        self.first_step = step
        self.epoch += 1

    def has_plan(self, step: int) -> bool:
        return step in self.plans

    def feedback(self, tick: int, x: np.ndarray) -> Output:
        """u = u_bar - k (x - x_bar) at a feedback tick, from the plan of its instant (eq. 15)."""
        u, _, _ = self.feedback_values(tick, np.asarray(x, dtype=float).tolist())
        step, sub = divmod(tick, self.rate)
        plan, x_ticks = self.plans[step]
        return Output(tick, np.array(u), x_ticks[sub], plan.u_bar[0])  # x_bar, u_bar: read-only views

    def feedback_values(self, tick: int, x: list[float]) -> tuple[list[float], list[float], list[float]]:
        """`feedback` as Python floats (u, x_bar, u_bar): the same IEEE operations in the same order as NumPy's
        elementwise ones, so the same bits, without a NumPy call (the agent process's feedback path)."""
        step, sub = divmod(tick, self.rate)
        entry = self.plans[step]
        cached = self._floats.get(step)
        if cached is None or cached[0] is not entry:  # a plan's x_bar rows and u_bar[0], once per plan
            cached = self._floats[step] = (entry, entry[1].tolist(), entry[0].u_bar[0].tolist())
            self._floats.pop(step - 2, None)
        x_bar, u_bar, k = cached[1][sub], cached[2], self.k
        return [ub - k * (xi - xb) for ub, xi, xb in zip(u_bar, x, x_bar)], x_bar, u_bar  # kappa_i = -k_i (e - e_bar)

    def plan_address(self, tick: int) -> int:
        """The address of the plan of `tick`'s instant as agents/tick.c reads it: its x_bar rows at the period's
        feedback ticks (rate x n), then u_bar[0] (m); contiguous float64, kept with the plan. 0 for a plan of
        other shapes."""
        step = tick // self.rate
        entry = self.plans[step]
        packed = self._packed.get(step)
        if packed is None or packed[0] is not entry:
            if entry[1].shape != (self.rate, self.n) or entry[0].u_bar.shape[1:] != (self.m,):
                return 0  # not what tick.c reads: the Python path answers
            a = np.ascontiguousarray(np.concatenate([entry[1].ravel(), entry[0].u_bar[0]]), dtype=np.float64)
            packed = self._packed[step] = (entry, a, a.ctypes.data)
            self._packed.pop(step - 2, None)
        return packed[2]

    def make_plan(self, step: int, x0: np.ndarray | None = None) -> tuple[Plan, SolveInfo]:
        """Solve the DFHOCP of instant `step` here (x0: the measurement, used at the first step only)."""
        job = self.prepare(step, x0)
        return self.complete(job, self.ocp._solve())  # = solve_job(job): in the OCP's buffer, with the OCP's limits

    def prepare(self, step: int, x0: np.ndarray | None = None) -> PlanJob:
        """The solve of instant `step` as a job (x0: the measurement, used at the first step only), written
        into the OCP's preallocated job buffer: valid until the next prepare (one job at a time)."""
        if step != self.next_step:
            raise ValueError(f"agent {self.id}: asked to plan step {step}, the next is {self.next_step}")
        jb, n, sw = self.ocp.jb, self.n, self.n + self.m
        if self._sol is None:
            if x0 is None:
                raise ValueError(f"agent {self.id}: the first plan needs the measured x(0)")
            jb.x_init[:] = x0  # Algorithm 2, step 0: e(0) = e_bar(0)
            jb.w0[:] = self.ocp.cold_start(np.array(x0, dtype=float), COLD_START)
            jb.lam_x[:] = 0.0
            jb.lam_g[:] = 0.0
            lam = (None, None)
        else:
            # w0: Appendix B's candidate, packed (= pack(*_candidate())): the tail of the last w, then u_loc and
            # x_N+; the shifted multipliers (shift_duals) and x_init: one gather from the last result
            sol, ocp = self._sol, self.ocp
            if sol.flat is not None:  # one take through the OCP's warm-start index (NominalOCP.__init__)
                sol.flat.take(ocp._warm_idx, out=ocp._warm_out)
            else:
                jb.w0[:-sw] = sol.w[sw:]
                ocp.shift_duals(sol.lam_x, sol.lam_g, out=(jb.lam_x, jb.lam_g))
                jb.x_init[:] = jb.w0[:n]  # nominal successor, never reset to the measurement (Algorithm 2, step 3)
            xN = sol.w[-n:]
            np.subtract(self.u_ss, self._K_dot(xN - self.x_des), out=self._w0_u)  # u_loc, as _terminal_step
            fo = sol.follow  # x_N+: evaluated by the compiled solve (ocp.follower 1)
            if fo is not None and fo[1] is not None:
                self._w0_x_col[:] = fo[1]
            else:
                into = getattr(self._loc_step, "into", None)  # a compiled function writes it itself
                if into is None:
                    self._w0_x[:] = _dense(self._loc_step, xN).ravel()
                else:
                    into(self._w0_x, xN)
            lam = (jb.lam_x, jb.lam_g)
        active, late = jb.active, 0
        if self.neighbours:
            _, active, late = self._neighbour_trajectories(step, jb.Y, jb.active)
        collide = None
        if self.collide:
            jb.C[:], jb.lower[:] = self._collision_trajectories(step)
            collide = (jb.C, jb.lower)
        # jb.limits: the OCP's (NominalOCP.set_limits)
        return PlanJob(self.id, step, self.epoch, jb.x_init, jb.Y, active, jb.w0, *lam, jb.limits, late, collide,
                       jb.flat)

    def complete(self, job: PlanJob, sol: Solution) -> tuple[Plan, SolveInfo] | None:
        """Adopt the solution of `job` as the plan of its step; None if the job is stale (its step was
        replaced by the candidate meanwhile, or the controller restarted)."""
        if job.epoch != self.epoch or job.step != self.next_step:
            return None
        self.late_plans += job.late
        fallback = False
        if not sol.accepted:
            if self._sol is None:
                # named at the rollout, which meets (19b) and U_bar by construction, rather than at a
                # failed solver's last iterate (whose worst row is often an arbitrary dynamics defect)
                at_guess = COLD_START == "rollout"
                collide = {"collide": job.collide} if job.collide is not None else {}
                worst = self.ocp.violations(job.w0 if at_guess else sol.w, job.Y, job.active, job.x_init, **collide)
                what = worst[0][1] if worst else f"solver status {sol.status}"
                if worst and at_guess:
                    what += " (along the terminal controller's rollout from x0)"
                for c, j in enumerate(self.neighbours):
                    what = what.replace(f"neighbour #{c}", f"agent {j}")
                tried = "; ".join(f"{a.solver}: {a.status}" for a in sol.attempts)
                raise InfeasibleStart(f"agent {self.id}: the t=0 problem is infeasible ({tried}); "
                                      f"most violated: {what}")
            sol = self._candidate_solution(sol.status, sol.iterations, sol.solve_time_s, sol.violation, sol.attempts)
            fallback = True
        return self._adopt(job.step, sol, fallback, job.late, sol.status)

    def candidate(self, step: int) -> tuple[Plan, SolveInfo]:
        """Appendix B's candidate as the plan of `step`: for a plan not ready in time."""
        if step != self.next_step or self._sol is None:
            raise ValueError(f"agent {self.id}: no candidate for step {step}")
        sol = self._candidate_solution("not ready in time")
        return self._adopt(step, sol, fallback=True, late=0, status="candidate: not ready in time")

    def _candidate_solution(self, status: str, iterations: int = 0, solve_time_s: float = 0.0,
                            violation: float = 0.0, attempts: tuple = ()) -> Solution:
        """Appendix B's candidate as a Solution, with the shifted duals of the last one as its warm start."""
        xc, uc = self._candidate()
        xc.setflags(write=False)
        uc.setflags(write=False)
        return Solution(NominalOCP.pack(xc, uc), *self.ocp.shift_duals(self._sol.lam_x, self._sol.lam_g), xc, uc,
                        status, iterations, solve_time_s, violation, False, "candidate", attempts)

    def _neighbour_trajectories(self, step: int, Y: np.ndarray | None = None, active: np.ndarray | None = None
                                ) -> tuple[np.ndarray, np.ndarray, int]:
        """Step-k plans of higher-priority neighbours, shifted step-(k-1) plans of lower ones (into Y), and
        which of them constrain the solve (into active: 1.0 or 0.0)."""
        N, n = self.N, self.n
        Y = np.empty((len(self.neighbours), N + 1, n)) if Y is None else Y
        active = np.empty(len(self.neighbours)) if active is None else active
        late = 0
        usable, shifts, xs = [], [], []
        gather = Y is self.ocp.jb.Y and active is self.ocp.jb.active  # every neighbour's plan of N + 1 points: one gather
        rank, mine, inbox, lost = self.rank, self.rank[self.id], self.inbox, self.lost
        for j in self.neighbours:  # _usable and _higher, inlined
            if j in lost:
                usable.append(None)
                gather = False
                continue
            higher = rank[j] < mine
            p = inbox[j].get(step if higher else step - 1)  # the newest allowed, when it is here
            if p is None:
                p = self._usable(j, step)
            if higher and (p is None or p.step < step):
                late += 1
            usable.append(p)
            if gather:
                if p is None or len(p.x_bar) != N + 1:
                    gather = False
                else:
                    shifts.append(min(step - p.step, N))
                    xs.append(p.x_bar)
        if gather and usable:
            # the common case: every neighbour's plan, shifted, and active = 1.0 in one gather into the job buffer
            shifts = tuple(shifts)
            idx = self._hold_all.get(shifts)
            if idx is None:
                idx = self._hold_all[shifts] = np.concatenate(
                    [np.full(len(shifts), self._Y_src.size)] + [self._hold[s] + c * (N + 1) * n
                                                                for c, s in enumerate(shifts)])
            np.concatenate(xs, out=self._Y_src)
            self._Y_src_flat.take(idx, out=self.ocp.jb.active_Y)
            return Y, active, late
        for c, (j, p) in enumerate(zip(self.neighbours, usable)):
            active[c] = 0.0
            if j in self.lost:
                Y[c] = 0.0
                continue
            if p is None:
                Y[c] = self.x_des
                continue
            x, s = p.x_bar, step - p.step  # shift by s, holding the last point (hold_shift)
            if len(x) == N + 1 and Y is self.ocp.jb.Y:  # one gather into the job buffer
                x.take(self._hold[min(s, N)], out=self._Y_rows[c])
            else:
                Y[c] = hold_shift(x, s)[:N + 1]
            active[c] = 1.0
        return Y, active, late

    def _candidate(self) -> tuple[np.ndarray, np.ndarray]:
        """Appendix B: tail of the previous plan followed by u_loc on the terminal set."""
        x, u = self._sol.x_bar, self._sol.u_bar
        u_loc, xn = self._terminal_step(x[-1])
        return np.vstack([x[1:], xn]), np.vstack([u[1:], u_loc])

    def _terminal_step(self, xN: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """u_loc = u_ss - K (x_N - x_des) on the terminal set, and the state it leads to."""
        return self.u_ss - self.d.terminal.K @ (xN - self.x_des), _dense(self._loc_step, xN).ravel()

    def _adopt(self, step: int, sol: Solution, fallback: bool, late: int, status: str) -> tuple[Plan, SolveInfo]:
        self.fallbacks += int(fallback)
        self._sol = sol
        fo = sol.follow  # x_bar at the feedback ticks, from x_bar_0, u_bar_0 (w[:n + m])
        if fo is not None and fo[0] is not None:  # evaluated by the compiled solve (ocp.follower 0), as packed does
            x_ticks = fo[0]  # a read-only view of the solve's results
        else:
            f = self._interval
            packed = getattr(f, "packed", None)
            x_ticks = packed(sol.w[:self.n + self.m]) if packed is not None else _dense(f, sol.x_bar[0], sol.u_bar[0])
            x_ticks.setflags(write=False)  # its rows are the Outputs' x_bar
        # sol.x_bar, sol.u_bar: shared with the plan, read-only as a Plan's arrays are (every Solution's are)
        # Plan.trusted(agent_id, step, t, z_tilde, x_bar, u_bar, run_id=0, solve=None), positionally
        self.plan = _PLAN(self.id, step, step * self.delta, self.z_tilde, sol.x_bar, sol.u_bar, 0, None)
        plans = self.plans
        plans[step] = (self.plan, x_ticks)
        plans.pop(step - 2, None)
        if len(plans) > 2:
            for old in [s for s in plans if s < step - 1]:
                del plans[old]
        if self.collide:  # p_i^k and p_i^{k+1}, kept for the watch decisions E steps on
            pos = list(self._pos[self.id])
            self.own_positions.update({step: sol.x_bar[0, pos], step + 1: sol.x_bar[1, pos]})
            self._near_version += 1
            for old in [s for s in self.own_positions if s < step - spatial.LAG - 1]:
                del self.own_positions[old]
        # SolveInfo.trusted(step, status, iterations, solve_time_s, fallback, late_plans, rejected=0, solver,
        # attempt_times_s), positionally
        att = sol.attempts
        info = _SOLVE_INFO(step, status, sol.iterations, sol.solve_time_s, fallback, late, 0, sol.solver,
                           (att[0].time_s,) if len(att) == 1 else tuple([a.time_s for a in att]))
        return self.plan, info


class Feedback:
    """Eq. (15) for several controllers at once: u = u_bar - k (x - x_bar) of every agent of a tick as three
    array operations on stacked arrays, the same elementwise arithmetic as `AgentController.feedback`, so the
    same bits.  `load(step)` stacks each controller's plan of that instant (x_bar at its feedback ticks, u_bar_0);
    `__call__(tick, X)` (X: the controllers' states stacked in their order) returns (u, x_bar, u_bar) stacked,
    read-only views valid until the next call."""

    def __init__(self, controllers: list[AgentController]):
        self.ctrls = controllers
        self.rate = controllers[0].rate
        if any(c.m != c.n for c in controllers):
            raise ValueError("eq. (15) needs m = n for every agent")
        n = [c.n for c in controllers]
        self.slices = [slice(o, o + k) for o, k in zip(np.cumsum([0] + n[:-1]).tolist(), n)]  # m = n (eq. 15)
        self.k = np.concatenate([np.full(c.n, float(c.k)) for c in controllers])
        self.x_ticks = np.empty((self.rate, sum(n)))  # row `sub`: every agent's x_bar at that feedback tick
        self.u_bar = np.empty(sum(n))
        self.u = np.empty(sum(n))
        self._d = np.empty(sum(n))
        self.step = None

    def load(self, step: int) -> None:
        """Stack each controller's plan of instant `step` (every one must have it)."""
        xt, ub = self.x_ticks, self.u_bar
        for c, s in zip(self.ctrls, self.slices):
            plan, x_ticks = c.plans[step]
            xt[:, s] = x_ticks
            ub[s] = plan.u_bar[0]
        self.step = step

    def __call__(self, tick: int, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        step, sub = divmod(tick, self.rate)
        if step != self.step:
            self.load(step)
        x_bar = self.x_ticks[sub]
        np.subtract(X, x_bar, out=self._d)  # x - x_bar
        np.multiply(self.k, self._d, out=self._d)  # k (x - x_bar)
        np.subtract(self.u_bar, self._d, out=self.u)  # kappa_i = -k_i (e - e_bar)
        return self.u, x_bar, self.u_bar
