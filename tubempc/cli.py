"""The `tubempc` command line: design, generate, sim, run, agent, plant, report.

Every user error is one line on stderr and exit code 2, never a traceback.
"""
from __future__ import annotations

import argparse
import json
import sys

EXIT_USAGE = 2


class UserError(Exception):
    """A problem the user can fix; printed as one line."""


def _fmt_box(box) -> str:
    return " x ".join(f"[{lo:.4f}, {hi:.4f}]" for lo, hi in box)


def _fmt(v, digits=4) -> str:
    return "-" if v is None else f"{v:.{digits}g}"


def print_design(d, out=sys.stdout) -> None:
    scn = d.scenario
    w = out.write
    w(f"Tube design for '{scn.name}' ({scn.path}); constants = {scn.constants}, cost = {scn.cost}\n\n")
    w(f"{'agent':>5} {'w decl':>7} {'w comp':>7} {'L decl':>7} {'L comp':>7} {'L 1-sd':>7} {'J decl':>7} "
      f"{'J comp':>7} {'k':>7} {'z_tilde':>8} {'eta':>9}  certified\n")
    for a in d.agents.values():
        w(f"{a.id:>5} {_fmt(a.w_bound['declared']):>7} {_fmt(a.w_bound['computed']):>7} "
          f"{_fmt(a.lipschitz['declared']):>7} {_fmt(a.lipschitz['computed']):>7} {_fmt(a.lipschitz['one_sided']):>7} "
          f"{_fmt(a.j_lower['declared']):>7} {_fmt(a.j_lower['computed']):>7} {a.k:>7.4g} {a.z_tilde:>8.4g} "
          f"{a.terminal.eta:>9.4g}  {'yes' if a.certified else 'NO'}\n")
    w("\n")
    for a in d.agents.values():
        w(f"agent {a.id}: neighbours {list(a.neighbours)}; u_ss = {[round(float(v), 4) for v in a.u_ss]}\n")
        w(f"  E_bar = {_fmt_box(a.error_box_tightened)}   U_bar = {_fmt_box(a.input_box_tightened)}\n")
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
    if d.certified:
        w("\nCERTIFIED: every constant used bounds the computed one (L: at least the one-sided constant, "
          "which the proof of Lemma 2 admits), u_ss lies in U_bar and the terminal conditions hold, so "
          "Lemma 2 and Theorem 1 apply.\n")
    else:
        w("\nNOT CERTIFIED: the guarantee of Lemma 2 / Theorem 1 does not hold for this scenario as written "
          "(see the '!' lines above). A run may still behave well, but nothing proves it.\n")


def _load(path):
    from tubempc.problem.scenario import ScenarioError, load
    try:
        return load(path)
    except ScenarioError as exc:
        raise UserError(str(exc)) from None


def _design(scn):
    from tubempc.agents.tube import DesignError, design
    try:
        return design(scn)
    except DesignError as exc:
        raise UserError(f"{scn.path}: {exc}") from None


def runnable_design(scn):
    """A design that `sim`/`run` can execute: every agent has a terminal set (eta > 0), which
    needs u_ss inside U_bar and x_des inside the tightened workspace."""
    d = _design(scn)
    for a in d.agents.values():
        if a.terminal.eta <= 0:
            raise UserError(f"{scn.path}: agent {a.id}: no terminal set exists ({a.terminal.limited_by}); "
                            "run `tubempc design` for details")
    return d


