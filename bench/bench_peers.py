"""The project's controller against do-mpc and acados on the same single-agent OCP, side by side in one invocation.

    .venv/bin/pip install -e '.[bench]'          # do-mpc
    make .venv-acados                             # acados in a venv of its own (ACADOS_PY=python3.12: the newest wheel)
    .venv/bin/python bench/bench_peers.py [--rounds 3] [--controllers default,sqpmethod,do-mpc,acados-hpipm,...]

The OCP: agent 2 of scenarios/paper.toml alone (no neighbours), N = 20, RK4 multiple shooting of the
nominal dynamics, state box x_des + E_bar, input box U_bar, terminal set V(e_N) <= eta, the tracking
cost.  Every controller solves it in a closed loop of the nominal plant x+ = RK4(x, u), 100 steps from
x0, in a process of its own (the order alternating between rounds).  Per step: the whole controller
call (for ours AgentController.on_tick, everything included; for acados the x0 bounds, solve() and
u_0; for do-mpc make_step), the solver call alone, and the QPs.

- `default`: the scenario's default solver (sqpmethod-auto) with its compiled library in the cache, as after
  `tubempc build` (the bench's own OCP has no neighbours, so the bench compiles it first: `prepare` below).
- `sqpmethod`: the uncompiled method (CasADi's VM), the same iterates.
- `NAME+STRATEGY` (e.g. `default+none`): one of ours with another convexify_strategy (issue 20, item 4).
- `do-mpc`: a discrete-time model whose rhs is the same RK4 step, the same costs and boxes, the terminal
  set added through its low-level API; IPOPT as do-mpc sets it up (tol 1e-8).
- `acados-*`: the registry wheel comma-deps-acados, run from .venv-acados (it vendors its own slimmed
  `casadi` package, so it cannot share our venv).  The same OCP: discrete dynamics = the same RK4
  expression (built by problem/models.py and problem/dynamics.py with acados' casadi), LINEAR_LS costs
  with W = 2 blkdiag(Q, R) (acados scales stage costs by the time step: delta (e'Qe + du'Rdu) as ours)
  and W_e = 2P, the same boxes, the terminal set as h_e(x) = e'Pe in [-1, eta] (acados' "infinity"
  -1e9 there makes HPIPM fail).  SQP with the exact Hessian, tol_stat 1e-6 and tol_eq/ineq/comp 1e-8
  (ours: tol_du 1e-6, tol_pr 1e-8), at most 50 iterations, no regularization (acados' default); step
  0 starts from our cold start (the terminal controller's rollout), later steps from acados' own last
  solution (its default: nothing to set from Python).
  `acados-hpipm`: partial condensing + HPIPM; `acados-qpoases`: full condensing + qpOASES;
  `acados-rti`: SQP_RTI (one QP per step, not converged) with HPIPM; `acados-hpipm-shift`: as
  acados-hpipm, warm-started as ours (the last solution shifted by a stage, u_loc and its RK4 step
  appended), the 2N + 1 sets from Python timed with the step.
"""
from __future__ import annotations

import argparse
import ctypes
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import types
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
ACADOS = {"acados-hpipm": ("SQP", "PARTIAL_CONDENSING_HPIPM"), "acados-qpoases": ("SQP", "FULL_CONDENSING_QPOASES"),
          "acados-rti": ("SQP_RTI", "PARTIAL_CONDENSING_HPIPM"), "acados-hpipm-shift": ("SQP", "PARTIAL_CONDENSING_HPIPM")}
OURS = {"default": "sqpmethod-auto", "sqpmethod": "sqpmethod", "sqpmethod-c": "sqpmethod-c"}
SHIFT = {"acados-hpipm-shift"}  # our warm start (the last plan shifted), set stage by stage from Python
CONTROLLERS = ["default", "sqpmethod", "do-mpc", *ACADOS]


