"""Secured runs (issue 11): `tubempc secure`, then the plant and the agents with `--secure DIR` on tls/ endpoints,
held against intruders by TLS, mTLS and the access-control list that every peer (or the router) enforces.

Real processes and real Zenoh sessions on loopback, ports of their own. The intruders are Zenoh sessions of this
test process: (a) a plain-tcp outsider, (b) a TLS peer with a certificate from another CA, (c) an insider holding
agent 3's own certificate and config, and (c') the same insider with the ACL of its config switched off (it edited
its own file), which only the honest processes' ACL can stop. Every 20 ms each publishes `stop` and `abort`, forged
plans of agent 2 and forged states of every agent, copied from the newest genuine message it overhears (so they carry
the run's own steps and ticks and whatever else a genuine message carries). A witness (an honest peer with agent 1's
config, to which every intruder also connects) counts the forgeries that reach an honest peer. The same intruder
against an unsecured run stops it, so the checks here can fail.
"""
from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import zenoh

from tubempc.protocol.net import free_ports
from tubempc.problem.scenario import load
from tubempc.protocol import keys
from tubempc.protocol.codec import ProtocolError, decode, encode
from tubempc.protocol.messages import Announce, Control, Plan, States
from tubempc.protocol.actions import Publish, Query, Serve, Subscribe, Token, Watch
from tubempc.plant.session import PlantSession
from tubempc.secure import ACL_TARGET, MAX_KINDS, Denials, agent_name, process_name, roles

from harness.bus import RUN, Bus, short
from harness.bus import agent as session
from harness.cli import EXE, PAPER, reap, run_cli, start, stderr_of, wait_all
from harness.cluster import Cluster, scenario_file, wait_for_t
from harness.equal import assert_equals_sim

SCN = load(PAPER)
PERIOD = 0.02  # s between two volleys of an intruder


@pytest.fixture(scope="module")
def dirs(tmp_path_factory):
    """DIR from `tubempc secure` (also for processes of two agents), and OTHER: written again, so another CA."""
    base = tmp_path_factory.mktemp("secure")
    for name in ("dir", "other"):
        r = run_cli("secure", PAPER, "--out", base / name, "--agents-per-process", "2")
        assert r.returncode == 0, r.stderr
    return base / "dir", base / "other"


def zconf(path: Path | None = None, *, connect=(), listen=(), acl: bool = True) -> zenoh.Config:
    """A peer config: `path` (a secure config) or plain tcp; it retries every refused link for the whole test."""
    conf = zenoh.Config.from_file(str(path)) if path else zenoh.Config()
    if not acl:
        conf.insert_json5("access_control/enabled", "false")
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("connect/timeout_ms", "1")  # open at once, keep retrying in the background
    conf.insert_json5("connect/exit_on_failure", "false")
    conf.insert_json5("connect/retry", "{period_init_ms: 50, period_max_ms: 200, period_increase_factor: 2}")
    return conf


def links(s: zenoh.Session) -> int:
    """How many Zenoh sessions this one is linked to (peers and routers)."""
    return len(list(s.info.peers_zid())) + len(list(s.info.routers_zid()))