def cmd_design(args) -> int:
    import time
    t0 = time.perf_counter()
    scn = _load(args.scenario)
    d = _design(scn)
    if args.json:
        json.dump(d.to_json(), sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print_design(d)
        sys.stdout.write(f"\n(design took {time.perf_counter() - t0:.2f} s)\n")
    return 0


def _observer(args, scn, d, out_dir, recording_id=None):
    """The Rerun observer of --rerun; one recording per run (its id is the run name)."""
    if args.rerun == "off":
        return None  # and rerun is never imported
    from tubempc.plant.rerun_log import RerunObserver, parse_mode
    try:
        mode, url = parse_mode(args.rerun)
    except ValueError as exc:
        raise UserError(f"--rerun: {exc}") from None
    if mode == "off":
        return None
    return RerunObserver(scn, d, mode, out_dir, url=url, recording_id=recording_id)


def _out_dir(path):
    """Create the output directory now, so a bad --out fails before the run, in one line."""
    from pathlib import Path
    try:
        Path(path).mkdir(parents=True, exist_ok=True)
        probe = Path(path) / ".tubempc-write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise UserError(f"--out: cannot write to '{path}': {exc.strerror}") from None
    return path


def cmd_sim(args) -> int:
    from tubempc.rerun_child import DeferredSave, wants_deferred_save
    # save mode: a child process, started first, imports Rerun and writes run.rrd while this one runs
    child = DeferredSave() if wants_deferred_save(args.rerun) else None
    try:
        from tubempc.agents.controller import InfeasibleStart
        from tubempc.plant.world import WorldError
        from tubempc import sim
        scn = _load(args.scenario)
        d = runnable_design(scn)
        _out_dir(args.out)
        obs = child.begin(scn, d, args.out) if child else _observer(args, scn, d, args.out)
    except BaseException:
        if child:
            child.abandon()
        raise
    try:
        summary = sim.run(scn, d, args.out, observer=obs, solver=args.solver)
    except InfeasibleStart as exc:
        raise UserError(str(exc)) from None
    except WorldError as exc:
        raise RunFailure(str(exc)) from None
    finally:
        if obs:
            obs.close()
    print_summary(summary, args.out)
    return 0


def print_summary(s: dict, out_dir) -> None:
    r = s["run"]
    print(f"{r['mode']}: {r['steps']} steps, {r['sim_time_s']:.2f} s simulated in {r['wall_time_s']:.2f} s; "
          f"certified: {'yes' if r['certified'] else 'NO'}; fallbacks {r['fallbacks']}, late plans "
          f"{r['late_plans']}, missed commands {r['missed_commands']}, rejected messages {r['rejected_messages']}")
    print(f"{'agent':>5} {'final |e|':>10} {'max |x-xbar|':>13} {'z_tilde':>8} {'min dist':>9} {'max dist':>9} "
          f"{'limit':>6} {'solve p50':>10} {'p95':>9}")
    for i, a in s["agents"].items():
        print(f"{i:>5} {a['final_error']:>10.4f} {a['max_tube_deviation']:>13.4f} {a['tube_radius']:>8.4f} "
              f"{_fmt(a['min_neighbour_distance']):>9} {_fmt(a['max_neighbour_distance']):>9} "
              f"{a['distance_limit']:>6.3g} {1e3 * (a['solve_time_median_s'] or 0):>8.3f}ms "
              f"{1e3 * (a['solve_time_p95_s'] or 0):>7.3f}ms")
    from pathlib import Path
    files = [f for f in ("trajectory.csv", "solves.csv", "summary.json", "run.rrd") if (Path(out_dir) / f).exists()]
    print(f"written to {out_dir}/ ({', '.join(files)})")


def cmd_report(args) -> int:
    from tubempc.plant.report import ReportError, write_report
    try:
        paths = write_report(args.dir)
    except ReportError as exc:
        raise UserError(str(exc)) from None
    print(f"wrote {len(paths)} files to {paths[0].parent}/")
    return 0


class RunFailure(Exception):
    """A run that started but could not finish; exit code 1."""


def _setup_process(verbose: bool) -> None:
    """Logging, and signals that stop the process at its next wait (so every Zenoh session is
    closed) instead of raising wherever the interpreter happens to be; a second signal forces."""
    import logging
    import signal
    from tubempc.net import STOP
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING,
                        format="%(relativeCreated)6.0f ms  %(message)s" if verbose else "%(message)s")

    def stop(signum, frame):
        if STOP.is_set():
            raise KeyboardInterrupt
        STOP.set()
    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)


def _run_name(args) -> str:
    from tubempc.protocol.keys import validate_run_name
    try:
        return validate_run_name(args.run)
    except ValueError as exc:
        raise UserError(f"--run: {exc}") from None