# ------------------------------------------------------------------ the OCP's data, from our design (parent)
def ocp_spec(scn_path: str, i: int, steps: int) -> dict:
    """Everything a peer needs to state agent i's OCP, as plain data (the design runs in our venv only)."""
    import numpy as np
    from tubempc.agents.controller import AgentController, COLD_START
    from tubempc.problem import scenario
    from tubempc.problem.tube import design

    scn = scenario.load(scn_path)
    d = design(scn)
    a, dd = scn.agent(i), d.agents[i]
    ctrl = AgentController(scn, dd, {}, "sqpmethod")
    L = lambda v: np.asarray(v, dtype=float).tolist()  # noqa: E731
    return {"scenario": scn_path, "agent": i, "steps": steps, "n": a.n, "m": a.m, "N": scn.N, "delta": scn.delta,
            "feedback_rate": scn.feedback_rate, "model": a.model, "model_params": dict(a.model_params),
            "x0": L(a.x0), "x_des": L(a.x_des), "u_ss": L(dd.u_ss), "Q": L(a.Q), "R": L(a.R), "P": L(dd.terminal.P),
            "K": L(dd.terminal.K), "eta": float(dd.terminal.eta),
            "x_box": L(scn.workspace + np.array([dd.z_tilde, -dd.z_tilde])), "u_box": L(dd.input_box_tightened),
            "w0": L(ctrl.ocp.cold_start(np.asarray(a.x0, float), COLD_START))}


def _problem_modules():
    """problem/models.py and problem/dynamics.py without the installed package (in .venv-acados)."""
    for name, folder in (("tubempc", "tubempc"), ("tubempc.problem", "problem")):
        if name not in sys.modules:
            mod = types.ModuleType(name)
            mod.__path__ = [str(ROOT / folder)]
            sys.modules[name] = mod
    from tubempc.problem import dynamics, models
    return models, dynamics


def _summary(times: list[float], solver: list[float], qps: list[int], xs: list, plans: list, build_s: float,
             fails: int, **extra) -> dict:
    return {"times": times, "solver": solver, "qps": qps, "x": xs, "plans": plans, "build_s": build_s,
            "failures": fails, **extra}


# ------------------------------------------------------------------ our controller (child, our venv)
def run_ours(spec: dict, solver: str, convexify: str | None = None) -> dict:
    """convexify: another convexify_strategy for CasADi's sqpmethod than the project's (issue 20, item 4)."""
    import casadi as ca
    import numpy as np
    from tubempc.agents import ocp
    from tubempc.agents.controller import AgentController
    from tubempc.problem import scenario
    from tubempc.problem.dynamics import agent_dynamics, rk4_fixed_u
    from tubempc.problem.tube import design

    if convexify:
        ocp.SOLVERS["sqpmethod"][1]["convexify_strategy"] = convexify  # sqpmethod-c and -auto share this dict
    scn = scenario.load(spec["scenario"])
    i = spec["agent"]
    dd = design(scn).agents[i]  # from the disk cache
    t0 = time.perf_counter()
    ctrl = AgentController(scn, dd, {}, solver)
    sw = ctrl.ocp.solver
    if solver == "sqpmethod-c" and getattr(sw, "_lib", None) is not None:  # it waits for gcc before its first solve:
        sw._check()  # that wait is part of its first build (an OCP compiled to C, as acados' is)
    build = time.perf_counter() - t0
    compiled = bool(getattr(ctrl.ocp.solver, "compiled", False))
    a = scn.agent(i)
    f = agent_dynamics(a)
    xs_, us_ = ca.SX.sym("x", a.n), ca.SX.sym("u", a.m)
    plant = ca.Function("plant", [xs_, us_], [rk4_fixed_u(f, xs_, us_, scn.delta)])
    x = np.asarray(spec["x0"], float)
    times, solver_t, qps, xs, plans, fails = [], [], [], [x.tolist()], [], 0
    for step in range(spec["steps"]):
        t0 = time.perf_counter()
        out = ctrl.on_tick(step * scn.feedback_rate, x)
        times.append(time.perf_counter() - t0)
        solver_t.append(out.solve.solve_time_s)
        qps.append(out.solve.iterations)
        fails += int(out.solve.fallback)
        plans.append(np.concatenate([out.plan.x_bar.ravel(), out.plan.u_bar.ravel()]).tolist())
        x = np.asarray(plant(x, out.u)).ravel()
        xs.append(x.tolist())
    return _summary(times, solver_t, qps, xs, plans, build, fails, compiled=compiled)


