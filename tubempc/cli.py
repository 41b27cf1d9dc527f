"""The `tubempc` command line: design, generate, sim, run, agent, plant, report, secure, router.

Every user error is one line on stderr and exit code 2, never a traceback.
"""
from __future__ import annotations

import argparse
import json
import sys

EXIT_USAGE = 2


class UserError(Exception):
    """A problem the user can fix; printed as one line."""


def summary_text(summary, out_dir) -> str:
    from tubempc.plant.recorder import summary_text as text
    return text(summary, out_dir)


def _load(path):
    from tubempc.problem.scenario import ScenarioError, load
    try:
        return load(path)
    except ScenarioError as exc:
        raise UserError(str(exc)) from None


def _design(scn):
    from tubempc.problem.tube import DesignError, design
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
        sys.stdout.write(d.text())
        sys.stdout.write(f"\n(design took {time.perf_counter() - t0:.2f} s)\n")
    return 0


def _observer(args, scn, d, out_dir, recording_id=None):
    """The Rerun observer of --rerun; one recording per run (its id is the run name)."""
    if args.rerun == "off":
        return None  # and rerun is never imported
    from tubempc.plant.rerun_child import mute_file_sink_log, wants_deferred_save
    if wants_deferred_save(args.rerun):  # the file is the only sink: its failure is an OSError, not Rust's lines
        mute_file_sink_log()
    from tubempc.plant.rerun_log import RerunObserver, parse_mode
    try:
        mode, url = parse_mode(args.rerun)
    except ValueError as exc:
        raise UserError(f"--rerun: {exc}") from None
    if mode == "off":
        return None
    return RerunObserver(scn, d, mode, out_dir, url=url, recording_id=recording_id)


OUT_LOCK_FD_ENV = "TUBEMPC_OUT_LOCK_FD"  # `run` hands its lock of --out to its plant (the same open file)
_out_lock: list[int] = []  # the lock of --out, held until the process ends


def _out_dir(path):
    """Create the output directory now, so a bad --out fails before the run, in one line; and lock it (B7):
    a second run into the same directory is refused by name before it writes anything."""
    from pathlib import Path
    try:
        Path(path).mkdir(parents=True, exist_ok=True)
        probe = Path(path) / ".tubempc-write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise UserError(f"--out: cannot write to '{path}': {exc.strerror}") from None
    _lock_out(Path(path))
    return path


def _lock_out(path) -> int:
    """An exclusive flock on <out>/.tubempc.lock for the life of this process (or the one inherited from the
    `tubempc run` that started this plant: the same open file, checked by its inode)."""
    import fcntl
    import os
    lock = path / ".tubempc.lock"
    try:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    except OSError as exc:
        raise UserError(f"--out: cannot create '{lock}': {exc.strerror}") from None
    inherited = os.environ.get(OUT_LOCK_FD_ENV, "")
    if inherited.isdigit():
        try:
            mine, theirs = os.fstat(fd), os.fstat(int(inherited))
            if (mine.st_dev, mine.st_ino) == (theirs.st_dev, theirs.st_ino):
                os.close(fd)
                fd = int(inherited)
        except OSError:
            pass
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        raise UserError(f"--out: '{path}' is in use by another run (it holds {lock}); wait for it or choose "
                        "another --out") from None
    _out_lock.append(fd)
    return fd


def _check_rerun(mode: str) -> None:
    """--rerun refused up front, in one line (the children would fail later, in several)."""
    import re  # the mode's name only: parse_mode (plant.rerun_log) imports Rerun, 2 s; the plant checks the URL
    if not re.fullmatch(r"(auto|spawn|serve|save|off|connect)|connect\s*=\s*\S+", (mode or "").strip(), re.I):
        raise UserError(f"--rerun: invalid mode {mode!r}: expected auto|spawn|connect[=URL]|serve|save|off")