def cmd_agent(args) -> int:
    from tubempc.agents.process import AgentFailure, main as agent_main, parse_ids
    from tubempc.net import NetError
    _setup_process(args.verbose)
    scn = _load(args.scenario)
    try:
        ids = parse_ids(args.id)
    except ValueError as exc:
        raise UserError(f"--id: {exc}") from None
    try:
        agent_main(scn, ids, _run_name(args), args.listen, args.connect, args.zenoh_config, args.mode,
                   args.solver, args.join_timeout)
    except NetError as exc:
        raise UserError(str(exc)) from None
    except AgentFailure as exc:
        raise RunFailure(str(exc)) from None
    return 0


def cmd_plant(args) -> int:
    import time
    from tubempc.plant.process import PlantFailure, PlantProcess
    from tubempc.plant.world import WorldError
    from tubempc.net import NetError, config, open_session
    from tubempc.sim import Progress
    _setup_process(args.verbose)
    scn = _load(args.scenario)
    run = _run_name(args)
    d = runnable_design(scn)
    _out_dir(args.out)
    try:
        session = open_session(config(args.listen, args.connect, args.zenoh_config, args.mode))
    except NetError as exc:
        raise UserError(str(exc)) from None
    obs = plant = None
    t_launch = time.monotonic()

    def record(status: str, reason: str = "", loop=None) -> dict:
        """summary.json, however the run ends: what was recorded survives."""
        return plant.rec.write(args.out, {
            "wall_time_s": loop if loop is not None else time.monotonic() - t_launch,
            "mode": f"plant-{args.clock}", "run": run,
            "first_solve_after_start_s": (plant.first_solve_at - t_launch) if plant.first_solve_at else None,
            "first_solve_monotonic_s": plant.first_solve_at,  # CLOCK_MONOTONIC: comparable across processes
            **plant.session.run_info()}, status, reason)
    try:
        obs = _observer(args, scn, d, args.out, recording_id=run)
        plant = PlantProcess(scn, d, run, session, args.clock, obs, args.join_timeout)
        progress = Progress(plant.world.ticks, f"plant ({args.clock})")
        loop = plant.run(progress, args.out)
        progress.close()
        summary = record("completed", loop=loop)
    except (PlantFailure, WorldError) as exc:
        if plant:
            plant.abort(str(exc))
            if plant.started:
                record("failed", str(exc))
        raise RunFailure(str(exc)) from None
    except KeyboardInterrupt:  # also Stopped, from a signal
        if plant:
            plant.abort("the plant was interrupted")
            if plant.started:
                record("aborted", "the plant was interrupted")
        raise
    finally:
        if obs:
            obs.close()
        if plant:
            plant.close()
        session.close()
    if not args.quiet:
        print_summary(summary, args.out)
    return 0


def cmd_run(args) -> int:
    from tubempc.launcher import LaunchFailure, launch
    scn = _load(args.scenario)
    runnable_design(scn)  # fail here, once, rather than in every child
    _out_dir(args.out)
    try:
        summary = launch(args.scenario, scn, args.out, clock=args.clock, rerun=args.rerun, solver=args.solver,
                         run=args.run, verbose=args.verbose, per_process=args.agents_per_process)
    except LaunchFailure as exc:
        raise RunFailure(str(exc)) from None
    print_summary(summary, args.out)
    return 0


def cmd_generate(args) -> int:
    from pathlib import Path
    from tubempc.generate import GenerateError, generate, to_toml
    try:
        doc, scn, d = generate(args.seed, args.agents, args.family, args.graph, args.duration)
    except GenerateError as exc:
        raise UserError(str(exc)) from None
    family = args.family or "random family"
    text = to_toml(doc, f"Generated by `tubempc generate --seed {args.seed} --agents {args.agents}"
                        + (f" --family {args.family}" if args.family else "") + f" --graph {args.graph}`"
                        f" ({family}); certified by `tubempc design`.")
    try:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    except OSError as exc:
        raise UserError(f"--out: cannot write '{args.out}': {exc.strerror}") from None
    print(f"wrote {args.out}: {len(scn.agents)} agents, neighbours "
          + ", ".join(f"{i}: {list(nb)}" for i, nb in scn.graph.items()) + "; certified")
    return 0