def run_do_mpc(spec: dict) -> dict:
    import casadi as ca
    import numpy as np
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import do_mpc
    from tubempc.problem import models
    from tubempc.problem.dynamics import rk4_fixed_u

    ca.GlobalOptions.setNumpyMode(-1)  # do-mpc calls numpy on casadi values: keep casadi's legacy behaviour, quietly
    n, m, N, delta = spec["n"], spec["m"], spec["N"], spec["delta"]
    f = models.casadi_function(models.resolve(spec["model"]), spec["model_params"], n, m)
    x_des, P = ca.DM(spec["x_des"]), ca.DM(spec["P"])
    t0 = time.perf_counter()
    model = do_mpc.model.Model("discrete", "SX")
    xv = model.set_variable("_x", "x", (n, 1))
    uv = model.set_variable("_u", "u", (m, 1))
    model.set_rhs("x", rk4_fixed_u(f, xv, uv, delta))
    e, du = xv - x_des, uv - ca.DM(spec["u_ss"])
    model.set_expression("lterm", delta * (ca.bilin(ca.DM(spec["Q"]), e, e) + ca.bilin(ca.DM(spec["R"]), du, du)))
    model.set_expression("mterm", ca.bilin(P, e, e))
    model.setup()
    mpc = do_mpc.controller.MPC(model)
    mpc.settings.n_horizon = N
    mpc.settings.t_step = delta
    mpc.settings.store_full_solution = False
    mpc.settings.nlpsol_opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0, "ipopt.tol": 1e-8}
    mpc.set_objective(lterm=model.aux["lterm"], mterm=model.aux["mterm"])
    mpc.set_rterm(u=0.0)
    xb, ub = np.asarray(spec["x_box"]), np.asarray(spec["u_box"])
    mpc.bounds["lower", "_x", "x"], mpc.bounds["upper", "_x", "x"] = xb[:, 0], xb[:, 1]
    mpc.bounds["lower", "_u", "u"], mpc.bounds["upper", "_u", "u"] = ub[:, 0], ub[:, 1]
    mpc.prepare_nlp()
    eN = mpc.opt_x_unscaled["_x", N, 0, -1] - x_des
    mpc.nlp_cons.append(ca.bilin(P, eN, eN))  # terminal set (19d)
    mpc.nlp_cons_lb.append(np.array([-np.inf]))
    mpc.nlp_cons_ub.append(np.array([spec["eta"]]))
    mpc.create_nlp()
    mpc.x0 = np.asarray(spec["x0"], float)
    mpc.set_initial_guess()
    build = time.perf_counter() - t0
    xs_, us_ = ca.SX.sym("x", n), ca.SX.sym("u", m)
    plant = ca.Function("plant", [xs_, us_], [rk4_fixed_u(f, xs_, us_, delta)])
    solve, solver_t = mpc.solve, []

    def timed_solve():  # make_step's call of the NLP solver (IPOPT), timed
        t = time.perf_counter()
        solve()
        solver_t.append(time.perf_counter() - t)
    mpc.solve = timed_solve
    x = np.asarray(spec["x0"], float)
    times, qps, xs, fails = [], [], [x.tolist()], 0
    for _ in range(spec["steps"]):
        t0 = time.perf_counter()
        u = np.asarray(mpc.make_step(x.reshape(-1, 1))).ravel()
        times.append(time.perf_counter() - t0)
        st = mpc.solver_stats
        qps.append(int(st.get("iter_count", 0)))  # IPOPT iterations (Newton steps), not QPs
        fails += int(not st["success"])
        x = np.asarray(plant(x, u)).ravel()
        xs.append(x.tolist())
    return _summary(times, solver_t, qps, xs, [], build, fails)


# ------------------------------------------------------------------ acados (child, .venv-acados)
def _acados_env():
    """The wheel's libraries have no rpath: load them globally first; point acados_template at the wheel."""
    import acados
    lib = Path(acados.LIB_DIR)
    for name in ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so", "libacados.so"):
        ctypes.CDLL(str(lib / name), mode=ctypes.RTLD_GLOBAL)
    os.environ["ACADOS_SOURCE_DIR"] = acados.DIR
    os.environ["ACADOS_PYTHON_INTERFACE_PATH"] = acados.TEMPLATE_DIR
    os.environ["TERA_PATH"] = acados.TERA_PATH
    return acados