def cmd_sim(args) -> int:
    from tubempc.plant.rerun_child import DeferredSave, wants_deferred_save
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
    except OSError as exc:
        raise RunFailure(_write_failed(exc, args.out)) from None
    finally:
        recording = _close_observer(obs)  # during a failure, that failure's line is the one said
    sys.stdout.write(summary_text(summary, args.out))
    if recording:
        raise RunFailure(f"{recording}; trajectory.csv, solves.csv and summary.json are written")
    return 0


def _close_observer(obs) -> str | None:
    """Close the Rerun observer; a run.rrd that could not be written (a full disk) is one line, not a traceback."""
    if not obs:
        return None
    try:
        obs.close()
    except OSError as exc:
        import errno
        what = "no space left on the device" if exc.errno in (errno.ENOSPC, errno.EDQUOT) else exc.strerror
        return f"cannot write the recording '{exc.filename}': {what}; it is incomplete"
    return None


def _write_failed(exc: OSError, out, summary: bool = True) -> str:
    """One line for a write that failed (ENOSPC: a full disk, B6), naming the path; what was written is kept.
    With `summary`, a short summary.json is tried (the run's own was not reached), and the line says if it fit."""
    import errno
    import json as _json
    from pathlib import Path
    where = exc.filename or out
    what = "no space left on the device" if exc.errno in (errno.ENOSPC, errno.EDQUOT) else exc.strerror or str(exc)
    line = f"cannot write to '{where}': {what}; what was written to {out}/ is kept"
    if summary:
        try:
            (Path(out) / "summary.json").write_text(_json.dumps({"run": {"status": "failed", "reason": line}}))
            line += " (summary.json says so)"
        except OSError:
            (Path(out) / "summary.json").unlink(missing_ok=True)  # not an empty or cut summary
            line += f"; {out}/summary.json could not be written either"
    return line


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


SWITCH_INTERVAL_S = 0.0005
_stop_signal: list[int] = []  # the signal that stopped this process (its exit code is 128 + it)


def _interrupted_code(exc: KeyboardInterrupt) -> tuple[int, str]:
    """128 + the signal (130 SIGINT, 143 SIGTERM, 129 SIGHUP) and its name."""
    import signal
    signum = getattr(exc, "signum", None) or (_stop_signal[0] if _stop_signal else signal.SIGINT)
    return 128 + int(signum), signal.Signals(signum).name


def _setup_process(verbose: bool) -> None:
    """Logging (tubempc/logs.py: written behind the process), and signals that stop the process at its next wait
    (so every Zenoh session is closed) instead of raising wherever the interpreter happens to be; a second signal
    forces."""
    import logging
    import signal
    from tubempc.logs import BehindLog
    from tubempc.protocol.net import STOP
    handler = BehindLog(sys.stderr)
    handler.setFormatter(logging.Formatter("%(relativeCreated)6.0f ms  %(message)s" if verbose else "%(message)s"))
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, handlers=[handler])

    def stop(signum, frame):
        if STOP.is_set():
            raise KeyboardInterrupt
        _stop_signal[:] = [signum]
        STOP.set()
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):  # SIGTERM and SIGHUP act like SIGINT (B8)
        signal.signal(sig, stop)
    import faulthandler
    try:  # a stuck process tells where: `kill -USR1 PID` (to fd 2: sys.stderr may be a test's capture)
        faulthandler.register(signal.SIGUSR1, file=sys.__stderr__, all_threads=True)
    except (AttributeError, OSError, ValueError):  # no stderr to write to (io.UnsupportedOperation is an OSError)
        pass
    # a Zenoh callback thread waits for the GIL up to this long while the main thread computes: 5 ms by default,
    # half a 10 ms feedback tick
    sys.setswitchinterval(SWITCH_INTERVAL_S)


def _run_name(args) -> str:
    from tubempc.protocol.keys import validate_run_name
    try:
        return validate_run_name(args.run)
    except ValueError as exc:
        raise UserError(f"--run: {exc}") from None