class Intruder:
    def __init__(self, name: str, conf: zenoh.Config, run: str, impostor: bool = False):
        """`impostor`: also pose as the plant and agent 2 for the whole run: their liveliness tokens, and an
        announcement of agent 2 far from where it is."""
        self.name, self.run = name, run
        self.s = zenoh.open(conf)
        if impostor:
            a2 = SCN.agent(2)
            far = encode(Announce(agent_id=2, x0=-a2.x0, radius=a2.radius, sensing_range=a2.sensing_range,
                                  z_tilde=0.3))
            self.s.declare_queryable(keys.announce(run, 2), lambda q: q.reply(keys.announce(run, 2), far))
            self.s.liveliness().declare_token(keys.plant_alive(run))
            self.s.liveliness().declare_token(keys.agent_alive(run, 2))
        self.heard: dict[str, object] = {}  # key -> newest genuine message overheard
        self.heard_state = threading.Event()
        self.forged: set[bytes] = set()
        self.sent = self.max_links = 0
        self.done = threading.Event()
        self.thread: threading.Thread | None = None
        for key in (keys.control(run), keys.plan(run, 2), keys.states(run)):
            self.s.declare_subscriber(key, self._hear)

    def _hear(self, sample) -> None:
        data = sample.payload.to_bytes()
        if data in self.forged:  # a session receives its own puts
            return
        try:
            msg = decode(data)
        except ProtocolError:
            return
        self.heard[str(sample.key_expr)] = msg
        if isinstance(msg, States):
            self.heard_state.set()

    def forgeries(self):
        run, h = self.run, self.heard
        ctl = h.get(keys.control(run)) or Control(kind="start", roster=SCN.ids)
        why = f"intruder {self.name}"  # so that no forgery is byte-equal to a genuine message
        out = [(keys.control(run), replace(ctl, kind="stop", reason=why)),
               (keys.control(run), replace(ctl, kind="abort", reason=why)),
               (keys.control(run), replace(ctl, kind="start", roster=ctl.roster[:-1], reason=why))]
        p = h.get(keys.plan(run, 2)) or Plan(agent_id=2, step=0, t=0.0, z_tilde=0.3,
                                             x_bar=np.zeros((SCN.N + 1, 2)), u_bar=np.zeros((SCN.N, 2)))
        out += [(keys.plan(run, 2), replace(p, x_bar=p.x_bar + 1.0)),
                (keys.plan(run, 2), replace(p, step=p.step + 1, t=p.t + SCN.delta, x_bar=p.x_bar + 1.0))]
        sts = h.get(keys.states(run)) or States(tick=0, t=0.0, x=np.zeros(2 * len(SCN.ids)))
        out += [(keys.states(run), replace(sts, x=sts.x + 0.5)),
                (keys.states(run), replace(sts, tick=sts.tick + 1, x=sts.x + 0.5))]
        return out

    def start(self, armed: threading.Event | None = None) -> None:
        """Publish a volley every PERIOD (once `armed` is set, if given) until stop()."""
        def loop():
            while not self.done.wait(PERIOD):
                self.max_links = max(self.max_links, links(self.s))
                if armed is not None and not armed.is_set():
                    continue
                for key, msg in self.forgeries():
                    data = encode(msg)
                    self.forged.add(data)
                    self.s.put(key, data)
                    self.sent += 1
        self.thread = threading.Thread(target=loop, daemon=True)
        self.thread.start()

    def stop(self) -> None:
        self.done.set()
        if self.thread:
            self.thread.join()
        self.s.close()


class Witness:
    """An honest peer (agent 1's config and ACL) that records every payload reaching it."""

    def __init__(self, conf: zenoh.Config, run: str):
        self.s = zenoh.open(conf)
        self.got: list[bytes] = []
        for key in (keys.control(run), keys.plan(run, 2), keys.states(run)):
            self.s.declare_subscriber(key, lambda sample: self.got.append(sample.payload.to_bytes()))

    def forged_received(self, intruders) -> int:
        forged = set().union(*(i.forged for i in intruders))
        return sum(1 for d in self.got if d in forged)


class SecureCluster(Cluster):
    """The plant and the agents by hand with --secure DIR: a tls/ mesh, or clients of a router at `router`."""

    def __init__(self, tmp: Path, secure: Path, router: str | None = None, **kw):
        super().__init__(tmp, **kw)
        self.secure, self.router = secure, router
        self.eps = {n: ep.replace("tcp/", "tls/", 1) for n, ep in self.eps.items()}

    def net(self, me) -> list[str]:
        args = ["--run", self.run, "--mode", "client", "--connect", self.router] if self.router else super().net(me)
        return args + ["--secure", str(self.secure)]


@pytest.fixture
def cleanup():
    """Everything a test opened, closed whatever happens: intruders, witnesses, clusters, processes."""
    things: list = []
    yield things
    for t in reversed(things):
        if isinstance(t, Cluster):
            t.kill()
        elif isinstance(t, subprocess.Popen):
            if t.poll() is None:
                os.killpg(t.pid, signal.SIGTERM)
                try:
                    t.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    pass
            reap([t])
        elif isinstance(t, Intruder):
            if not t.done.is_set():
                t.stop()
        else:
            t.s.close()