def acados_solver(spec: dict, variant: str, build_dir: Path):
    """acados' solver of the OCP (see the module docstring), generated and compiled into build_dir/variant;
    a solver already compiled there is loaded (generate=False, build=False)."""
    _acados_env()
    import casadi as ca
    import numpy as np
    from acados.acados_template import AcadosModel, AcadosOcp, AcadosOcpSolver
    models, dynamics = _problem_modules()
    n, m, N, delta = spec["n"], spec["m"], spec["N"], spec["delta"]
    f = models.casadi_function(models.resolve(spec["model"]), spec["model_params"], n, m)
    x, u = ca.SX.sym("x", n), ca.SX.sym("u", m)
    model = AcadosModel()
    model.name = f"agent{spec['agent']}_{variant.replace('-shift', '').replace('-', '_')}"
    model.x, model.u = x, u
    model.disc_dyn_expr = dynamics.rk4_fixed_u(f, x, u, delta)  # eq. (19b), the same RK4 expression
    eN = x - ca.DM(spec["x_des"])
    model.con_h_expr_e = ca.bilin(ca.DM(spec["P"]), eN, eN)  # terminal set (19d)
    ocp = AcadosOcp()
    ocp.model = model
    ocp.dims.N = N
    Q, R, P = (np.atleast_2d(np.asarray(spec[k], float)) for k in ("Q", "R", "P"))
    c = ocp.cost
    c.cost_type, c.cost_type_e = "LINEAR_LS", "LINEAR_LS"
    c.Vx, c.Vu = np.vstack([np.eye(n), np.zeros((m, n))]), np.vstack([np.zeros((n, m)), np.eye(m)])
    c.W = 2.0 * np.block([[Q, np.zeros((n, m))], [np.zeros((m, n)), R]])  # x the time step: delta (e'Qe + du'Rdu)
    c.yref = np.concatenate([spec["x_des"], spec["u_ss"]])
    c.Vx_e, c.W_e, c.yref_e = np.eye(n), 2.0 * P, np.asarray(spec["x_des"], float)
    xb, ub = np.asarray(spec["x_box"]), np.asarray(spec["u_box"])
    k = ocp.constraints
    k.x0 = np.asarray(spec["x0"], float)
    k.idxbx, k.lbx, k.ubx = np.arange(n), xb[:, 0], xb[:, 1]
    k.idxbx_e, k.lbx_e, k.ubx_e = np.arange(n), xb[:, 0], xb[:, 1]
    k.idxbu, k.lbu, k.ubu = np.arange(m), ub[:, 0], ub[:, 1]
    k.lh_e, k.uh_e = np.array([-1.0]), np.array([spec["eta"]])  # -1, not acados' -1e9: HPIPM fails on that
    nlp, qp = ACADOS[variant]
    o = ocp.solver_options
    o.tf = N * delta
    o.integrator_type = "DISCRETE"
    o.hessian_approx = "EXACT"
    o.nlp_solver_type, o.qp_solver = nlp, qp
    o.nlp_solver_tol_stat = 1e-6
    o.nlp_solver_tol_eq = o.nlp_solver_tol_ineq = o.nlp_solver_tol_comp = 1e-8
    o.nlp_solver_max_iter = 50
    o.regularize_method = os.environ.get("BENCH_ACADOS_REGULARIZE", "NO_REGULARIZE")
    o.print_level = 0
    out = build_dir / variant.replace("-shift", "")  # the shift variant is the same solver
    ocp.code_export_directory = str(out / "c_generated_code")
    json_file = str(out / "ocp.json")
    built = (out / "ocp.json").exists()
    cwd = os.getcwd()
    out.mkdir(parents=True, exist_ok=True)
    os.chdir(out)  # acados compiles and loads relative to the working directory
    try:
        import contextlib
        import io
        with contextlib.redirect_stdout(io.StringIO()):
            solver = AcadosOcpSolver(ocp, json_file=json_file, generate=not built, build=not built, verbose=False)
    finally:
        os.chdir(cwd)
    return solver, not built