def _zenoh_config(args, name: str) -> str | None:
    """The Zenoh config file of this process: DIR/<name>.json5 with --secure (checked, tls/ endpoints only),
    else --zenoh-config (or $ZENOH_CONFIG, read by tubempc.protocol.net.config)."""
    if not getattr(args, "secure", None):
        return args.zenoh_config
    from tubempc.secure import SecureError, check_endpoints, config_path
    if args.zenoh_config:
        raise UserError("--secure and --zenoh-config exclude each other")
    try:
        check_endpoints(args.listen, "--listen")
        check_endpoints(args.connect, "--connect")
        return str(config_path(args.secure, name))
    except SecureError as exc:
        raise UserError(str(exc)) from None


def _watch_denials(args, counted_in: str = ""):
    """With --secure: the ACL's denials as warning lines on stderr, counted (tubempc.secure.watch_denials)."""
    if not getattr(args, "secure", None):
        return None
    import logging
    import time
    from tubempc.secure import watch_denials
    t0 = time.monotonic()
    return watch_denials(logging.getLogger("tubempc.acl"), lambda: time.monotonic() - t0, counted_in)


def cmd_agent(args) -> int:
    from tubempc.agents.process import AgentFailure, main as agent_main, parse_ids
    from tubempc.protocol.net import NetError
    from tubempc.secure import process_name
    _setup_process(args.verbose)
    scn = _load(args.scenario)
    try:
        ids = parse_ids(args.id)
    except ValueError as exc:
        raise UserError(f"--id: {exc}") from None
    zenoh_config = _zenoh_config(args, process_name(ids))
    unknown = [i for i in ids if i not in scn.ids]
    if unknown:
        raise UserError(f"--id: agent {unknown[0]} is not in {scn.path} (ids: {list(scn.ids)})")
    _watch_denials(args)
    try:
        agent_main(scn, ids, _run_name(args), args.listen, args.connect, zenoh_config, args.mode,
                   args.solver, args.join_timeout, args.solve_in, args.rt_priority)
    except NetError as exc:
        raise UserError(str(exc)) from None
    except AgentFailure as exc:
        raise RunFailure(str(exc)) from None
    return 0


def cmd_build(args) -> int:
    """Design, build and compile everything the named agents need into the cache, then return."""
    import time
    from tubempc.agents import codegen
    from tubempc.agents.controller import AgentController
    from tubempc.agents.ocp import COMPILED
    from tubempc.agents.process import parse_ids
    from tubempc.problem.tube import DesignError, design_agent_cached
    t0 = time.perf_counter()
    scn = _load(args.scenario)
    try:
        ids = parse_ids(args.id) if args.id else list(scn.ids)
    except ValueError as exc:
        raise UserError(f"--id: {exc}") from None
    unknown = sorted(set(ids) - set(scn.ids))
    if unknown:
        raise UserError(f"--id: agent(s) {unknown} not in {scn.path} (ids: {list(scn.ids)})")
    solver = args.solver or scn.solver
    compiled = solver in COMPILED
    for k, i in enumerate(ids, 1):  # the agent process's own path (agents/process.py build_session)
        try:
            d = design_agent_cached(scn, scn.agent(i), scn.graph[i])
        except DesignError as exc:
            raise UserError(f"{scn.path}: {exc}") from None
        try:
            AgentController(scn, d, {j: d.z_tilde for j in d.neighbours}, "sqpmethod-c" if compiled else solver)
        except RuntimeError as exc:  # no C compiler
            raise UserError(str(exc)) from None
        print(f"[{k}/{len(ids)}] agent {i}: designed and built ({time.perf_counter() - t0:.1f} s)", flush=True)
    libs = codegen.pending()
    if not compiled:
        print(f"solver {solver}: nothing to compile")
    elif libs:
        print(f"compiling {len(libs)} libraries in {codegen._lib_dir()}", flush=True)
        done: set = set()
        while len(done) < len(libs):
            for lib in libs:
                if lib.path in done:
                    continue
                if not lib.ready() and not lib.error and not lib.started and not codegen.held(lib.lock) \
                        and not lib.take_over():  # another process's compiler died without it: compiled here
                    lib.error = lib.error or "the compiler of another process gave up"
                if lib.ready() or lib.error:
                    if lib.error:
                        raise UserError(f"{lib.path.name}: {lib.error}")
                    done.add(lib.path)
                    print(f"  [{len(done)}/{len(libs)}] {lib.path.name} ({time.perf_counter() - t0:.1f} s)", flush=True)
            time.sleep(0.05)
    print(f"ready: {len(ids)} agent(s) of {scn.path} in {time.perf_counter() - t0:.1f} s")
    return 0