def intruders(dirs, run: str, targets: list[str], witness_ep: str | None, cleanup) -> list[Intruder]:
    """(a) to (c'), each linked (or trying to link) to every target and to the witness."""
    d, other = dirs
    tls = targets + ([witness_ep] if witness_ep else [])
    made = [Intruder("a: plain tcp", zconf(connect=[ep.replace("tls/", "tcp/", 1) for ep in tls]), run, True),
            Intruder("b: another CA", zconf(other / "agent-3.json5", connect=tls, acl=False), run, True),
            Intruder("c: agent 3's cert and config", zconf(d / "agent-3.json5", connect=tls), run, True),
            Intruder("c': agent 3's cert, ACL off", zconf(d / "agent-3.json5", connect=tls, acl=False), run, True)]
    cleanup.extend(made)
    return made


def wait_links(intruder: Intruder, n: int, timeout: float = 30) -> None:
    deadline = time.monotonic() + timeout
    while links(intruder.s) < n:
        assert time.monotonic() < deadline, f"{intruder.name}: fewer than {n} links"
        time.sleep(0.02)


def report(name: str, ins: list[Intruder], witness: Witness, summary: dict) -> None:
    """The figures of RELIABILITY.md (shown with pytest -s)."""
    print(f"\n{name}: rejected messages {summary['run']['rejected_messages']}; witness got "
          f"{witness.forged_received(ins)} forged of {sum(i.sent for i in ins)} sent "
          f"({len(witness.got)} genuine payloads)")
    for i in ins:
        print(f"  {i.name}: sent {i.sent}, links {i.max_links}")


def assert_held(c: Cluster, sim_out: Path, ins: list[Intruder], witness: Witness, summary: dict) -> None:
    assert_equals_sim(c.out, sim_out)
    assert summary["run"]["rejected_messages"] == 0  # no forgery even reached a process's decoder
    assert witness.forged_received(ins) == 0 and witness.got  # the witness heard the run, and no forgery
    assert all(i.sent > 0 for i in ins)
    outsiders, insiders = ins[:2], ins[2:]
    assert all(i.max_links == 0 for i in outsiders)  # refused at the TLS handshake
    assert all(i.max_links >= 1 for i in insiders)  # linked, so their forgeries were refused by the ACL


def test_secured_run_equals_sim_while_intruders_publish(tmp_path, dirs, short_paper, short_sim_out, cleanup):
    c = SecureCluster(tmp_path / "c", dirs[0], scenario=short_paper)
    cleanup.append(c)
    wep = f"tls/127.0.0.1:{free_ports(1)[0]}"
    witness = Witness(zconf(dirs[0] / "agent-1.json5", listen=[wep], connect=list(c.eps.values())), c.run)
    cleanup.append(witness)
    ins = intruders(dirs, c.run, list(c.eps.values()), wep, cleanup)
    for i in ins:
        i.start()
    for who in (1, 2, 3):
        c.start(who)
    for i in ins[2:]:  # the insiders are linked to the witness and every agent before the run can start
        wait_links(i, 4)
    c.start("plant")
    summary = c.wait()
    for i in ins:
        i.stop()
    report("secured peer mesh", ins, witness, summary)
    assert_held(c, short_sim_out, ins, witness, summary)
    assert all(i.max_links >= 5 for i in ins[2:])  # the plant, three agents, the witness
    denied = summary["run"]["acl_denied"]  # what the plant's own ACL dropped, seen by the operator
    print(f"  the plant's ACL denied {denied['total']} ({len(denied['kinds'])} kinds)")
    assert denied["ingress"] > 0 and {k["from"] for k in denied["kinds"]} == {"agent-3"}