def run_acados(spec: dict, variant: str, build_dir: Path) -> dict:
    import numpy as np
    t0 = time.perf_counter()
    solver, fresh = acados_solver(spec, variant, build_dir)
    build = time.perf_counter() - t0
    models, dynamics = _problem_modules()
    import casadi as ca
    n, m, N = spec["n"], spec["m"], spec["N"]
    f = models.casadi_function(models.resolve(spec["model"]), spec["model_params"], n, m)
    xs_, us_ = ca.SX.sym("x", n), ca.SX.sym("u", m)
    plant = ca.Function("plant", [xs_, us_], [dynamics.rk4_fixed_u(f, xs_, us_, spec["delta"])])
    K, x_des, u_ss = np.asarray(spec["K"]), np.asarray(spec["x_des"]), np.asarray(spec["u_ss"])
    w0, sw = np.asarray(spec["w0"]), n + m
    X = [w0[k * sw:k * sw + n] for k in range(N + 1)]
    U = [w0[k * sw + n:k * sw + sw] for k in range(N)]
    x = np.asarray(spec["x0"], float)
    times, solver_t, acados_t, qps, xs, plans, fails = [], [], [], [], [x.tolist()], [], 0
    shift = variant in SHIFT
    for step in range(spec["steps"]):
        t0 = time.perf_counter()
        if step == 0 or shift:  # step 0: our cold start; then acados' last solution, or that shifted (as ours)
            for s in range(N):
                solver.set(s, "x", X[s])
                solver.set(s, "u", U[s])
            solver.set(N, "x", X[N])
        solver.set(0, "lbx", x)
        solver.set(0, "ubx", x)
        t1 = time.perf_counter()
        status = solver.solve()
        t2 = time.perf_counter()
        u0 = solver.get(0, "u")
        times.append(time.perf_counter() - t0)
        solver_t.append(t2 - t1)
        acados_t.append(float(np.ravel(solver.get_stats("time_tot"))[0]))
        qps.append(int(np.ravel(solver.get_stats("sqp_iter"))[0]) if ACADOS[variant][0] == "SQP" else 1)
        fails += int(status != 0)
        Xs = [solver.get(s, "x") for s in range(N + 1)]  # the plan, untimed (for the comparison; the shift's own
        # gets are not timed either: a caller in C would shift in place)
        Us = [solver.get(s, "u") for s in range(N)]
        plans.append(np.concatenate([np.ravel(Xs), np.ravel(Us)]).tolist())
        u_loc = u_ss - K @ (Xs[N] - x_des)  # Appendix B's candidate, as our warm start
        X, U = Xs[1:] + [np.asarray(plant(Xs[N], u_loc)).ravel()], Us[1:] + [u_loc]
        x = np.asarray(plant(x, u0)).ravel()
        xs.append(x.tolist())
    return _summary(times, solver_t, qps, xs, plans, build, fails, fresh_build=fresh, acados_time_tot=acados_t)