def cmd_plant(args) -> int:
    import time
    from tubempc.plant.process import PlantFailure, PlantProcess
    from tubempc.plant.world import WorldError
    from tubempc.protocol.net import NetError, config, normal_priority, open_session, set_rt_priority
    from tubempc.status import Status, plant_fields
    _setup_process(args.verbose)
    scn = _load(args.scenario)
    run = _run_name(args)
    zenoh_config = _zenoh_config(args, "plant")
    d = runnable_design(scn)
    _out_dir(args.out)
    acl = _watch_denials(args, "summary.json's acl_denied")
    try:
        set_rt_priority(args.rt_priority)  # the plant's loop and Zenoh's threads
        session = open_session(config(args.listen, args.connect, zenoh_config, args.mode))
    except NetError as exc:
        raise UserError(str(exc)) from None
    obs = plant = progress = None
    t_launch = time.monotonic()

    def record(status: str, reason: str = "", loop=None) -> dict:
        """summary.json, however the run ends: what was recorded survives."""
        return plant.rec.write(args.out, {
            "wall_time_s": loop if loop is not None else time.monotonic() - t_launch,
            "mode": f"plant-{args.clock}", "run": run,
            "first_solve_after_start_s": (plant.first_solve_at - t_launch) if plant.first_solve_at else None,
            "first_solve_monotonic_s": plant.first_solve_at,  # CLOCK_MONOTONIC: comparable across processes
            **plant.session.run_info(), **({"acl_denied": acl.summary()} if acl else {})}, status, reason)
    try:
        with normal_priority():  # Rerun's threads are not on the feedback path
            obs = _observer(args, scn, d, args.out, recording_id=run)
        plant = PlantProcess(scn, d, run, session, args.clock, obs, args.join_timeout)
        progress = Status(plant.world.ticks, f"plant ({args.clock})", plant_fields(plant))
        loop = plant.run(progress, args.out)
        summary = record("completed", loop=loop)
    except (PlantFailure, WorldError) as exc:
        if plant:
            plant.abort(str(exc))
            if plant.started:
                record("failed", str(exc))
        raise RunFailure(str(exc)) from None
    except OSError as exc:  # a full disk (B6), or --out gone: what was written is kept
        reason = _write_failed(exc, args.out, summary=False)
        if plant:
            plant.abort(reason)
            try:
                record("failed", reason)
                reason += "; summary.json written"
            except OSError:
                reason += f"; {args.out}/summary.json could not be written"
        raise RunFailure(reason) from None
    except KeyboardInterrupt:  # also Stopped, from a signal
        if plant:
            plant.abort("the plant was interrupted")
            if plant.started:
                record("aborted", "the plant was interrupted")
        raise
    finally:
        if progress:
            progress.close()  # the status line goes before any message or summary
        recording = _close_observer(obs)
        if plant:
            plant.close()
        session.close()
    if not args.quiet:
        sys.stdout.write(summary_text(summary, args.out) + _denied_text(summary))
    if recording:
        raise RunFailure(f"{recording}; trajectory.csv, solves.csv and summary.json are written")
    return 0


def _denied_text(summary: dict) -> str:
    """A secured run's last line: how many messages the plant's ACL denied (none: nothing)."""
    d = summary.get("run", {}).get("acl_denied") or {}
    return f"the plant's ACL denied {d['total']} message(s) of {len(d['kinds'])} kind(s): summary.json's " \
           "acl_denied\n" if d.get("total") else ""


