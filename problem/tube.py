"""Certified tube design (Section 4.2, Lemma 2) and terminal ingredients (Section 4.3).

The paper assumes its constants; here they are computed over D x U and compared
with the declared ones, and the design says plainly when the guarantee of
Lemma 2 / Theorem 1 does not hold.  Sups and infs are found by sampling plus a
local pattern search from the best samples: they are attained values, i.e.
lower bounds of the true sup (upper bounds of the inf), not interval proofs.
"""
from __future__ import annotations

import io
import math
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from tubempc.problem import models, spatial
from tubempc.problem.dynamics import agent_dynamics
from tubempc.problem.graph import chain_length, colouring, coupling_limit, priority_rank
from tubempc.problem.scenario import AgentSpec, Scenario

N_SAMPLES = 4096
N_STARTS = 6


@dataclass
class Terminal:
    P: np.ndarray
    K: np.ndarray  # u_loc = u_ss - K e
    eta: float
    kappa: float
    limited_by: str
    decrease_verified: bool


@dataclass
class AgentDesign:
    id: int
    w_bound: dict
    lipschitz: dict
    j_lower: dict
    used: dict  # the constants the design uses: w, L, J
    k: float  # eq. (16)
    z_tilde: float  # eq. (17)
    error_box: np.ndarray
    error_box_tightened: np.ndarray
    input_box: np.ndarray
    input_box_tightened: np.ndarray
    u_ss: np.ndarray
    terminal: Terminal
    neighbours: tuple[int, ...]
    with_computed: dict
    certified: bool = False
    warnings: list[str] = field(default_factory=list)
    attained: dict = field(default_factory=dict)
    speed: float | None = None  # v_i = sup ||f_pos(x, u)|| over D x U (collision avoidance only)
    rho: float = 1.0  # the rho and k_under of eqs. (16)-(17) used (chosen by the design when "auto")
    k_under: float = 1.0
    sampled: dict = field(default_factory=dict)  # the zero-order-hold feedback's tube (docs/tube.md)
    margins: dict = field(default_factory=dict)  # normalised input / state / coupling margins of the tube
    auto: dict | None = None  # rho / k_under = "auto": what was chosen, the margins before and after, what binds

    @property
    def z_sampled(self) -> float:
        """z_s: the certified radius of the tube of the sampled feedback (docs/tube.md, (S4))."""
        return self.sampled.get("z_tilde", math.nan)

    def to_json(self) -> dict:
        return {
            "id": self.id, "w_bound": self.w_bound, "lipschitz": self.lipschitz, "j_lower": self.j_lower,
            "used": self.used, "k": self.k, "z_tilde": self.z_tilde,
            "error_box": self.error_box.tolist(), "error_box_tightened": self.error_box_tightened.tolist(),
            "input_box": self.input_box.tolist(), "input_box_tightened": self.input_box_tightened.tolist(),
            "u_ss": self.u_ss.tolist(),
            "terminal": {"P": self.terminal.P.tolist(), "K": self.terminal.K.tolist(), "eta": self.terminal.eta,
                         "kappa": self.terminal.kappa, "limited_by": self.terminal.limited_by,
                         "decrease_verified": self.terminal.decrease_verified},
            "neighbours": list(self.neighbours), "with_computed": self.with_computed,
            "certified": self.certified, "warnings": self.warnings, "attained": self.attained,
            **({} if self.speed is None else {"speed": self.speed}),
            "rho": self.rho, "k_under": self.k_under, "sampled": self.sampled, "margins": self.margins,
            **({} if self.auto is None else {"auto": self.auto}),
        }


@dataclass
class Design:
    """The tube design of a scenario (Section 4): per agent `agents[i]` (z_tilde, the tightened boxes, the terminal
    set), the coupling limits of eq. (19), and `certified` when every check of the paper holds."""

    scenario: Scenario
    agents: dict[int, AgentDesign]
    coupling: list[dict]
    warnings: list[str]
    trigger_max: dict[int, float] = field(default_factory=dict)  # the largest admissible delta_j (see _design)

    @property
    def certified(self) -> bool:
        return all(a.certified for a in self.agents.values()) and not self.warnings

    def __repr__(self) -> str:
        return self.text()

    def text(self) -> str:
        """The readable table of `tubempc design`, with its plain-words verdict."""
        out = io.StringIO()
        _write_design(self, out)
        return out.getvalue()

    def to_json(self) -> dict:
        """The design as JSON data (`tubempc design --json`)."""
        return {"scenario": self.scenario.name, "constants": self.scenario.constants,
                "certified": self.certified, "agents": [a.to_json() for a in self.agents.values()],
                "coupling": self.coupling, "warnings": self.warnings,
                "exchange": self.scenario.exchange, "trigger_max": {str(j): v for j, v in self.trigger_max.items()}}


class DesignError(ValueError):
    pass


# ------------------------------------------------------------------ numerics

def _samples(lo: np.ndarray, hi: np.ndarray, seed: int) -> np.ndarray:
    """The corners and midpoints of the box [lo, hi], then N_SAMPLES uniform points."""
    rng = np.random.default_rng(seed)
    dim = lo.size
    corners = np.array(np.meshgrid(*[[0.0, 0.5, 1.0]] * dim, indexing="ij")).reshape(dim, -1).T
    return lo + np.vstack([corners, rng.random((N_SAMPLES, dim))]) * (hi - lo)