def test_the_same_intruder_stops_an_unsecured_run(tmp_path, sim_out, cleanup):
    c = Cluster(tmp_path / "c")
    cleanup.append(c)
    intruder = Intruder("plain tcp", zconf(connect=list(c.eps.values())), c.run)
    cleanup.append(intruder)
    intruder.start(armed=intruder.heard_state)  # once the run ticks
    for who in ("plant", 1, 2, 3):
        c.start(who)
    codes = {}
    for who, p in c.procs.items():
        p.wait(timeout=120)
        codes[who] = p.returncode
    intruder.stop()
    traj, summary = c.out / "trajectory.csv", c.out / "summary.json"
    lost = json.loads(summary.read_text())["run"].get("lost") if summary.exists() else None
    print(f"\nunsecured: exit codes {codes}; agents lost {lost}; intruder sent {intruder.sent}; plant: "
          f"{c.stderr('plant').strip().splitlines()[-1:]}")
    assert intruder.sent > 0
    # it did not run as it would have: a process failed, or the record differs from sim's (or is missing)
    assert any(codes.values()) or not traj.exists() or traj.read_bytes() != (sim_out / "trajectory.csv").read_bytes()


def start_router(args: list[str], err: Path, cleanup) -> subprocess.Popen:
    """`tubempc router ARGS` (standing in for zenohd), once it listens."""
    router = start(EXE + ["router", *args], err, stdout=subprocess.PIPE, start_new_session=True)
    cleanup.append(router)
    assert "listening on" in router.stdout.readline(), stderr_of(router)
    return router


def stop_router(router: subprocess.Popen) -> None:
    os.killpg(router.pid, signal.SIGTERM)
    assert router.wait(timeout=10) == 0


def test_clients_of_a_plain_router_equal_sim(tmp_path, short_paper, short_sim_out, cleanup):
    """docker-compose.yml: a router and the plant and the agents as its clients, over tcp."""
    rep = f"tcp/127.0.0.1:{free_ports(1)[0]}"
    router = start_router(["--listen", rep], tmp_path / "router.stderr", cleanup)

    class Clients(Cluster):
        def net(self, me):
            return ["--run", self.run, "--mode", "client", "--connect", rep]
    c = Clients(tmp_path / "c", scenario=short_paper)
    cleanup.append(c)
    for who in ("plant", 1, 2, 3):
        c.start(who)
    c.wait()
    assert_equals_sim(c.out, short_sim_out)
    stop_router(router)


def test_secured_clients_of_a_router_equal_sim_while_intruders_publish(tmp_path, dirs, short_paper, short_sim_out,
                                                                       cleanup):
    """docker-compose.secure.yml: a router with router.json5, the plant and the agents its clients with
    --secure; the router's ACL is the only one between them."""
    rep = f"tls/127.0.0.1:{free_ports(1)[0]}"
    router = start_router(["--secure", str(dirs[0]), "--listen", rep], tmp_path / "router.stderr", cleanup)
    c = SecureCluster(tmp_path / "c", dirs[0], router=rep, scenario=short_paper)
    cleanup.append(c)
    witness = Witness(zconf(dirs[0] / "agent-1.json5", connect=[rep]), c.run)
    cleanup.append(witness)
    ins = intruders(dirs, c.run, [rep], None, cleanup)
    for i in ins:
        i.start()
    for i in ins[2:]:
        wait_links(i, 1)
    for who in ("plant", 1, 2, 3):
        c.start(who)
    summary = c.wait()
    for i in ins:
        i.stop()
    report("secured router", ins, witness, summary)
    assert_held(c, short_sim_out, ins, witness, summary)
    stop_router(router)


def test_run_secure_equals_sim(tmp_path, dirs, short_paper, short_sim_out):
    """`tubempc run --secure`, agents 1 and 2 in one process (certificate agents-1-2), agent 3 in another."""
    r = run_cli("run", short_paper, "--secure", dirs[0], "--out", tmp_path / "o", "--rerun", "off",
                "--agents-per-process", "2")
    assert r.returncode == 0, r.stderr
    assert_equals_sim(tmp_path / "o", short_sim_out)


def test_run_secure_with_collision_avoidance_equals_sim(tmp_path):
    """The ACL of a scenario with collision avoidance lets the agents put and hear plans on the near keys."""
    crossing = PAPER.parent / "crossing.toml"
    assert run_cli("secure", crossing, "--out", tmp_path / "tls", "--agents-per-process", "2").returncode == 0
    procs = [start(EXE + args, tmp_path / f"{args[0]}.stderr")
             for args in (["run", crossing, "--secure", tmp_path / "tls", "--out", tmp_path / "o", "--rerun", "off",
                           "--agents-per-process", "2"],
                          ["sim", crossing, "--out", tmp_path / "sim", "--rerun", "off"])]
    try:
        wait_all(procs)  # side by side
    finally:
        reap(procs)
    assert_equals_sim(tmp_path / "o", tmp_path / "sim")