def _per_process(text: str) -> int | str:
    """An argparse type: `auto`, or an int as positive_int takes it."""
    if text == "auto":
        return text
    try:
        int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer or auto, got {text!r}") from None
    return positive_int(text)


def cmd_run(args) -> int:
    import os
    from tubempc.launcher import LaunchFailure, auto_per_process, groups, launch
    if args.run is not None:
        _run_name(args)  # as `sim` and the children check it, but up front
    _check_rerun(args.rerun)
    scn = _load(args.scenario)
    if args.agents_per_process == "auto":
        args.agents_per_process = auto_per_process(len(scn.ids), os.cpu_count())
        print(f"tubempc run: --agents-per-process auto: {args.agents_per_process} agent(s) per process, "
              f"{len(groups(scn.ids, args.agents_per_process))} agent process(es) on {os.cpu_count()} cores",
              file=sys.stderr)
    runnable_design(scn)  # fail here, once, rather than in every child
    from tubempc.protocol.net import NetError, check_rt_priority
    try:
        check_rt_priority(args.rt_priority)
    except NetError as exc:
        raise UserError(str(exc)) from None
    if args.secure:
        from tubempc.secure import SecureError, config_path, process_name
        try:
            for name in ["plant", *(process_name(g) for g in groups(scn.ids, args.agents_per_process))]:
                config_path(args.secure, name)
        except SecureError as exc:
            raise UserError(str(exc)) from None
    _out_dir(args.out)
    try:
        summary = launch(args.scenario, scn, args.out, clock=args.clock, rerun=args.rerun, solver=args.solver,
                         run=args.run, verbose=args.verbose, per_process=args.agents_per_process,
                         secure=args.secure, solve_in=args.solve_in, rt_priority=args.rt_priority,
                         out_lock=_out_lock[-1])
    except LaunchFailure as exc:
        raise RunFailure(str(exc)) from None
    sys.stdout.write(summary_text(summary, args.out) + _denied_text(summary))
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


def cmd_secure(args) -> int:
    from tubempc.secure import SecureError, write
    scn = _load(args.scenario)
    groups = []
    if args.agents_per_process is not None:
        from tubempc.launcher import groups as chunks
        if args.agents_per_process < 1:
            raise UserError("--agents-per-process: must be at least 1")
        groups += chunks(scn.ids, args.agents_per_process)
    if args.group:
        from tubempc.agents.process import parse_ids
        try:
            groups += [parse_ids(g) for g in args.group]
        except ValueError as exc:
            raise UserError(f"--group: {exc}") from None
    try:
        paths = write(scn, args.out, hosts=args.host, run=args.run, days=args.days, groups=groups)
    except (SecureError, ValueError) as exc:
        raise UserError(str(exc)) from None
    print(f"wrote a CA (ca.pem, ca.key), a certificate per process and {len(paths)} Zenoh configs to {args.out}/: "
          + ", ".join(p.name for p in paths))
    print(f"every process runs with --secure {args.out} on tls/ endpoints; keep ca.key off the hosts, and give "
          "each host only its own <name>.json5 (it embeds that process's private key)")
    return 0


def cmd_router(args) -> int:
    """A Zenoh router in this process (a stand-in for zenohd), until SIGINT/SIGTERM."""
    from tubempc.protocol.net import STOP, NetError, config, open_session
    _setup_process(args.verbose)
    zenoh_config = _zenoh_config(args, "router")
    _watch_denials(args)
    try:
        session = open_session(config(args.listen, args.connect, zenoh_config, "router"))
    except NetError as exc:
        raise UserError(str(exc)) from None
    try:
        print(f"router {session.info.zid()} listening on {', '.join(args.listen) or 'the configured endpoints'}"
              + (f" (secured by {args.secure})" if args.secure else ""), flush=True)
        while not STOP.wait(0.5):
            pass
    finally:
        session.close()
    return 0


