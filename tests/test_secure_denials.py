"""What an operator sees of the messages a secured run's ACL denied (issue 23, item 9).

Zenoh drops them before any decoder sees them, and logs each ACL decision only at TRACE under
`zenoh::net::routing::interceptor::access_control`; a secured process turns those lines into one warning per kind of
denial on stderr and, in the plant, a count in summary.json (tubempc/secure.py `Denials`, `watch_denials`)."""
from __future__ import annotations

import json
import logging
import time

import zenoh

from tubempc.protocol import keys
from tubempc.protocol.codec import encode
from tubempc.protocol.messages import Plan
from tubempc.secure import ACL_TARGET, MAX_KINDS, Denials

from harness.cluster import scenario_file, wait_for_t
from test_secure import SCN, SecureCluster, cleanup, dirs, links, zconf  # noqa: F401 (fixtures)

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


def test_a_secured_run_logs_and_counts_one_forged_put(tmp_path, dirs, cleanup):  # noqa: F811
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
    err = {who: p.stderr.read() for who, p in c.procs.items()}
    assert f"the ACL denied Put from agent-3 on {key}" in err["plant"], err["plant"]
    assert f"the ACL denied Put from agent-3 on {key}" in err[1], err[1]  # agent 1 subscribes to agent 2's plans
    out = {who: p.stdout.read() for who, p in c.procs.items()}
    assert "the plant's ACL denied 1 message(s) of 1 kind(s)" in out["plant"], out["plant"]
    assert ACL_TARGET not in "".join(out.values())  # no raw trace line leaks