def _swap(path: Path, donor: Path, field: str, out: Path) -> Path:
    """`path` with the base64 `field` of `donor` instead of its own."""
    def value(p):
        return json.loads(zenoh.Config.from_file(str(p)).get_json(f"transport/link/tls/{field}"))
    out.write_text(path.read_text().replace(value(path), value(donor)))
    return out


def test_bad_secure_input_is_one_line_exit_2(tmp_path, dirs):
    d, other = dirs
    bad = tmp_path / "bad"
    bad.mkdir()
    _swap(d / "agent-1.json5", other / "agent-1.json5", "connect_certificate_base64", bad / "agent-1.json5")
    _swap(d / "agent-2.json5", d / "agent-3.json5", "connect_certificate_base64", bad / "agent-2.json5")
    (bad / "agent-3.json5").write_text("{ not json5")
    agent = ["agent", "--scenario", PAPER, "--listen", "tls/127.0.0.1:1"]
    cases = [
        (["plant", "--scenario", PAPER, "--secure", tmp_path / "none"], "no directory"),
        (agent + ["--id", "4", "--secure", d], "agent-4.json5"),
        (agent + ["--id", "1-3", "--secure", d], "agents-1-3.json5"),
        (["secure", PAPER, "--out", tmp_path / "s", "--group", "2-4"], "agents [4] are not in"),
        (agent + ["--id", "1", "--secure", bad], "not issued by its CA"),
        (agent + ["--id", "2", "--secure", bad], "is for ['agent-3'], not 'agent-2'"),
        (agent + ["--id", "3", "--secure", bad], "cannot load"),
        (["agent", "--scenario", PAPER, "--id", "1", "--secure", d, "--listen", "tcp/127.0.0.1:1"], "tls/ endpoints"),
        (["agent", "--scenario", PAPER, "--id", "1", "--secure", d, "--zenoh-config", "x"], "exclude each other"),
        (["run", PAPER, "--secure", bad], "plant.json5"),
        (["router", "--secure", tmp_path], "router.json5"),
        (["secure", PAPER, "--out", tmp_path / "s", "--days", "0"], "--days"),
        (["secure", PAPER, "--out", tmp_path / "s", "--run", "a/b"], "invalid run name"),
    ]
    for args, expected in cases:
        r = run_cli(*args)
        assert r.returncode == 2, (args, r.stderr)
        assert expected in r.stderr and len(r.stderr.strip().splitlines()) == 1, (args, r.stderr)


class Recording(Bus):
    """The in-memory bus (harness/bus.py), noting every action of every session: (name, ACL message, key)."""

    def __init__(self):
        super().__init__()
        self.seen: set[tuple[str, str, str]] = set()

    def perform(self, p, actions) -> None:
        actions = list(actions)
        kinds = {Subscribe: ("declare_subscriber",), Watch: ("declare_liveliness_subscriber",),
                 Token: ("liveliness_token",), Serve: ("declare_queryable", "reply"), Publish: ("put",)}
        for a in actions:
            if isinstance(a, Query):
                self.seen.add((p.name, "liveliness_query" if a.liveliness else "query", a.selector))
            for kind in kinds.get(type(a), ()):
                self.seen.add((p.name, kind, a.key))
        super().perform(p, actions)