def _net_args(p, run: bool = True) -> None:
    if run:
        p.add_argument("--quiet", action="store_true", help=argparse.SUPPRESS)
        p.add_argument("--run", default="default", help="run name: the root of every key (default: %(default)s)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="e.g. tcp/0.0.0.0:7447")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="repeatable")
    p.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh JSON5 config (else $ZENOH_CONFIG)")
    p.add_argument("--secure", metavar="DIR", help="the TLS + mTLS + ACL config of this process in DIR, written "
                   "by `tubempc secure` (tls/ endpoints only)")
    if run:
        p.add_argument("--mode", choices=("peer", "client"), default=None, help="Zenoh session mode")
    p.add_argument("-v", "--verbose", action="store_true")


def positive_int(text: str) -> int:
    """An argparse type: an int >= 1 (argparse then exits 2 with one line)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if not 1 <= v <= 10**6:
        raise argparse.ArgumentTypeError(f"must be between 1 and 1000000, got {v}")
    return v


def positive_seconds(text: str) -> float:
    """An argparse type: a finite number of seconds > 0 (nan, inf and -5 refused)."""
    import math
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(v) or v <= 0 or v > 10**6:
        raise argparse.ArgumentTypeError(f"must be a finite number of seconds > 0 (at most 1e6), got {text}")
    return v


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (the usage is one --help away), exit 2."""

    def error(self, message):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def parser() -> argparse.ArgumentParser:
    from tubempc.problem.scenario import SOLVERS
    from tubempc.protocol.rules import JOIN_TIMEOUT
    ap = OneLineParser(prog="tubempc", description="Decentralized tube-based MPC (Nikou & Dimarogonas)")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("design", help="certified tube design of a scenario")
    p.add_argument("scenario")
    p.add_argument("--json", action="store_true")
    p.set_defaults(fn=cmd_design)
    p = sub.add_parser("generate", help="a random certified scenario of the shipped model families")
    p.add_argument("--seed", type=int, required=True)
    p.add_argument("--agents", type=positive_int, default=3)
    p.add_argument("--family", default=None,
                   help="paper_family|damped_integrator|single_integrator|mixed (default: drawn)")
    p.add_argument("--graph", default="random", choices=("random", "cycle"))
    p.add_argument("--duration", type=positive_seconds, default=5.0)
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
    p.add_argument("--solve-in", default="worker", choices=("worker", "inline"),
                   help="where the solves run: a forked solver process per agent process (default), or inline in it")
    p.add_argument("--join-timeout", type=positive_seconds, default=JOIN_TIMEOUT,
                   help="seconds to wait for the plant and peers")
    p.add_argument("--rt-priority", type=int, default=None, metavar="P",
                   help="SCHED_FIFO at P (1-99) for the feedback path (main thread, Zenoh's threads); solvers stay SCHED_OTHER")
    _net_args(p)
    p.set_defaults(fn=cmd_agent)
    p = sub.add_parser("build", help="design, build and compile what the named agents need into the cache")
    p.add_argument("scenario")
    p.add_argument("--id", default=None, help="agent ids: 3, 1-25 or 1,4,7-9 (default: all)")
    p.add_argument("--solver", default=None, choices=SOLVERS, help="override the scenario's solver")
    p.set_defaults(fn=cmd_build)
    p = sub.add_parser("plant", help="the world: time, disturbances, records and Rerun logs")
    p.add_argument("--scenario", required=True)
    p.add_argument("--out", default="out/run")
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--rerun", default="auto", help="auto|spawn|connect[=URL]|serve|save|off")
    p.add_argument("--join-timeout", type=positive_seconds, default=JOIN_TIMEOUT,
                   help="seconds to wait for every agent")
    p.add_argument("--rt-priority", type=int, default=None, metavar="P",
                   help="SCHED_FIFO at P (1-99) for the feedback path (main thread, Zenoh's threads); solvers stay SCHED_OTHER")
    _net_args(p)
    p.set_defaults(fn=cmd_plant)
    p = sub.add_parser("run", help="the plant and one process per agent on this machine (localhost peers)")
    p.add_argument("scenario")
    p.add_argument("--out", default="out/run")
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--rerun", default="auto", help="auto|spawn|connect[=URL]|serve|save|off")
    p.add_argument("--solver", default=None, choices=SOLVERS)
    p.add_argument("--run", default=None, help="run name (default: a fresh unique one)")
    p.add_argument("--agents-per-process", type=_per_process, default=1, metavar="K",
                   help="host K agents per process (default 1: one per agent, the deployment), or auto: about two "
                        "agent processes per core")
    p.add_argument("--solve-in", default="worker", choices=("worker", "inline"),
                   help="where the solves run: a forked solver process per agent process (default), or inline in it")
    p.add_argument("--secure", metavar="DIR", help="TLS + mTLS + ACL from `tubempc secure` (tls/ on loopback)")
    p.add_argument("--rt-priority", type=int, default=None, metavar="P",
                   help="SCHED_FIFO at P (1-99) for the feedback path (main thread, Zenoh's threads); solvers stay SCHED_OTHER")
    p.add_argument("-v", "--verbose", action="store_true")
    p.set_defaults(fn=cmd_run)
    p = sub.add_parser("secure", help="a CA, a certificate and a TLS + mTLS + ACL Zenoh config per process")
    p.add_argument("scenario")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--host", action="append", default=[], metavar="NAME",
                   help="a host name or address the processes are reached at (besides localhost); repeatable")
    p.add_argument("--run", default=None, help="allow only this run name in the ACL (default: any)")
    p.add_argument("--days", type=positive_int, default=365, help="certificate validity (default: %(default)s)")
    p.add_argument("--group", action="append", default=[], metavar="IDS",
                   help="agents hosted by one process (`agent --id IDS`, e.g. 1-25 or 1,4,7-9); repeatable")
    p.add_argument("--agents-per-process", type=positive_int, default=None, metavar="K",
                   help="the groups of `tubempc run --agents-per-process K`")
    p.set_defaults(fn=cmd_secure)
    p = sub.add_parser("router", help="a Zenoh router (a stand-in for zenohd) until interrupted")
    _net_args(p, run=False)
    p.set_defaults(fn=cmd_router)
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
    except KeyboardInterrupt as exc:
        return _interrupted(args, exc)
    except BrokenPipeError as exc:  # e.g. `tubempc design --json | head`
        if not _stdout_closed():  # another pipe (an agent's to its solver process): a failure, said as one
            print(f"tubempc {args.cmd}: failed: a pipe closed under it ({exc})", file=sys.stderr)
            return 1
        sys.stderr.close()
        return 0
    except Exception as exc:  # noqa: BLE001 - a forced stop inside a C extension's callback comes out wrapped
        ki = _interrupt_in(exc)
        if ki is None:
            raise
        return _interrupted(args, ki)