def _extremum(fn, lo: np.ndarray, hi: np.ndarray, sense: float, seed: int,
              sampled: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[float, np.ndarray]:
    """sup (sense=+1) or inf (sense=-1) of fn over the box [lo, hi]: samples + pattern search
    (`sampled`: the samples and fn's values there, when the caller has them)."""
    dim = lo.size
    pts, vals = sampled if sampled is not None else (_samples(lo, hi, seed), None)
    vals = sense * (fn(pts) if vals is None else vals)
    best_v, best_p = -np.inf, pts[0]
    moves = np.vstack([np.eye(dim), -np.eye(dim)])  # +-1 along each coordinate
    for idx in np.argsort(-vals)[:N_STARTS]:
        p, v = pts[idx].copy(), vals[idx]
        step = 0.05 * (hi - lo)
        while step.max() > 1e-10 * max(1.0, (hi - lo).max()):
            trial = np.clip(p + moves * step, lo, hi)
            tv = sense * fn(trial)
            k = int(np.argmax(tv))
            if tv[k] > v:
                p, v = trial[k], tv[k]
            else:
                step = step / 2
        if v > best_v:
            best_v, best_p = v, p
    return float(sense * best_v), best_p


def _jacobians(f: ca.Function, n: int, m: int):
    x, u = ca.SX.sym("x", n), ca.SX.sym("u", m)
    y = f(x, u)
    return ca.Function("jx", [x, u], [ca.jacobian(y, x)]), ca.Function("ju", [x, u], [ca.jacobian(y, u)])


class NonFinite(ArithmeticError):
    """A model's value or Jacobian is NaN or infinite at a point of D x U."""


def _batched(jac: ca.Function, n: int, m: int, reduce, label: str):
    """Evaluate reduce(J) for a batch of stacked (x, u) rows; a non-finite J raises NonFinite naming the point."""
    maps: dict[int, ca.Function] = {}

    def fn(pts: np.ndarray) -> np.ndarray:
        mapped = maps.get(pts.shape[0]) or maps.setdefault(pts.shape[0], jac.map(pts.shape[0]))
        J = np.asarray(mapped(pts[:, :n].T, pts[:, n:].T))  # (rows, cols * batch)
        cols = J.shape[1] // pts.shape[0]
        Js = J.reshape(J.shape[0], pts.shape[0], cols).transpose(1, 0, 2)
        bad = ~np.isfinite(Js).all(axis=(1, 2))
        if bad.any():
            p = pts[int(np.argmax(bad))]
            raise NonFinite(f"{label} is not finite at x = {_short(p[:n])}, u = {_short(p[n:])} in D x U")
        return reduce(Js)
    return fn


def _short(v) -> list:
    return [float(f"{float(c):.4g}") for c in v]


def care_residual(A, B, Q, R, P) -> float:
    """Relative residual of the CARE A'P + PA - P B R^-1 B' P + Q = 0."""
    G = B @ np.linalg.solve(R, B.T)
    r = A.T @ P + P @ A - P @ G @ P + Q
    return float(np.linalg.norm(r) / (2 * np.linalg.norm(A.T @ P) + np.linalg.norm(P @ G @ P) + np.linalg.norm(Q)))


def _care_eig(A, B, Q, R) -> np.ndarray:
    """Stabilising CARE solution from the stable eigenvectors of the Hamiltonian."""
    n = A.shape[0]
    Ri = np.linalg.inv(R)
    H = np.block([[A, -B @ Ri @ B.T], [-Q, -A.T]])
    lam, V = np.linalg.eig(H)
    Vs = V[:, lam.real < 0]
    if Vs.shape[1] != n:
        raise DesignError("the linearisation at (x_des, u_ss) is not stabilisable (Assumption 2 fails)")
    P = np.real(Vs[n:] @ np.linalg.inv(Vs[:n]))
    return 0.5 * (P + P.T)


def _care(A, B, Q, R, refine: int = 3) -> np.ndarray:
    """Stabilising CARE solution: Hamiltonian eigenvectors, then up to `refine` Newton-Kleinman steps,
    each kept only if it lowers the residual and the closed loop stays stable (bench/care_residuals.py)."""
    P = _care_eig(A, B, Q, R)
    res = care_residual(A, B, Q, R, P)
    for _ in range(refine):
        K = np.linalg.solve(R, B.T @ P)
        Pn = _lyap(A - B @ K, Q + K.T @ R @ K)
        if not np.isfinite(Pn).all():
            break
        rn = care_residual(A, B, Q, R, Pn)
        if not (rn < res and np.linalg.eigvals(A - B @ np.linalg.solve(R, B.T @ Pn)).real.max() < 0):
            break
        P, res = Pn, rn
    return P


def _lyap(Ac, W) -> np.ndarray:
    """P with Ac'P + P Ac = -W."""
    n = Ac.shape[0]
    M = np.kron(np.eye(n), Ac.T) + np.kron(Ac.T, np.eye(n))
    P = np.linalg.solve(M, -W.reshape(-1, order="F")).reshape(n, n, order="F")
    return 0.5 * (P + P.T)


def steady_input(f: ca.Function, x_des: np.ndarray, U: np.ndarray) -> np.ndarray | None:
    """u_ss with f(x_des, u_ss) = 0, by damped Newton from the centre of U."""
    m = U.shape[0]
    u = ca.SX.sym("u", m)
    r = f(ca.DM(x_des), u)
    if r.shape[0] != m:
        return None
    F = ca.Function("r", [u], [r, ca.jacobian(r, u)])
    best = None
    for start in (U.mean(axis=1), np.zeros(m), U[:, 0] * 0.5, U[:, 1] * 0.5):
        uk = start.astype(float).copy()
        for _ in range(100):
            rv, Jv = (np.asarray(v, dtype=float) for v in F(uk))
            rv = rv.ravel()
            if np.linalg.norm(rv) < 1e-13:
                break
            try:
                d = np.linalg.solve(Jv, -rv)
            except np.linalg.LinAlgError:
                break
            t = 1.0
            while t > 1e-6 and np.linalg.norm(np.asarray(F(uk + t * d)[0]).ravel()) >= np.linalg.norm(rv):
                t /= 2
            uk = uk + t * d
        if np.linalg.norm(np.asarray(F(uk)[0]).ravel()) < 1e-10:
            if best is None or np.linalg.norm(uk - U.mean(axis=1)) < np.linalg.norm(best - U.mean(axis=1)):
                best = uk
    return best


def terminal_ingredients(f: ca.Function, a: AgentSpec, u_ss: np.ndarray, E_bar: np.ndarray,
                         U_bar: np.ndarray, cost: str) -> tuple[Terminal, list[str]]:
    """Chen & Allgower [frank_1998_quasi_infinite]: P, u_loc = u_ss - K e, and the largest eta."""
    warnings: list[str] = []
    n, m = a.n, a.m
    x, u = ca.SX.sym("x", n), ca.SX.sym("u", m)
    y = f(x, u)
    A = np.asarray(ca.Function("A", [x, u], [ca.jacobian(y, x)])(a.x_des, u_ss))
    B = np.asarray(ca.Function("B", [x, u], [ca.jacobian(y, u)])(a.x_des, u_ss))
    if not (np.isfinite(A).all() and np.isfinite(B).all()):
        raise NonFinite(f"the linearisation at x_des = {_short(a.x_des)}, u_ss = {_short(u_ss)} is not finite")
    Pc = _care(A, B, a.Q, a.R)
    K = np.linalg.solve(a.R, B.T @ Pc)
    Ak = A - B @ K
    margin = -float(np.linalg.eigvals(Ak).real.max())
    kappa = 0.5 * margin
    P = a.P if a.P is not None else _lyap(Ak + kappa * np.eye(n), a.Q + K.T @ a.R @ K)
    Pi = np.linalg.inv(P)
    # admissibility: u_loc in U_bar and {V <= eta} inside E_bar (support functions of the ellipsoid)
    c = np.einsum("ij,jk,ik->i", K, Pi, K)
    room_u = np.minimum(U_bar[:, 1] - u_ss, u_ss - U_bar[:, 0])
    room_e = np.minimum(E_bar[:, 1], -E_bar[:, 0])
    if room_u.min() <= 0:
        return Terminal(P, K, 0.0, kappa, "u_ss outside U_bar", False), warnings
    if room_e.min() <= 0:
        return Terminal(P, K, 0.0, kappa, "x_des outside the tightened workspace", False), warnings
    eta_u = float(np.min(room_u ** 2 / np.maximum(c, 1e-300)))
    eta_e = float(np.min(room_e ** 2 / np.diag(Pi)))
    eta_max, limited = (eta_u, "input box") if eta_u <= eta_e else (eta_e, "error box")
    # decrease: dV/de f(e, u_loc) + F(e, u_loc) <= 0 on samples of {V <= eta}
    e = ca.SX.sym("e", n)
    ul = ca.DM(u_ss) - ca.DM(K) @ e
    du = ul - (ca.DM(u_ss) if cost == "tracking" else 0)
    F = ca.bilin(ca.DM(a.Q), e, e) + ca.bilin(ca.DM(a.R), du, du)
    phi = ca.Function("phi", [e], [2 * ca.mtimes([e.T, ca.DM(P), f(ca.DM(a.x_des) + e, ul)]) + F])
    rng = np.random.default_rng(a.id)
    dirs = rng.standard_normal((512, n)) if n != 2 else np.array(
        [[math.cos(t), math.sin(t)] for t in np.linspace(0, 2 * math.pi, 512, endpoint=False)])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    L = np.linalg.cholesky(Pi)
    shape = (dirs @ L.T)  # points with V = 1
    radii = np.array([1.0, 0.9, 0.75, 0.5, 0.3, 0.15, 0.05])
    unit = np.vstack([r * shape for r in radii])
    phimap = phi.map(unit.shape[0])

    def ok(eta: float) -> bool:
        vals = np.asarray(phimap((math.sqrt(eta) * unit).T)).ravel()
        return bool(np.all(vals <= 0))

    if ok(eta_max):
        return Terminal(P, K, eta_max, kappa, limited, True), warnings
    lo, hi = 0.0, eta_max
    for _ in range(60):
        mid = 0.5 * (lo + hi) if lo > 0 else hi / 4
        if ok(mid):
            lo = mid
        else:
            hi = mid
        if lo > 0 and hi - lo < 1e-4 * hi:
            break
        if lo == 0 and hi < 1e-12 * eta_max:
            break
    if lo == 0:
        if cost == "paper":
            warnings.append(f"cost = 'paper': F(0, u_ss) = u_ss'R u_ss = {float(u_ss @ a.R @ u_ss):.4g} > 0, so no "
                            "terminal set satisfies the decrease condition of Section 4.3; eta is set by "
                            "admissibility alone and the stability argument of Theorem 1 does not apply")
            return Terminal(P, K, eta_max, kappa, limited, False), warnings
        warnings.append("no level set of V satisfies the terminal decrease condition of Section 4.3")
        return Terminal(P, K, 0.0, kappa, "decrease condition", False), warnings
    return Terminal(P, K, lo, kappa, "decrease condition", True), warnings


# ------------------------------------------------------------------ design

def _tube(L: float, J: float, w: float, rho: float, k_under: float) -> tuple[float, float]:
    k = k_under + (L + 1.0 / (4.0 * rho)) / J  # eq. (16)
    z = math.sqrt(rho) * w / math.sqrt(k_under * J)  # eq. (17)
    return k, z


# ------------------------------------------------------------------ the sampled feedback (docs/tube.md)

def _growth(L: float, h: float) -> float:
    """(e^{L h} - 1) / L, which is h at L = 0."""
    return math.expm1(L * h) / L if L > 0 else h


def sampled_tube(L: float, w: float, beta: float, h: float) -> tuple[float, float]:
    """(gamma, z_s) of the zero-order-hold feedback held over h (docs/tube.md, (S3)-(S4)):
    gamma = beta + e^{Lh} - 1 contracts ||z|| from tick to tick, z_s = c / (1 - gamma) with
    c = w (e^{Lh} - 1) / L bounds ||z|| at and between the ticks; z_s is inf when gamma >= 1."""
    gamma = beta + math.expm1(L * h)
    if not gamma < 1:
        return gamma, math.inf
    return gamma, w * _growth(L, h) / (1 - gamma)


class _Beta:
    """beta(k) = sup over D x U of ||I - h k df/du||_2 (docs/tube.md, (S2)): on a pruned set of samples for
    the searches (`fast`), by samples plus pattern search for the certificate (`sup`)."""

    def __init__(self, ju: ca.Function, n: int, m: int, lo: np.ndarray, hi: np.ndarray, h: float, j_lower: float,
                 seed: int):
        self.h, self.n, self.m, self.lo, self.hi, self.seed = h, n, m, lo, hi, seed
        self.pts = _samples(lo, hi, seed)
        self.Js_all = Js = _batched(ju, n, m, lambda J: J, "df/du")(self.pts)
        self.k_top = 2.0 / (h * j_lower)  # beta >= h k J_lower - 1 > 1 beyond (docs/tube.md)
        keep = set()
        for s in np.linspace(0.0, 2.0 / j_lower, 13)[1:]:  # the samples that attain the sup somewhere
            keep.update(np.argpartition(-self._norms(Js, s), 8)[:8].tolist())
        self.Js = Js[sorted(keep)]
        self._s = 0.0
        self._fn = _batched(ju, n, m, lambda J: self._norms(J, self._s), "df/du")

    def _norms(self, Js: np.ndarray, s: float) -> np.ndarray:
        M = np.eye(self.n)[None] - s * Js  # ||M||_2 = sqrt(lambda_max(M'M))
        return np.sqrt(np.maximum(np.linalg.eigvalsh(np.einsum("bki,bkj->bij", M, M))[:, -1], 0.0))

    def fast(self, k: float) -> float:
        return float(self._norms(self.Js, self.h * k).max())

    def sup(self, k: float) -> tuple[float, np.ndarray]:
        self._s = self.h * k
        v, p = _extremum(self._fn, self.lo, self.hi, +1, self.seed,
                         (self.pts, self._norms(self.Js_all, self._s)))
        return max(v, self.fast(k)), p

    def fast_many(self, ks: np.ndarray) -> np.ndarray:
        """fast(k) for an array of gains at once."""
        M = np.eye(self.n)[None, None] - (self.h * np.asarray(ks, dtype=float))[:, None, None, None] * self.Js[None]
        lam = np.linalg.eigvalsh(np.einsum("abki,abkj->abij", M, M))[..., -1]
        return np.sqrt(np.maximum(lam, 0.0)).max(axis=1)

    def contracting(self, L: float) -> tuple[float, float] | None:
        """The gains k_lo < k < k_hi for which the sampled loop contracts (gamma < 1; gamma is convex in k, so
        they form an interval), on the pruned samples; None if none does."""
        a = math.expm1(L * self.h)
        ks = np.linspace(0.0, self.k_top, 401)
        inside = np.flatnonzero(self.fast_many(ks) + a < 1)
        if not inside.size:
            return None

        def edge(k_in: float, k_out: float) -> float:  # the last contracting gain from k_in towards k_out
            for _ in range(4):
                grid = np.linspace(k_in, k_out, 65)
                ok = self.fast_many(grid) + a < 1
                last = int(np.argmin(ok)) - 1 if not ok.all() else 64
                k_in, k_out = grid[last], grid[min(last + 1, 64)]
            return float(k_in)
        return edge(ks[inside[0]], ks[inside[0] - 1]), edge(ks[inside[-1]], ks[min(inside[-1] + 1, 400)])


@dataclass
class _Rooms:
    """What the tube may use up, per term (docs/tube.md, 'rho = k_under = auto'): input room of u_ss in U
    (k z), state room of x_des in D (z), half the coupling room d - eps - ||x_i,des - x_j,des|| (z)."""
    u: np.ndarray
    u_half: np.ndarray
    e: np.ndarray
    e_half: np.ndarray
    c: np.ndarray

    def margins(self, k: float, z: float) -> dict:
        """The normalised margins: 1 with no tube, 0 when the tube uses up the room, negative beyond."""
        out = {"input": float(np.min((self.u - k * z) / self.u_half)),
               "state": float(np.min((self.e - z) / self.e_half))}
        if self.c.size:
            out["coupling"] = float(np.min(np.where(self.c > 0, 1 - z / np.where(self.c > 0, self.c, 1), -np.inf)))
        return out

    def tunable(self) -> list[str]:
        """The terms that a choice of the tube can improve (the others are negative whatever it is)."""
        return [name for name, room in (("input", self.u), ("state", self.e), ("coupling", self.c))
                if room.size and np.all(room > 0)]

    def objective(self, k: float, z: float) -> float:
        m = self.margins(k, z)
        names = self.tunable() or list(m)
        return min(m[n] for n in names)


def _rooms(scn: Scenario, a: AgentSpec, nb: tuple[int, ...], u_ss: np.ndarray) -> _Rooms:
    D, U = scn.workspace, a.input_box
    coupling = []
    for j in nb:
        b = scn.agent(j)
        coupling.append(0.5 * (min(a.sensing_range, b.sensing_range) - scn.epsilon
                               - float(np.linalg.norm(a.x_des - b.x_des))))
    return _Rooms(u=np.minimum(U[:, 1] - u_ss, u_ss - U[:, 0]), u_half=0.5 * (U[:, 1] - U[:, 0]),
                  e=np.minimum(D[:, 1] - a.x_des, a.x_des - D[:, 0]), e_half=0.5 * (D[:, 1] - D[:, 0]),
                  c=np.array(coupling))


def _choose(a: AgentSpec, used: dict, Ls: float, beta: _Beta, rooms: _Rooms,
            k_range: tuple[float, float]) -> tuple[float, float, str]:
    """rho and k_under (the "auto" ones) that maximise the smallest normalised margin, subject to the sampled
    loop's certificate z_s(k) <= z_tilde(rho, k_under) (docs/tube.md); returns (rho, k_under, why)."""
    L, J, w, h = used["L"], used["J"], used["w"], beta.h
    k_lo, k_hi = k_range

    def z_s(k: float) -> float:
        return sampled_tube(Ls, w, beta.fast(k), h)[1]

    if a.rho == "auto" and a.k_under == "auto":
        # for a gain k, the smallest z_tilde over (rho, k_under) on eq. (16) is w / (J k - L) <= z_s(k): the best
        # choice at k is z_tilde = z_s(k) (every margin falls with z at fixed k), a one-dimensional search in k
        ks = np.geomspace(k_lo, k_hi, 401)[1:-1]
        zs = [sampled_tube(Ls, w, b, h)[1] for b in beta.fast_many(ks)]
        vals = [rooms.objective(k, z) for k, z in zip(ks, zs)]
        b = int(np.argmax(vals))
        lo, hi = ks[max(b - 1, 0)], ks[min(b + 1, ks.size - 1)]
        for _ in range(60):
            c, d = hi - 0.618 * (hi - lo), lo + 0.618 * (hi - lo)
            lo, hi = (lo, d) if rooms.objective(c, z_s(c)) > rooms.objective(d, z_s(d)) else (c, hi)
        k = 0.5 * (lo + hi)
        zt = sampled_tube(Ls, w, beta.sup(k)[0], h)[1] * (1 + 1e-6)
        if not math.isfinite(zt):
            raise DesignError(f"agent {a.id}: the sampled loop at the chosen k = {k:.4g} does not contract once "
                              f"beta is searched further (h = {h:.4g} s); raise problem.feedback_rate")
        P = (w / (2 * zt)) ** 2  # k_under J (J k - L - J k_under) = P, eq. (17) at z_tilde = zt
        disc = math.sqrt(max((J * k - L) ** 2 - 4 * P, 0.0))
        ku = ((J * k - L) + disc) / (2 * J)  # the larger root; then J (k - k_under) - L = 2P / (J k - L + disc)
        rho = ((J * k - L) + disc) / (8 * P)
        at_edge = k > 0.99 * k_hi
        zmin = ks[int(np.argmin(zs))]
        if not at_edge and abs(k / zmin - 1) < 0.02:
            return rho, ku, f"the smallest sampled tube z_s(k) (near k = {zmin:.4g}; higher gains sample worse)"
    else:
        free = "rho" if a.rho == "auto" else "k_under"
        fixed = a.k_under if free == "rho" else a.rho
        if free == "rho":  # k = k_under + (L + 1/(4 rho)) / J <= k_hi
            top = J * (k_hi - fixed) - L
            if not top > 0:
                raise DesignError(f"agent {a.id}: k_under = {fixed:.4g} leaves no rho for which the sampled "
                                  f"loop contracts (k < {k_hi:.4g}); lower agent[id={a.id}].k_under")
            grid = np.geomspace(1.0 / (4.0 * top), 1e6 / top, 501)[1:]
            pair = lambda v: (v, fixed)  # noqa: E731
        else:
            top = k_hi - (L + 1.0 / (4.0 * fixed)) / J
            if not top > 0:
                raise DesignError(f"agent {a.id}: rho = {fixed:.4g} leaves no k_under for which the sampled "
                                  f"loop contracts (k < {k_hi:.4g}); raise agent[id={a.id}].rho")
            grid = np.geomspace(top * 1e-6, top, 501)[:-1]
            pair = lambda v: (fixed, v)  # noqa: E731
        best, choice = -math.inf, None
        for v in grid:
            rho, ku = pair(v)
            k, z = _tube(L, J, w, rho, ku)
            if not (k_lo < k < k_hi and z_s(k) <= z):
                continue
            o = rooms.objective(k, z)
            if o > best:
                best, choice = o, (rho, ku, k)
        if choice is None:
            raise DesignError(f"agent {a.id}: no {free} makes the sampled tube z_s fit inside z_tilde of eq. (17) "
                              f"with {'k_under' if free == 'rho' else 'rho'} = {fixed:.4g}; set both to \"auto\"")
        rho, ku, k = choice
        at_edge = k > 0.99 * k_hi
    return rho, ku, ("the sampled-feedback limit k < %.4g" % k_hi) if at_edge else ""


def design_agent(scn: Scenario, a: AgentSpec, nb: tuple[int, ...]) -> AgentDesign:
    """One agent's design; numerics that break (NaN, inf, a singular matrix) are a one-line DesignError."""
    try:
        with np.errstate(all="ignore"):
            return _design_agent(scn, a, nb)
    except NonFinite as exc:
        raise DesignError(f"agent {a.id}: model '{a.model}' (agent[id={a.id}].model): {exc} "
                          f"(check problem.workspace and agent[id={a.id}].input_box)") from None
    except (np.linalg.LinAlgError, FloatingPointError, OverflowError, ZeroDivisionError) as exc:
        raise DesignError(f"agent {a.id}: the design's numerics failed ({type(exc).__name__}: {exc}); "
                          f"check agent[id={a.id}].model, Q, R and problem.workspace") from None


def _design_agent(scn: Scenario, a: AgentSpec, nb: tuple[int, ...]) -> AgentDesign:
    f = agent_dynamics(a)
    n, m = a.n, a.m
    D, U = scn.workspace, a.input_box
    warnings: list[str] = []
    jx, ju = _jacobians(f, n, m)
    lo, hi = np.concatenate([D[:, 0], U[:, 0]]), np.concatenate([D[:, 1], U[:, 1]])
    _batched(f, n, m, lambda v: v, "f(x, u)")(_samples(lo, hi, a.id))  # raises NonFinite
    L2, pL = _extremum(_batched(jx, n, m, lambda J: np.linalg.norm(J, 2, axis=(1, 2)), "df/dx"),
                       lo, hi, +1, a.id)  # eq. (14)
    Los, pO = _extremum(_batched(jx, n, m, lambda J: np.linalg.eigvalsh(0.5 * (J + J.transpose(0, 2, 1)))[:, -1],
                                 "df/dx"), lo, hi, +1, a.id + 1)
    if m != n:
        raise DesignError(f"agent {a.id}: Assumption 3 needs as many inputs as states (n = {n}, m = {m}): "
                          f"agent[id={a.id}].input_box needs {n} rows")
    Jl, pJ = _extremum(_batched(ju, n, m, lambda J: np.linalg.eigvalsh(0.5 * (J + J.transpose(0, 2, 1)))[:, 0],
                                "df/du"), lo, hi, -1, a.id + 2)
    if Jl <= 0:
        raise DesignError(f"agent {a.id}: Assumption 3 fails: lambda_min(sym df/du) = {Jl:.4g} <= 0 at "
                          f"x = {np.round(pJ[:n], 4).tolist()}, u = {np.round(pJ[n:], 4).tolist()} "
                          f"(agent[id={a.id}].model)")
    w_c, t_w = a.disturbance.sup_norm()
    declared = {"w": a.w_bound, "L": a.L, "J": a.J_lower}
    if scn.constants == "declared":
        missing = [k for k, v in (("w_bound", a.w_bound), ("L", a.L), ("J_lower", a.J_lower)) if v is None]
        if missing:
            raise DesignError(f"agent {a.id}: constants = 'declared' but {', '.join(missing)} not declared "
                              f"(agent[id={a.id}].{missing[0]}, or problem.constants = 'computed')")
        used = dict(declared)
    else:
        used = {"w": w_c, "L": Los if scn.constants == "one_sided" else L2, "J": Jl}
    for name, v in {"L": L2, "the one-sided L": Los, "J_lower": Jl, "sup ||w(t)||": w_c}.items():
        if not math.isfinite(v):
            raise NonFinite(f"{name} = {v} is not finite over D x U")
    u_ss = steady_input(f, a.x_des, U)
    if u_ss is None:
        raise DesignError(f"agent {a.id}: no steady-state input u_ss with f(x_des, u_ss) = 0 exists in U = "
                          f"{U.tolist()}: x_des = {a.x_des.tolist()} cannot be held "
                          f"(agent[id={a.id}].x_des, input_box)")
    # the feedback as it runs: u held over h = delta / feedback_rate (docs/tube.md); its bound needs the
    # 2-norm Lipschitz constant (the one-sided one bounds z'Lambda only, not ||Lambda||)
    h = scn.delta / scn.feedback_rate
    L_s = L2 if scn.constants == "one_sided" else used["L"]
    beta = _Beta(ju, n, m, lo, hi, h, Jl, a.id)
    k_range = beta.contracting(L_s)
    rooms = _rooms(scn, a, nb, u_ss)
    rho, k_under, auto = a.rho, a.k_under, None
    if "auto" in (rho, k_under):
        if k_range is None:
            raise DesignError(f"agent {a.id}: no gain k makes the sampled feedback contract at h = {h:.4g} s "
                              f"(sup ||I - h k df/du|| + e^(L h) - 1 >= 1 for every k, L = {L_s:.4g}): "
                              f"raise problem.feedback_rate")
        rho, k_under, edge = _choose(a, used, L_s, beta, rooms, k_range)
        before = tuple(1.0 if v == "auto" else v for v in (a.rho, a.k_under))
        kb, zb = _tube(used["L"], used["J"], used["w"], *before)
        auto = {"rho": a.rho, "k_under": a.k_under, "before": {"rho": before[0], "k_under": before[1], "k": kb,
                "z_tilde": zb, "margins": rooms.margins(kb, zb)}, "limit": edge}
    k, z = _tube(used["L"], used["J"], used["w"], rho, k_under)
    for name, v in {"k": k, "z_tilde": z}.items():
        if not math.isfinite(v):
            raise NonFinite(f"{name} = {v} is not finite over D x U")
    b_sup, pb = beta.sup(k)
    gamma, z_s = sampled_tube(L_s, used["w"], b_sup, h)
    if not gamma < 1:
        span = "no k" if k_range is None else f"only {k_range[0]:.4g} < k < {k_range[1]:.4g}"
        raise DesignError(f"agent {a.id}: the sampled tube feedback does not contract: k = {k:.4g} held over "
                          f"h = {h:.4g} s gives sup ||I - h k df/du|| + e^(L h) - 1 = {gamma:.4g} >= 1 "
                          f"({span} contracts; agent[id={a.id}].rho, k_under or problem.feedback_rate)")
    sampled = {"h": h, "L": L_s, "beta": b_sup, "beta_at": {"x": pb[:n].tolist(), "u": pb[n:].tolist()},
               "gamma": gamma, "z_tilde": z_s, "z_limit": used["w"] / (used["J"] * k - used["L"]),
               "k_range": None if k_range is None else list(k_range)}
    margins = rooms.margins(k, z)
    if auto is not None:
        names = rooms.tunable() or list(margins)
        auto.update({"chosen": {"rho": rho, "k_under": k_under}, "margins": margins,
                     "binds": min(names, key=margins.__getitem__)})
    E = D - a.x_des[:, None]
    E_bar = E + np.array([z, -z])  # E_i (-) Z_i, box shrunk by z in every coordinate
    U_bar = U + np.array([k * z, -k * z])  # U_i (-) k_i Z_i

    def inside(v, box):
        return bool(np.all(v >= box[:, 0]) and np.all(v <= box[:, 1]))
    kc, zc = _tube(L2, Jl, w_c, rho, k_under)
    Uc = U + np.array([kc * zc, -kc * zc])
    with_computed = {"k": kc, "z_tilde": zc, "input_box_tightened": Uc.tolist(),
                     "u_ss_in_input_box_tightened": inside(u_ss, Uc) and bool(np.all(Uc[:, 0] < Uc[:, 1]))}
    if not np.all(U_bar[:, 0] < U_bar[:, 1]):
        warnings.append(f"the tube feedback k z = {k * z:.4g} uses up the whole input box: U_bar is empty")
    if not inside(u_ss, U_bar):
        warnings.append(f"u_ss = {np.round(u_ss, 4).tolist()} lies outside U_bar = {np.round(U_bar, 4).tolist()}: "
                        "x_des cannot be held with the tightened inputs")
    if not inside(np.zeros(n), E_bar):
        warnings.append("x_des lies outside the workspace shrunk by the tube radius")
    if z_s > z:
        warnings.append(f"the sampled feedback's tube z_s = {z_s:.4g} (u held over h = {h:.4g} s) exceeds z_tilde = "
                        f"{z:.4g} of eq. (17) by {z_s - z:.4g}: Lemma 2's tube does not contain the loop as it runs "
                        "(docs/tube.md)")
    try:
        terminal, tw = terminal_ingredients(f, a, u_ss, E_bar, U_bar, scn.cost)
    except DesignError as exc:
        raise DesignError(f"agent {a.id}: {exc} (agent[id={a.id}].model)") from None
    warnings += tw
    checks = []
    if scn.constants == "declared":
        if a.w_bound < w_c:
            frac = _exceed_fraction(a, a.w_bound)
            checks.append(f"declared w_bound = {a.w_bound} < computed sup ||w(t)|| = {w_c:.6g}"
                          + ("" if frac is None else f" (exceeded {100 * frac:.0f}% of the time)"))
        if a.L < Los:
            checks.append(f"declared L = {a.L} < computed Lipschitz constant {L2:.6g} (2-norm), and even below the "
                          f"one-sided constant {Los:.6g} that the proof of Lemma 2 also admits")
        if a.J_lower > Jl:
            checks.append(f"declared J_lower = {a.J_lower} > computed inf lambda_min(sym df/du) = {Jl:.6g}")
        if not with_computed["u_ss_in_input_box_tightened"]:
            checks.append(f"with the computed constants k = {kc:.4g}, z_tilde = {zc:.4g} and U_bar shrinks to "
                          f"{np.round(Uc, 4).tolist()}, which does not contain u_ss = {np.round(u_ss, 4).tolist()}")
    warnings = checks + warnings
    certified = not warnings and terminal.decrease_verified and terminal.eta > 0
    speed = None
    if scn.collision_avoidance:  # v_i of the spatial keys and the sampling term of s_ij (docs/collision.md)
        pos = list(spatial.position_of(models.resolve(a.model)))
        speed, pv = _extremum(_batched(f, n, m, lambda F: np.linalg.norm(F[:, pos, 0], axis=1), "f(x, u)"),
                              lo, hi, +1, a.id + 3)
        attained_speed = {"x": pv[:n].tolist(), "u": pv[n:].tolist()}
    return AgentDesign(
        id=a.id,
        w_bound={"declared": a.w_bound, "computed": w_c},
        lipschitz={"declared": a.L, "computed": L2, "one_sided": Los},
        j_lower={"declared": a.J_lower, "computed": Jl},
        used=used, k=k, z_tilde=z, error_box=E, error_box_tightened=E_bar, input_box=U.copy(),
        input_box_tightened=U_bar, u_ss=u_ss, terminal=terminal, neighbours=nb, with_computed=with_computed,
        certified=certified, warnings=warnings,
        attained={"lipschitz": {"x": pL[:n].tolist(), "u": pL[n:].tolist()},
                  "one_sided": {"x": pO[:n].tolist(), "u": pO[n:].tolist()},
                  "j_lower": {"x": pJ[:n].tolist(), "u": pJ[n:].tolist()}, "w_bound": {"t": t_w},
                  **({} if speed is None else {"speed": attained_speed})},
        speed=speed, rho=rho, k_under=k_under, sampled=sampled, margins=margins, auto=auto,
    )


def _exceed_fraction(a: AgentSpec, w: float) -> float | None:
    """Share of one period with ||w(t)|| > w (None for the random model: no period)."""
    if a.disturbance.name in ("constant", "zero"):
        return 1.0
    if a.disturbance.name not in ("sinusoid", "paper_sinusoid"):
        return None
    t = ca.SX.sym("t")
    fn = ca.Function("w", [t], [ca.norm_2(a.disturbance.expr(t, None))])
    ts = np.linspace(0, a.disturbance._period(), 10001)
    return float(np.mean(np.asarray(fn.map(ts.size)(ts.reshape(1, -1))).ravel() > w))


def _cached(what: str, scn: Scenario, extra: bytes, compute):
    """compute(), kept in the disk cache under the hash of the scenario (its name and path aside), `extra`, the
    models' expressions and this module's code: a design is a pure function of those."""
    import dataclasses
    import pickle
    from pathlib import Path
    from tubempc.problem import cache
    bare = dataclasses.replace(scn, name="", path="")
    entry = f"{what}-" + cache.key(pickle.dumps(bare), extra, Path(__file__).read_bytes(), np.__version__,
                                   ca.__version__, *(agent_dynamics(a).serialize() for a in scn.agents)) + ".pickle"
    blob = cache.load(entry)
    if blob is not None:
        try:
            return pickle.loads(blob)
        except Exception:  # noqa: BLE001 - a damaged entry is recomputed
            pass
    out = compute()
    cache.store(entry, pickle.dumps(out))
    return out


def design(scn: Scenario) -> Design:
    """The design of a scenario (disk-cached, see _cached)."""
    d = _cached("design", scn, b"", lambda: _design(scn))
    d.scenario = scn
    return d


def design_agent_cached(scn: Scenario, a: AgentSpec, nb: tuple[int, ...]) -> AgentDesign:
    """design_agent, disk-cached: a process hosting 25 agents of a 100-agent grid starts in a second, not five."""
    return _cached("agent-design", scn, repr((a.id, tuple(nb))).encode(), lambda: design_agent(scn, a, nb))


def _design(scn: Scenario) -> Design:
    agents = {a.id: design_agent(scn, a, scn.graph[a.id]) for a in scn.agents}
    coupling, warnings = [], []
    trigger_max = {a.id: math.inf for a in scn.agents}
    for a in scn.agents:
        for j in agents[a.id].neighbours:
            lim = coupling_limit(a.sensing_range, scn.epsilon, agents[a.id].z_tilde, agents[j].z_tilde)
            if not lim > 0:  # eq. (19): no configuration keeps ||x_i - x_j|| below a non-positive limit
                raise DesignError(f"agents {a.id}-{j}: the tightened coupling limit d_i - eps - z_i - z_j = "
                                  f"{a.sensing_range:.4g} - {scn.epsilon:.4g} - {agents[a.id].z_tilde:.4g} - "
                                  f"{agents[j].z_tilde:.4g} = {lim:.4g} is not positive (problem.epsilon, "
                                  f"agent[id={a.id}].sensing_range and the tube radii)")
            coupling.append({"i": a.id, "j": j, "limit": lim})
            d_des = float(np.linalg.norm(a.x_des - scn.agent(j).x_des))
            d0 = float(np.linalg.norm(a.x0 - scn.agent(j).x0))
            if not d_des < lim:
                warnings.append(f"agents {a.id}-{j}: desired configurations are {d_des:.4g} apart, beyond the "
                                f"tightened coupling limit d_i - eps - z_i - z_j = {lim:.4g}")
            if not d0 <= lim:
                warnings.append(f"agents {a.id}-{j}: initial positions are {d0:.4g} apart, beyond the tightened "
                                f"coupling limit {lim:.4g}: t=0 is infeasible")
            # event-triggered exchange: a holds j's last sent plan, so its limit is tightened by delta_j too; the
            # largest delta_j keeps x_des (strictly) and x0 inside it
            room = lim - max(d_des, d0)
            trigger_max[j] = min(trigger_max[j], room)
            delta_j = scn.agent(j).trigger
            tight = coupling_limit(a.sensing_range, scn.epsilon, agents[a.id].z_tilde, agents[j].z_tilde, delta_j)
            if scn.exchange == "triggered" and delta_j > 0 and room > 0 and not (d_des < tight and d0 <= tight):
                raise DesignError(f"agents {a.id}-{j}: agent[id={j}].trigger = {delta_j:.4g} is too large: the "
                                  f"limit d_i - eps - z_i - z_j - delta_j = {tight:.4g} does not keep the desired "
                                  f"configuration ({d_des:.4g} apart) and t=0 ({d0:.4g} apart) feasible; "
                                  f"delta_{j} must stay below {room:.4g}")
    if scn.collision_avoidance:
        warnings += terminal_separation(scn, agents)
    return Design(scn, agents, coupling, warnings, trigger_max)


def terminal_radius(a: AgentSpec, d: AgentDesign) -> float:
    """The largest distance of a position in the terminal set {e'Pe <= eta} from x_des's position."""
    pos = list(spatial.position_of(models.resolve(a.model)))
    Pi = np.linalg.inv(d.terminal.P)[np.ix_(pos, pos)]
    return math.sqrt(max(d.terminal.eta, 0.0) * float(np.linalg.eigvalsh(Pi)[-1]))


def terminal_separation(scn: Scenario, agents: dict[int, AgentDesign]) -> list[str]:
    """The condition under which the Appendix B candidate stays collision-free at its last stage (docs/collision.md):
    the terminal sets of every two agents lie s_ij apart, ||x_des,i - x_des,j|| - rho_i - rho_j >= s_ij."""
    out = []
    specs = {a.id: a for a in scn.agents}
    rho = {i: terminal_radius(specs[i], d) for i, d in agents.items()}
    for i in agents:
        for j in agents:
            if j <= i:
                continue
            a, b, di, dj = specs[i], specs[j], agents[i], agents[j]
            s = spatial.safety_distance(a.radius, b.radius, di.z_tilde, dj.z_tilde, di.speed, dj.speed, scn.delta)
            pi, pj = (x.x_des[list(spatial.position_of(models.resolve(x.model)))] for x in (a, b))
            gap = spatial.distance(pi, pj) - rho[i] - rho[j]
            if gap < s:
                out.append(f"agents {i}-{j}: terminal sets {gap:.4g} apart (x_des {spatial.distance(pi, pj):.4g} "
                           f"apart, terminal radii {rho[i]:.4g} + {rho[j]:.4g}), less than the safety distance "
                           f"s_ij = {s:.4g}: the fallback candidate's last stage is not proved collision-free")
    return out


# ------------------------------------------------------------------ text

def _fmt_box(box) -> str:
    return " x ".join(f"[{lo:.4f}, {hi:.4f}]" for lo, hi in box)


def _fmt(v, digits=4) -> str:
    return "-" if v is None else f"{v:.{digits}g}"


def _fmt_margins(m: dict) -> str:
    return ", ".join(f"{k} {v:.3g}" for k, v in m.items())


def _write_design(d, out) -> None:
    scn = d.scenario
    w = out.write
    w(f"Tube design for '{scn.name}' ({scn.path}); constants = {scn.constants}, cost = {scn.cost}\n\n")
    w(f"{'agent':>5} {'w decl':>7} {'w comp':>7} {'L decl':>7} {'L comp':>7} {'L 1-sd':>7} {'J decl':>7} "
      f"{'J comp':>7} {'k':>7} {'z_tilde':>8} {'z_s':>8} {'eta':>9}  certified\n")
    for a in d.agents.values():
        w(f"{a.id:>5} {_fmt(a.w_bound['declared']):>7} {_fmt(a.w_bound['computed']):>7} "
          f"{_fmt(a.lipschitz['declared']):>7} {_fmt(a.lipschitz['computed']):>7} {_fmt(a.lipschitz['one_sided']):>7} "
          f"{_fmt(a.j_lower['declared']):>7} {_fmt(a.j_lower['computed']):>7} {a.k:>7.4g} {a.z_tilde:>8.4g} "
          f"{a.z_sampled:>8.4g} {a.terminal.eta:>9.4g}  {'yes' if a.certified else 'NO'}\n")
    w("\n")
    for a in d.agents.values():
        w(f"agent {a.id}: neighbours {list(a.neighbours)}; u_ss = {[round(float(v), 4) for v in a.u_ss]}\n")
        w(f"  E_bar = {_fmt_box(a.error_box_tightened)}   U_bar = {_fmt_box(a.input_box_tightened)}\n")
        sp = a.sampled
        rng = "none" if sp["k_range"] is None else f"{sp['k_range'][0]:.4g} < k < {sp['k_range'][1]:.4g}"
        w(f"  sampled feedback (u held over h = {sp['h']:.4g} s): beta = sup||I - h k df/du|| = {sp['beta']:.4g}, "
          f"gamma = {sp['gamma']:.4g}, z_s = {sp['z_tilde']:.4g} vs z_tilde = {a.z_tilde:.4g} "
          f"(h -> 0: {sp['z_limit']:.4g}); contracts for {rng}\n")
        w("  margins (normalised): " + _fmt_margins(a.margins) + "\n")
        if a.auto is not None:
            au, b = a.auto, a.auto["before"]
            w(f"  auto: rho = {a.rho:.6g}, k_under = {a.k_under:.6g} (k = {a.k:.4g}, z_tilde = {a.z_tilde:.4g}, "
              f"k z_tilde = {a.k * a.z_tilde:.4g}); before, at rho = {b['rho']:.4g}, k_under = {b['k_under']:.4g} "
              f"(k z_tilde = {b['k'] * b['z_tilde']:.4g}): {_fmt_margins(b['margins'])}; binds: {au['binds']} margin"
              + (f", at {au['limit']}" if au["limit"] else "") + "\n")
        at = a.attained
        w(f"  L attained at x = {[round(v, 4) for v in at['lipschitz']['x']]}; J_lower at x = "
          f"{[round(v, 4) for v in at['j_lower']['x']]}, u = {[round(v, 4) for v in at['j_lower']['u']]}; "
          f"eta limited by {a.terminal.limited_by}\n")
        for msg in a.warnings:
            w(f"  ! {msg}\n")
    w("\ncoupling limits d_i - eps - z_i - z_j: "
      + ", ".join(f"{c['i']}-{c['j']}: {c['limit']:.4g}" for c in d.coupling) + "\n")
    for msg in d.warnings:
        w(f"! {msg}\n")
    w(f"event-triggered exchange (exchange = '{scn.exchange}'): trigger delta_j must stay below "
      + ", ".join(f"{j}: {v:.4g}" if v > 0 else f"{j}: none" for j, v in d.trigger_max.items())
      + " (the tightened limits d_i - eps - z_i - z_j - delta_j at x_des and x0)\n")
    g = scn.graph
    w("Algorithm 1 rounds per sampling step (the chain of sequential solves): "
      f"priority 'id' {chain_length(g, priority_rank(g, 'id'))}, 'colour' {chain_length(g, priority_rank(g, 'colour'))}"
      f" ({len(set(colouring(g).values()))} colours); this scenario uses '{scn.priority}'\n")
    if scn.collision_avoidance:
        _write_collision(d, w)
    if d.certified:
        w("\nCERTIFIED: every constant used bounds the computed one (L: at least the one-sided constant, "
          "which the proof of Lemma 2 admits), u_ss lies in U_bar, the sampled feedback's tube z_s lies inside "
          "z_tilde (docs/tube.md) and the terminal conditions hold, so Lemma 2 and Theorem 1 apply.\n")
    else:
        w("\nNOT CERTIFIED: the guarantee of Lemma 2 / Theorem 1 does not hold for this scenario as written "
          "(see the '!' lines above). A run may still behave well, but nothing proves it.\n")


def _write_collision(d, w) -> None:
    scn = d.scenario
    specs = {a.id: a for a in scn.agents}
    reach = spatial.Reach({i: (specs[i].radius, a.z_tilde, a.speed) for i, a in d.agents.items()}, scn.horizon,
                          scn.delta)
    w(f"collision avoidance: M = {scn.collision_slots} slots; speeds v_i = "
      + ", ".join(f"{i}: {a.speed:.4g}" for i, a in d.agents.items())
      + f"; terminal radii " + ", ".join(f"{i}: {terminal_radius(specs[i], a):.4g}" for i, a in d.agents.items())
      + f"\n  largest safety distance S = {reach.S:.4g}, reach R = cell size = {reach.R:.4g} "
      f"(S + 2V(T + {spatial.LAG} delta) + {2 * max(1, spatial.LAG - 1) + spatial.MARGIN_STEPS} V delta, V = {reach.V:.4g}); "
      f"terminal sets {'separated by s_ij' if not any('terminal sets' in m for m in d.warnings) else 'NOT separated (see !)'}\n")