@pytest.mark.parametrize("path", [PAPER, PAPER.parent / "crossing.toml"], ids=["paper", "collision-avoidance"])
def test_the_acl_allows_everything_the_protocol_sessions_do(path):
    """Every subscription, liveliness watch and query, token, queryable and publication of a whole run through the
    protocol sessions is allowed to its process by the ACL that `secure` writes (and nothing is left out)."""
    from tubempc.problem.tube import design
    scn = load(path)
    des = design(scn)
    s3 = short(scn, 3)
    bus = Recording()
    plant = bus.add("plant", PlantSession(s3, des, RUN))
    for i in s3.ids:
        bus.add(agent_name(i), session(s3, des, i))
    bus.run(plant)
    assert plant.finished.status == "completed", plant.logs
    allowed = {(role, kind, k) for role, em in roles(scn.ids, collide=scn.collision_avoidance).items()
               for messages, ks in em.rules().values() for kind in messages for k in ks}
    for name, kind, key in sorted(bus.seen):
        k = zenoh.KeyExpr(key.replace(f"tubempc/{RUN}/", "tubempc/RUN/", 1))
        assert any(r == name and m == kind and zenoh.KeyExpr(a).includes(k) for r, m, a in allowed), \
            f"{name} may not {kind} {key}"
    assert {(n, m) for n, m, _ in bus.seen} >= {(r, m) for r, m, _ in allowed if m != "liveliness_query"}


def test_process_names():
    assert [process_name(g) for g in ([3], [1, 2, 3], [1, 4, 7, 8, 9])] == ["agent-3", "agents-1-3", "agents-1_4_7-9"]


def test_secure_writes_a_config_per_process_with_the_acl_of_its_role(dirs):
    d, other = dirs
    for name in ("plant", "agent-1", "agent-2", "agent-3", "agents-1-2", "router"):
        conf = zenoh.Config.from_file(str(d / f"{name}.json5"))
        acl = json.loads(conf.get_json("access_control"))
        assert acl["enabled"] and acl["default_permission"] == "deny"
        out = [p for p in acl["policies"] if p["id"] == f"{name}-out"][0]
        rules = {r["id"]: r for r in acl["rules"]}
        puts = {k for rid in out["rules"] for k in rules[rid]["key_exprs"] if rules[rid]["messages"] == ["put"]}
        expected = {"plant": {"tubempc/*/control", "tubempc/*/states"},
                    "agent-2": {"tubempc/*/agent/2/plan", "tubempc/*/agent/2/ready", "tubempc/*/cmds/2"},
                    "agents-1-2": {*(f"tubempc/*/agent/{i}/{k}" for i in (1, 2) for k in ("plan", "ready")),
                                   "tubempc/*/cmds/1-2"}}
        if name in expected:
            assert puts == expected[name]
        assert (d / f"{name}.json5").stat().st_mode & 0o077 == 0  # holds a private key
    assert (d / "ca.pem").read_bytes() != (other / "ca.pem").read_bytes()


# ------------------------------------------------------------ what an operator sees of the ACL's denials (issue 23)
# Zenoh drops a forgery before any decoder sees it, and logs each ACL decision only at TRACE under
# `zenoh::net::routing::interceptor::access_control`; a secured process turns those lines into one warning per kind
# of denial on stderr and, in the plant, a count in summary.json (tubempc/secure.py `Denials`, `watch_denials`).
ZID = "503d796a5f3fa61e86a8152b10a1b8a3"
WHO = f"Interface(lo)+CertCommonName(agent-3)+Transport(Tls)+{ZID}"


def line(thread: int, text: str) -> str:
    """A line as Zenoh 1.x writes it (tracing_subscriber's fmt, with its colours)."""
    return (f"\x1b[2m2026-12-18T08:35:20.379965Z\x1b[0m \x1b[35mTRACE\x1b[0m rx-0 ThreadId({thread:02d}) "
            f"\x1b[2m{ACL_TARGET}\x1b[0m\x1b[2m:\x1b[0m {text}\n")


def cache_block(thread: int, key: str) -> list[str]:
    """What Zenoh logs when it caches a key expression's permissions: nine decisions that deny no message."""
    out = [line(thread, f"ACL (ingress): caching permissions for `{key}` ...")]
    for m in ("Query", "Reply", "Put", "Delete", "Declare/Undeclare Subscriber", "Declare/Undeclare Queryable",
              "Declare/Undeclare Liveliness Token", "Liveliness Query", "Declare Liveliness Subscriber"):
        out.append(line(thread, f"{ZID} on {WHO} is unauthorized to {m} (ingress) on {key}"))
    return out