def _stdout_closed() -> bool:
    """stdout is a pipe (or socket) whose reader has gone, as after `| head`: poll says so (POLLERR, POLLHUP)."""
    import select
    try:
        p = select.poll()
        p.register(sys.stdout.fileno(), select.POLLOUT)
        return any(ev & (select.POLLERR | select.POLLHUP) for _, ev in p.poll(0))
    except (AttributeError, OSError, ValueError):  # no stdout, no file descriptor (a capture), no poll
        return False


def _interrupt_in(exc: BaseException) -> KeyboardInterrupt | None:
    """The KeyboardInterrupt an exception was raised from (a second signal raised inside, e.g., casadi's
    Python called from C surfaces as a SystemError whose cause it is), or None."""
    seen = 0
    while exc is not None and seen < 16:
        if isinstance(exc, KeyboardInterrupt):
            return exc
        exc, seen = exc.__cause__ or exc.__context__, seen + 1
    return None


def _interrupted(args, exc: KeyboardInterrupt) -> int:
    code, name = _interrupted_code(exc)
    print(f"tubempc {args.cmd}: interrupted by {name}" + ("; every process was stopped" if args.cmd == "run"
                                                          else ""), file=sys.stderr)
    return code


if __name__ == "__main__":
    sys.exit(main())