def _net_args(p) -> None:
    p.add_argument("--quiet", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--run", default="default", help="run name: the root of every key (default: %(default)s)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="e.g. tcp/0.0.0.0:7447")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="repeatable")
    p.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh JSON5 config (else $ZENOH_CONFIG)")
    p.add_argument("--mode", choices=("peer", "client"), default=None, help="Zenoh session mode")
    p.add_argument("-v", "--verbose", action="store_true")


def parser() -> argparse.ArgumentParser:
    from tubempc.problem.scenario import SOLVERS
    from tubempc.protocol.agent_session import JOIN_TIMEOUT
    ap = argparse.ArgumentParser(prog="tubempc", description="Decentralized tube-based MPC (Nikou & Dimarogonas)")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("design", help="certified tube design of a scenario")
    p.add_argument("scenario")
    p.add_argument("--json", action="store_true")
    p.set_defaults(fn=cmd_design)
    p = sub.add_parser("generate", help="a random certified scenario of the shipped model families")
    p.add_argument("--seed", type=int, required=True)
    p.add_argument("--agents", type=int, default=3)
    p.add_argument("--family", default=None,
                   help="paper_family|damped_integrator|single_integrator|mixed (default: drawn)")
    p.add_argument("--graph", default="random", choices=("random", "cycle"))
    p.add_argument("--duration", type=float, default=5.0)
    p.add_argument("--out", required=True)
    p.set_defaults(fn=cmd_generate)
    p = sub.add_parser("sim", help="closed loop in one process")
    p.add_argument("scenario")
    p.add_argument("--out", default="out/sim")
    p.add_argument("--rerun", default="auto", help="auto|spawn|connect[=URL]|serve|save|off")
    p.add_argument("--solver", default=None, choices=SOLVERS, help="override the scenario's solver")
    p.set_defaults(fn=cmd_sim)
    p = sub.add_parser("report", help="PNG figures and report.md from a run directory")
    p.add_argument("dir")
    p.set_defaults(fn=cmd_report)
    p = sub.add_parser("agent", help="one agent as a standalone Zenoh process")
    p.add_argument("--scenario", required=True)
    p.add_argument("--id", required=True, help="agent id(s) hosted by this process: 3, 1-25 or 1,4,7-9")
    p.add_argument("--solver", default=None, choices=SOLVERS)
    p.add_argument("--join-timeout", type=float, default=JOIN_TIMEOUT, help="seconds to wait for the plant and peers")
    _net_args(p)
    p.set_defaults(fn=cmd_agent)
    p = sub.add_parser("plant", help="the world: time, disturbances, records and Rerun logs")
    p.add_argument("--scenario", required=True)
    p.add_argument("--out", default="out/run")
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--rerun", default="auto", help="auto|spawn|connect[=URL]|serve|save|off")
    p.add_argument("--join-timeout", type=float, default=JOIN_TIMEOUT, help="seconds to wait for every agent")
    _net_args(p)
    p.set_defaults(fn=cmd_plant)
    p = sub.add_parser("run", help="the plant and one process per agent on this machine (localhost peers)")
    p.add_argument("scenario")
    p.add_argument("--out", default="out/run")
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--rerun", default="auto", help="auto|spawn|connect[=URL]|serve|save|off")
    p.add_argument("--solver", default=None, choices=SOLVERS)
    p.add_argument("--run", default=None, help="run name (default: a fresh unique one)")
    p.add_argument("--agents-per-process", type=int, default=1, metavar="K", help="host K agents per process")
    p.add_argument("-v", "--verbose", action="store_true")
    p.set_defaults(fn=cmd_run)
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = parser()
    args = ap.parse_args(argv)
    try:
        return args.fn(args)
    except UserError as exc:
        print(f"tubempc {args.cmd}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except RunFailure as exc:
        print(f"tubempc {args.cmd}: failed: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"tubempc {args.cmd}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `tubempc design --json | head`
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