def test_only_denied_messages_are_counted_and_each_kind_is_logged_once(caplog):
    d = Denials(logging.getLogger("t"), lambda: 1.5, "summary.json")
    fed = cache_block(4, "tubempc/r/agent") + [
        line(9, f"{ZID} on {WHO} is authorized to Put (ingress) on tubempc/r/agent/3/plan"),
        line(9, f"{ZID} on {WHO} is unauthorized to Put (ingress) on tubempc/r/agent/2/plan"),
        line(10, f"{ZID} on {WHO} is unauthorized to Put (ingress) on tubempc/r/agent/2/plan"),
        line(9, f"Using cached result: {ZID} is unauthorized to Put (ingress) on tubempc/r/control"),
        line(9, f"Using cached result: {ZID} is authorized to Put (ingress) on tubempc/r/agent/3/plan")]
    with caplog.at_level(logging.WARNING):
        assert all(d.feed(x) for x in fed)
    assert not d.feed("2026-12-18T08:35:20Z  WARN zenoh::net::runtime: something else\n")  # passed on
    s = d.summary()
    assert (s["total"], s["ingress"], s["egress"], s["other"]) == (3, 3, 0, 0)
    assert [(k["from"], k["message"], k["key"], k["count"]) for k in s["kinds"]] == [
        ("agent-3", "Put", "tubempc/r/agent/2/plan", 2), ("agent-3", "Put", "tubempc/r/control", 1)]
    assert s["kinds"][0]["first_s"] == 1.5
    warnings = [r.getMessage() for r in caplog.records]
    assert warnings == ["the ACL denied Put from agent-3 on tubempc/r/agent/2/plan (the next ones are counted in "
                        "summary.json)", "the ACL denied Put from agent-3 on tubempc/r/control (the next ones are "
                        "counted in summary.json)"]


def test_an_adversary_varying_its_keys_is_bounded():
    d = Denials(logging.getLogger("t"))
    for k in range(10 * MAX_KINDS):
        d.feed(line(9, f"{ZID} on {WHO} is unauthorized to Put (ingress) on tubempc/r/x{k}"))
    s = d.summary()
    assert len(s["kinds"]) == MAX_KINDS and s["total"] == 10 * MAX_KINDS and s["other"] == 9 * MAX_KINDS


def test_a_secured_run_logs_and_counts_one_forged_put(tmp_path, dirs, cleanup):
    """An insider (agent 3's certificate, its own ACL switched off) puts one forged plan of agent 2 mid-run."""
    c = SecureCluster(tmp_path / "c", dirs[0], scenario=scenario_file(tmp_path, 4.0), clock="realtime")
    cleanup.append(c)
    for who in ("plant", 1, 2, 3):
        c.start(who)
    s = zenoh.open(zconf(dirs[0] / "agent-3.json5", connect=list(c.eps.values()), acl=False))
    try:
        deadline = time.monotonic() + 30
        while links(s) < 4:
            assert time.monotonic() < deadline, "the insider never linked"
            time.sleep(0.05)
        wait_for_t(c.out, 1.0)
        forged = Plan(agent_id=2, step=1, t=0.0, z_tilde=0.3, x_bar=[[0.0, 0.0]] * (SCN.N + 1),
                      u_bar=[[0.0, 0.0]] * SCN.N)
        s.put(keys.plan(c.run, 2), encode(forged))
        summary = c.wait()
    finally:
        s.close()
    denied = summary["run"]["acl_denied"]
    print(f"\nacl_denied: {json.dumps(denied)}")
    key = keys.plan(c.run, 2)
    assert denied["total"] == denied["ingress"] == 1, denied  # the one forgery; nothing honest was denied
    assert [(k["from"], k["message"], k["key"], k["count"]) for k in denied["kinds"]] == [("agent-3", "Put", key, 1)]
    err = {who: c.stderr(who) for who in c.procs}
    assert f"the ACL denied Put from agent-3 on {key}" in err["plant"], err["plant"]
    assert f"the ACL denied Put from agent-3 on {key}" in err[1], err[1]  # agent 1 subscribes to agent 2's plans
    out = {who: c.stdout(who) for who in c.procs}
    assert "the plant's ACL denied 1 message(s) of 1 kind(s)" in out["plant"], out["plant"]
    assert ACL_TARGET not in "".join(out.values())  # no raw trace line leaks