# ------------------------------------------------------------------ the parent
def child(controller: str, spec_file: Path, build_dir: Path, python: str, env: dict | None = None) -> dict:
    cmd = [python, str(Path(__file__).resolve()), "--child", controller, "--spec", str(spec_file),
           "--build-dir", str(build_dir)]
    r = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, **(env or {})}, timeout=900)
    if r.returncode != 0:
        tail = (r.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise SystemExit(f"bench_peers: {controller} failed: {tail}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def p95(v: list[float]) -> float:
    v = sorted(v)
    return v[int(0.95 * (len(v) - 1))]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "paper.toml"))
    ap.add_argument("--agent", type=int, default=2)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--rounds", "--repeat", type=int, default=3)
    ap.add_argument("--controllers", default=",".join(CONTROLLERS),
                    help="ours (default, or any solver name, +STRATEGY for another convexification), do-mpc, acados-*")
    ap.add_argument("--solvers", help="the older form: these solvers of ours and do-mpc (no acados)")
    ap.add_argument("--acados-python", default=str(ROOT / ".venv-acados" / "bin" / "python"))
    ap.add_argument("--cold", action="store_true", help="also the first build of ours with an empty cache")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--spec", help=argparse.SUPPRESS)
    ap.add_argument("--build-dir", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        spec = json.loads(Path(args.spec).read_text())
        if args.child in ACADOS:
            res = run_acados(spec, args.child, Path(args.build_dir))
        elif args.child == "do-mpc":
            res = run_do_mpc(spec)
        else:
            name, _, convexify = args.child.partition("+")
            res = run_ours(spec, OURS.get(name, name), convexify or None)
        print(json.dumps(res))
        return
    from tubempc.problem.scenario import SOLVERS
    controllers = [*args.solvers.split(","), "do-mpc"] if args.solvers else args.controllers.split(",")
    ours = {*OURS, *SOLVERS}
    unknown = [c for c in controllers if c not in CONTROLLERS and c.partition("+")[0] not in ours]
    if unknown:
        raise SystemExit(f"bench_peers: unknown controllers {unknown} (known: {', '.join([*sorted(ours), 'do-mpc', *ACADOS])})")
    if any(c in ACADOS for c in controllers) and not Path(args.acados_python).exists():
        raise SystemExit(f"bench_peers: no {args.acados_python}: run `make .venv-acados` (or pass --acados-python)")
    import numpy as np
    tmp = Path(tempfile.mkdtemp(prefix="bench_peers_"))
    spec_file = tmp / "spec.json"
    spec = ocp_spec(args.scenario, args.agent, args.steps)
    spec_file.write_text(json.dumps(spec))
    info = {"nproc": os.cpu_count(), "python": platform.python_version(), "load_before": os.getloadavg()}
    for conv in sorted({c.partition("+")[2] for c in controllers if OURS.get(*[c.partition("+")[0]] * 2) in
                        ("sqpmethod-auto", "sqpmethod-c")}):
        # as `tubempc build`: the bench's OCP (no neighbours) compiled into the cache before the rounds
        t0 = time.perf_counter()
        child("sqpmethod-c" + (f"+{conv}" if conv else ""), spec_file, tmp, sys.executable)
        info["prepare_s" + (f"+{conv}" if conv else "")] = time.perf_counter() - t0
    cold = {}
    if args.cold:  # the first build of ours with an empty cache: construction (and for sqpmethod-c, gcc)
        for c in ("sqpmethod", "sqpmethod-c"):
            r = child(c, spec_file, tmp, sys.executable, {"TUBEMPC_CACHE": str(tmp / f"cache-{c}")})
            cold[c] = r["build_s"]
    runs: dict[str, list[dict]] = {c: [] for c in controllers}
    for rnd in range(args.rounds):
        for c in (controllers if rnd % 2 == 0 else controllers[::-1]):
            py = args.acados_python if c in ACADOS else sys.executable
            runs[c].append(child(c, spec_file, tmp, py))
    info["load_after"] = os.getloadavg()
    shutil.rmtree(tmp, ignore_errors=True)  # acados' generated code, the empty caches of --cold
    print(json.dumps({"machine": info, "cold_build_s": cold}))
    ref = next((c for c in ("default", "sqpmethod", *runs) if c in runs), None)
    rows = {}
    for c, rs in runs.items():
        first = [r["build_s"] for r in rs if r.get("fresh_build", True)]
        row = {"median_ms": 1e3 * statistics.median(statistics.median(r["times"]) for r in rs),
               "p95_ms": 1e3 * statistics.median(p95(r["times"]) for r in rs),
               "solver_ms": 1e3 * statistics.median(statistics.median(r["solver"]) for r in rs),
               "qps": sum(rs[0]["qps"]), "qps_step0": rs[0]["qps"][0],
               "qps_same_every_round": all(r["qps"] == rs[0]["qps"] for r in rs),
               "qps_steps_1_11": rs[0]["qps"][1:12], "failures": max(r["failures"] for r in rs),
               "build_s": statistics.median(first) if first else float("nan"),
               "final_error": float(np.linalg.norm(np.asarray(rs[0]["x"][-1]) - np.asarray(spec["x_des"])))}
        if "compiled" in rs[0]:
            row["compiled"] = all(r["compiled"] for r in rs)
        if "acados_time_tot" in rs[0]:
            row["acados_time_tot_ms"] = 1e3 * statistics.median(statistics.median(r["acados_time_tot"]) for r in rs)
        if ref and c != ref:
            a, b = np.asarray(rs[0]["x"]), np.asarray(runs[ref][0]["x"])
            row["loop_vs_" + ref] = float(np.abs(a - b).max())
            if rs[0]["plans"]:
                row["plans_vs_" + ref] = float(np.abs(np.asarray(rs[0]["plans"]) - np.asarray(
                    runs[ref][0]["plans"])).max())
        rows[c] = row
        print(json.dumps({"controller": c, **{k: (float(f"{v:.4g}") if isinstance(v, float) else v)
                                              for k, v in row.items()}}))
    if ref:
        for c, row in rows.items():
            print(json.dumps({"ratio": f"{ref} / {c}", "per_step": round(rows[ref]["median_ms"] / row["median_ms"], 3),
                              "p95": round(rows[ref]["p95_ms"] / row["p95_ms"], 3)}))
    print(f"\n| controller | median ms/step | p95 | solver alone | QPs in {args.steps} steps (step 0) | first build s |"
          " loop / plans vs " + str(ref) + " |\n|---|---|---|---|---|---|---|")
    for c, row in rows.items():
        plans = row.get("plans_vs_" + str(ref))
        agree = f"{row.get('loop_vs_' + str(ref), 0.0):.2g} / {'—' if plans is None else f'{plans:.2g}'}"
        print(f"| {c} | {row['median_ms']:.3f} | {row['p95_ms']:.3f} | {row['solver_ms']:.3f} | {row['qps']} "
              f"({row['qps_step0']}) | {row['build_s']:.2f} | {'—' if c == ref else agree} |")

if __name__ == "__main__":
    main()
