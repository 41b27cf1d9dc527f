"""`tubempc secure`: a CA, one certificate per process and one Zenoh config per process (TLS, mTLS, ACL).

What it writes in DIR, for a scenario with agents 1..N:

- ``ca.pem`` / ``ca.key`` (the CA; ca.key is needed only to issue more certificates: keep it off the hosts),
- ``<name>.pem`` / ``<name>.key`` for ``plant``, ``agent-<i>``, ``router`` and every group of agents hosted by one
  process (``agents-1-3``, ``agents-1_4_7-9``; ``secure --group`` / ``--agents-per-process``) (CN = the name,
  SANs = localhost, 127.0.0.1, ::1 and every ``--host``),
- ``<name>.json5``: a self-contained Zenoh config per process (the CA, its certificate and its key embedded in
  base64, so one file per host is all a process needs): TLS only (``transport/link/protocols = ["tls"]``), mTLS,
  multicast scouting off, and an access-control list.

The ACL (Zenoh 1.x ``access_control``, default deny) is derived from the scenario's ids and from
:mod:`tubempc.protocol.keys`. For every role R (``plant``, ``agent-<i>``) it lists what R may *emit*: the keys R
puts, the liveliness tokens R declares, the queryable R declares and replies from, and the subscriptions, queries and
liveliness subscriptions R makes (a group: the union of its agents'). Every process loads:

- ingress, per remote certificate CN R: R's emissions, nothing else; from ``router``: the union of every role's
  emissions (a router only forwards what its own ACL let in, so it is trusted as such);
- egress, towards every member of the deployment: its own role's emissions (the router: every role's).

Zenoh's ACL identifies a transport's *direct* remote, so this holds in peer mode only because every peer enforces
it (peers do not forward for each other) and in client mode because the router enforces it; see docs/faults-and-security.md.
"""
from __future__ import annotations

import atexit
import base64
import datetime as dt
import fcntl
import functools
import io
import ipaddress
import json
import operator
import os
import re
import sys
import threading
from dataclasses import dataclass, replace
from pathlib import Path

from tubempc.protocol import keys

PLANT = "plant"
ROUTER = "router"
DAYS = 365
_RUN = "RUN"  # a valid run name, replaced by the run pattern in every ACL key


class SecureError(ValueError):
    """A problem with a secure directory or its files; one line."""


def agent_name(i: int) -> str:
    return f"agent-{i}"


def process_name(ids) -> str:
    """The certificate name of an agent process: ``agent-<i>``, or ``agents-<ranges>`` for several agents
    (ranges joined by ``_``: [1, 2, 3] -> ``agents-1-3``, [1, 4, 7, 8, 9] -> ``agents-1_4_7-9``)."""
    ids = list(ids)
    return agent_name(ids[0]) if len(ids) == 1 else "agents-" + keys.ids_spec(ids)  # as the cmds/<ids> key


def names(ids, groups=()) -> list[str]:
    """Every certificate of a deployment: the plant, the agents, the groups of agents, the router."""
    return [PLANT, *(agent_name(i) for i in ids), *(process_name(g) for g in groups), ROUTER]


# ------------------------------------------------------------------ what each role emits
@dataclass(frozen=True)
class Emissions:
    """The key expressions a role may emit, per ACL message type (keys rooted at ``tubempc/RUN/``)."""
    put: tuple[str, ...] = ()
    liveliness_token: tuple[str, ...] = ()
    declare_queryable: tuple[str, ...] = ()
    reply: tuple[str, ...] = ()
    query: tuple[str, ...] = ()
    declare_subscriber: tuple[str, ...] = ()
    liveliness: tuple[str, ...] = ()  # declare_liveliness_subscriber and liveliness_query

    def __or__(self, other: "Emissions") -> "Emissions":
        return Emissions(**{f: tuple(dict.fromkeys(getattr(self, f) + getattr(other, f)))
                            for f in self.__dataclass_fields__})

    def rules(self) -> dict[str, tuple[tuple[str, ...], tuple[str, ...]]]:
        """{group: (ACL messages, keys)} for the non-empty groups."""
        groups = {
            "put": (("put",), self.put),
            "token": (("liveliness_token",), self.liveliness_token),
            "queryable": (("declare_queryable",), self.declare_queryable),
            "reply": (("reply",), self.reply),
            "query": (("query",), self.query),
            "sub": (("declare_subscriber",), self.declare_subscriber),
            "liveliness": (("declare_liveliness_subscriber", "liveliness_query"), self.liveliness),
        }
        return {g: v for g, v in groups.items() if v[1]}


def _subs_of(run: str, i: int) -> str:
    """``alive/sub/<i>/*``: every subscription token agent i may declare (keys.subscribed with any publisher)."""
    head, _, _ = keys.subscribed(run, i, 1).rpartition("/")
    return f"{head}/*"


def plant_emissions(ids) -> Emissions:
    return Emissions(
        put=(keys.control(_RUN), keys.states(_RUN)),
        liveliness_token=(keys.plant_alive(_RUN),),
        declare_subscriber=(keys.cmds_all(_RUN), keys.plan_all(_RUN), keys.ready_all(_RUN)),
        # the plant also asks whether another plant already holds the run's plant token
        liveliness=(keys.agent_alive_all(_RUN), keys.plant_alive(_RUN)),
    )


def agent_emissions(i: int, collide: bool = False) -> Emissions:
    em = Emissions(
        put=(keys.plan(_RUN, i), keys.cmds(_RUN, [i]), keys.ready(_RUN, i)),
        liveliness_token=(keys.agent_alive(_RUN, i), _subs_of(_RUN, i)),
        declare_queryable=(keys.announce(_RUN, i),),
        reply=(keys.announce(_RUN, i),),
        query=(keys.announce_all(_RUN),),
        declare_subscriber=(keys.states(_RUN), keys.control(_RUN), keys.plan_all(_RUN)),
        liveliness=(keys.subscribed_to(_RUN, i), keys.plant_alive(_RUN), keys.agent_alive_all(_RUN)),
    )
    if collide:  # its plans under the cell of its position, and the cells its reach touches
        near = keys.near_cell(_RUN, 0, 0).rsplit("/", 3)[0]
        em = em | Emissions(put=(f"{near}/*/*/{i}",), declare_subscriber=(f"{near}/*/*/*",))
    return em


def roles(ids, groups=(), collide: bool = False) -> dict[str, Emissions]:
    out = {PLANT: plant_emissions(ids), **{agent_name(i): agent_emissions(i, collide) for i in ids}}
    for g in groups:
        em = functools.reduce(operator.or_, (agent_emissions(i, collide) for i in g))
        own = keys.cmds(_RUN, g)  # a process's commands travel on its own cmds/<ids> key only
        out[process_name(g)] = replace(em, put=tuple(k for k in em.put if "/cmds/" not in k) + (own,))
    return out


def _key(k: str, run: str | None) -> str:
    prefix = f"{keys.ROOT}/{_RUN}/"
    assert k.startswith(prefix), k
    return f"{keys.ROOT}/{run or '*'}/{k[len(prefix):]}"


def access_control(ids, me: str, run: str | None = None, groups=(), collide: bool = False) -> dict:
    """The ``access_control`` section of process ``me`` (a name from :func:`names`)."""
    all_roles = roles(ids, groups, collide)
    rules, policies = [], []

    def add_rules(role: str, em: Emissions, flow: str) -> list[str]:
        made = []
        for group, (messages, ks) in em.rules().items():
            rid = f"{role}-{group}-{flow}"
            rules.append({"id": rid, "messages": list(messages), "flows": [flow], "permission": "allow",
                          "key_exprs": [_key(k, run) for k in ks]})
            made.append(rid)
        return made

    subjects = [{"id": n, "cert_common_names": [n]} for n in names(ids, groups)]
    ingress = {role: add_rules(role, em, "ingress") for role, em in all_roles.items()}
    for role, rids in ingress.items():
        policies.append({"id": f"from-{role}", "rules": rids, "subjects": [role]})
    policies.append({"id": f"from-{ROUTER}", "rules": [r for rids in ingress.values() for r in rids],
                     "subjects": [ROUTER]})
    if me == ROUTER:  # forwards what it accepted, to anyone
        out = [r for role, em in all_roles.items() for r in add_rules(role, em, "egress")]
    else:
        out = add_rules(me, all_roles[me], "egress")
    policies.append({"id": f"{me}-out", "rules": out, "subjects": [s["id"] for s in subjects]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def zenoh_config(ids, me: str, ca_pem: bytes, cert_pem: bytes, key_pem: bytes, run: str | None = None,
                 groups=(), collide: bool = False) -> dict:
    """The whole Zenoh config of process ``me``: TLS only, mTLS, no multicast scouting, the ACL."""
    b64 = lambda b: base64.b64encode(b).decode()  # noqa: E731
    return {
        "mode": "router" if me == ROUTER else "peer",
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {
            "protocols": ["tls"],
            "tls": {
                "root_ca_certificate_base64": b64(ca_pem),
                "listen_certificate_base64": b64(cert_pem),
                "listen_private_key_base64": b64(key_pem),
                "connect_certificate_base64": b64(cert_pem),
                "connect_private_key_base64": b64(key_pem),
                "enable_mtls": True,
                "verify_name_on_connect": True,
            },
        }},
        "access_control": access_control(ids, me, run, groups, collide),
    }


# ------------------------------------------------------------------ certificates
def _crypto():
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ImportError:  # pragma: no cover - a declared dependency
        raise SecureError("the Python package 'cryptography' is missing (pip install cryptography)") from None
    return x509, hashes, serialization, ec, ExtendedKeyUsageOID, NameOID


def _pem_key(key) -> bytes:
    _, _, serialization, _, _, _ = _crypto()
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _alt_names(hosts):
    x509 = _crypto()[0]
    out, seen = [], set()
    for h in ["localhost", "127.0.0.1", "::1", *hosts]:
        if h in seen:
            continue
        seen.add(h)
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            out.append(x509.DNSName(h))
    return out


def make_ca(days: int = DAYS):
    x509, hashes, serialization, ec, _, NameOID = _crypto()
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "tubempc CA")])
    now = dt.datetime.now(dt.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                         crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    return cert, key


def make_cert(ca_cert, ca_key, cn: str, hosts=(), days: int = DAYS):
    """A certificate for one process, for both TLS roles (it listens and connects: mTLS)."""
    x509, hashes, _, ec, EKU, NameOID = _crypto()
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.timezone.utc)
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)]))
            .issuer_name(ca_cert.subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([EKU.SERVER_AUTH, EKU.CLIENT_AUTH]), critical=False)
            .add_extension(x509.SubjectAlternativeName(_alt_names(hosts)), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256()))
    return cert, key


def _write(path: Path, data: bytes, private: bool = False) -> None:
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
    os.replace(tmp, path)


def write(scn, out, hosts=(), run: str | None = None, days: int = DAYS, groups=()) -> list[Path]:
    """Write the CA, every certificate and every process's config into ``out``; returns the configs.
    ``groups``: lists of agent ids, each hosted by one process (``agent --id 1-3``)."""
    _, _, serialization, _, _, _ = _crypto()
    if run is not None:
        keys.validate_run_name(run)
    if days < 1:
        raise SecureError(f"--days: {days}: must be at least 1")
    groups = list(dict.fromkeys(tuple(g) for g in groups if len(g) > 1))
    for g in groups:
        if not set(g) <= set(scn.ids):
            raise SecureError(f"--group {process_name(g)[7:]}: agents {sorted(set(g) - set(scn.ids))} are not in "
                              f"{scn.path} (ids: {list(scn.ids)})")
    for h in hosts:
        if not h or any(c.isspace() for c in h) or "/" in h:
            raise SecureError(f"--host: invalid host name {h!r}")
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        ca_cert, ca_key = make_ca(days)
        ca_pem = ca_cert.public_bytes(serialization.Encoding.PEM)
        _write(out / "ca.pem", ca_pem)
        _write(out / "ca.key", _pem_key(ca_key), private=True)
        configs = []
        for n in names(scn.ids, groups):
            cert, key = make_cert(ca_cert, ca_key, n, hosts, days)
            cert_pem, key_pem = cert.public_bytes(serialization.Encoding.PEM), _pem_key(key)
            _write(out / f"{n}.pem", cert_pem)
            _write(out / f"{n}.key", key_pem, private=True)
            conf = zenoh_config(scn.ids, n, ca_pem, cert_pem, key_pem, run, groups, scn.collision_avoidance)
            header = (f"// Zenoh config of '{n}' for scenario {scn.path}, written by `tubempc secure`:\n"
                      f"// TLS + mTLS (CA, certificate and private key embedded), access control by certificate CN.\n"
                      f"// It holds a private key: give it to that process only.\n")
            path = out / f"{n}.json5"
            _write(path, (header + json.dumps(conf, indent=2) + "\n").encode(), private=True)
            configs.append(path)
    except OSError as exc:
        raise SecureError(f"--out: cannot write to '{out}': {exc.strerror or exc}") from None
    return configs


# ------------------------------------------------------------------ using a secure directory
def config_path(directory, name: str) -> Path:
    """``DIR/<name>.json5``, checked: it loads, it is TLS-only with mTLS and access control, and its certificate
    is ``name``'s, issued by its CA, valid now and matching its key. Raises SecureError (one line)."""
    d = Path(directory)
    if not d.is_dir():
        raise SecureError(f"--secure: no directory '{d}' (write one with `tubempc secure SCENARIO --out {d}`)")
    path = d / f"{name}.json5"
    if not path.is_file():
        have = sorted(p.stem for p in d.glob("*.json5"))
        raise SecureError(f"--secure: no '{path}' (this directory has configs for: {', '.join(have) or 'none'})")
    import zenoh
    try:
        conf = zenoh.Config.from_file(str(path))
    except Exception as exc:  # noqa: BLE001 - zenoh's own error type
        from tubempc.protocol.net import _why
        raise SecureError(f"--secure: cannot load '{path}': {_why(exc)}") from None

    def get(k):
        return json.loads(conf.get_json(k))
    acl = get("access_control")
    if not acl.get("enabled") or acl.get("default_permission") != "deny":
        raise SecureError(f"--secure: '{path}' has no default-deny access control")
    if get("transport/link/protocols") != ["tls"] or not get("transport/link/tls/enable_mtls"):
        raise SecureError(f"--secure: '{path}' is not TLS-only with mTLS")
    pems = [_pem(lambda f: get(f"transport/link/tls/{f}"), f, path)
            for f in ("root_ca_certificate", "connect_certificate", "connect_private_key")]
    check_certificate(path, name, *pems)
    return path


def _pem(get, field: str, path: Path) -> bytes:
    """A PEM of the TLS section, embedded (``<field>_base64``, as `secure` writes it) or as a file path."""
    if value := get(f"{field}_base64"):
        try:
            return base64.b64decode(value, validate=True)
        except ValueError:
            raise SecureError(f"--secure: '{path}': {field}_base64 is not base64") from None
    if value := get(field):
        try:
            return Path(value).read_bytes()
        except OSError as exc:
            raise SecureError(f"--secure: '{path}': cannot read {field} '{value}': {exc.strerror}") from None
    raise SecureError(f"--secure: '{path}' has no {field}")


def check_certificate(path, name: str, ca_pem: bytes, cert_pem: bytes, key_pem: bytes) -> None:
    x509, _, serialization, _, _, NameOID = _crypto()
    from cryptography.exceptions import InvalidSignature
    try:
        ca = x509.load_pem_x509_certificate(ca_pem)
    except ValueError:
        raise SecureError(f"--secure: '{path}': the CA certificate is not a PEM certificate") from None
    try:
        cert = x509.load_pem_x509_certificate(cert_pem)
    except ValueError:
        raise SecureError(f"--secure: '{path}': the certificate is not a PEM certificate") from None
    try:
        key = serialization.load_pem_private_key(key_pem, password=None)
    except (ValueError, TypeError):
        raise SecureError(f"--secure: '{path}': the private key is not an unencrypted PEM key") from None
    cns = [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]
    if cns != [name]:
        raise SecureError(f"--secure: '{path}': the certificate is for {cns or 'no CN'}, not '{name}'")
    try:
        cert.verify_directly_issued_by(ca)
    except (InvalidSignature, ValueError, TypeError) as exc:
        raise SecureError(f"--secure: '{path}': the certificate of '{name}' is not issued by its CA "
                          f"({type(exc).__name__})") from None
    now = dt.datetime.now(dt.timezone.utc)
    for what, c in (("CA certificate", ca), ("certificate", cert)):
        if not c.not_valid_before_utc <= now <= c.not_valid_after_utc:
            raise SecureError(f"--secure: '{path}': the {what} is valid from {c.not_valid_before_utc:%Y-%m-%d} "
                              f"to {c.not_valid_after_utc:%Y-%m-%d}, not now")
    pub = lambda k: k.public_bytes(serialization.Encoding.DER,  # noqa: E731
                                   serialization.PublicFormat.SubjectPublicKeyInfo)
    if pub(key.public_key()) != pub(cert.public_key()):
        raise SecureError(f"--secure: '{path}': the private key does not match the certificate")


def check_endpoints(endpoints, what: str) -> None:
    for ep in endpoints:
        if not ep.startswith("tls/"):
            raise SecureError(f"{what} {ep}: a secured process uses tls/ endpoints only")


# ------------------------------------------------------------------ what the ACL denied (seen by the operator)
ACL_TARGET = "zenoh::net::routing::interceptor::access_control"  # Zenoh logs every ACL decision here, at TRACE
PIPE_SIZE = 1 << 20  # bytes of Zenoh's log the pipe holds before its lines are dropped
MAX_KINDS = 64  # distinct (sender, message, flow, key) kept; an adversary varying its keys is counted as "other"
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_LINE = re.compile(r"ThreadId\((\d+)\)\s+" + re.escape(ACL_TARGET) + r": (.*)$")
_CACHING = re.compile(r"ACL \((?:ingress|egress)\): caching permissions for `(.*)` \.\.\.$")
_DECISION = re.compile(r"(?:Using cached result: )?(\w+)(?: on (\S+))? is (un)?authorized to (.+?) "
                       r"\((ingress|egress)\) on (.+)$")
_CN = re.compile(r"CertCommonName\(([^)]*)\)")


class Denials:
    """The messages this process's ACL denied, from Zenoh's own log lines (fed one by one, sans-I/O).

    Zenoh 1.x (``access_control.rs``) logs each decision at TRACE under :data:`ACL_TARGET`:
    ``<zid> on <subject> is unauthorized to Put (ingress) on <key>`` (``Using cached result: <zid> is ...`` once the
    key expression's permissions are cached). Caching a key expression also logs the nine decisions it caches, which
    deny no message: they are skipped. A denial is logged once per (sender, message, flow, key) and counted."""

    def __init__(self, log, clock=None, counted_in: str = ""):
        """`clock`: seconds for each kind's first denial; `counted_in`: where the further ones are counted."""
        self.log, self.clock, self.counted_in = log, clock, counted_in
        self.total = {"ingress": 0, "egress": 0}
        self.kinds: dict[tuple, dict] = {}
        self.other = 0
        self.names: dict[str, str] = {}  # zid -> certificate name (the cached lines name only the zid)
        self.caching: dict[str, str] = {}  # thread -> the key expression whose permissions it is caching
        self.unmatched: set[str] = set()
        self.decisions = 0  # every decision logged, allowed or not (Zenoh logs one per message)

    def feed(self, line: str) -> bool:
        """One line of Zenoh's log; False if it is not the ACL's (to be passed on unchanged)."""
        m = _LINE.search(_ANSI.sub("", line.rstrip("\n")))
        if not m:
            return False
        thread, text = m.groups()
        if c := _CACHING.match(text):
            self.caching[thread] = c.group(1)
            return True
        d = _DECISION.match(text)
        if d is None:
            if "did not match any configured ACL subject" in text and len(self.unmatched) < MAX_KINDS:
                zid = text.split()[0]
                if zid not in self.unmatched:  # Zenoh logs none of its denials: every message of it is refused
                    self.unmatched.add(zid)
                    self.log.warning("the ACL: peer %s matches no subject of this config; everything it sends "
                                     "is denied, unlogged", zid)
            return True
        zid, subject, un, message, flow, key = d.groups()
        self.decisions += 1
        if subject:
            cn = _CN.search(subject)
            self.names.setdefault(zid, cn.group(1) if cn else subject)
            if self.caching.get(thread) == key:  # a decision being cached, not a message
                return True
        self.caching.pop(thread, None)
        if un:
            self._denied(self.names.get(zid, zid), message, flow, key)
        return True

    def _denied(self, who: str, message: str, flow: str, key: str) -> None:
        self.total[flow] += 1
        kind = (who, message, flow, key)
        entry = self.kinds.get(kind)
        if entry is None and len(self.kinds) >= MAX_KINDS:
            self.other += 1
            return
        if entry is None:
            entry = self.kinds[kind] = {"from" if flow == "ingress" else "to": who, "message": message,
                                        "flow": flow, "key": key, "count": 0}
            if self.clock:
                entry["first_s"] = round(self.clock(), 3)
            self.log.warning("the ACL denied %s %s %s on %s%s", message, "from" if flow == "ingress" else "to",
                             who, key, f" (the next ones are counted in {self.counted_in})" if self.counted_in else "")
        entry["count"] += 1

    def summary(self) -> dict:
        """summary.json's `acl_denied`: the totals and one entry per kind of denial."""
        return {"total": sum(self.total.values()), **self.total, "kinds": list(self.kinds.values()),
                "other": self.other, "decisions_seen": self.decisions}


class DenialWatch:
    """Zenoh writes its log to stdout (fd 1): fd 1 becomes a pipe read by a thread, which feeds the ACL's lines to
    :class:`Denials` and passes every other line on to the real stdout (where ``sys.stdout`` now writes)."""

    def __init__(self, log, clock=None, counted_in: str = ""):
        self.denials = Denials(log, clock, counted_in)
        self.lock = threading.Lock()
        sys.stdout.flush()
        self.out = os.dup(1)
        r, w = os.pipe()
        try:  # about 7 s of a paper plant's lines, should the reader wait for the GIL
            fcntl.fcntl(w, getattr(fcntl, "F_SETPIPE_SZ", 1031), PIPE_SIZE)
        except OSError:
            pass
        # never block a Zenoh thread on a full pipe (its lines are then dropped): the main thread holding the GIL
        # in a long call (Rerun's disconnect after its file sink failed) kept the reader from reading, and Zenoh's
        # threads, blocked writing, from routing (a plant hung for good, 2 of 8 runs)
        os.set_blocking(w, False)
        os.dup2(w, 1)
        os.close(w)
        self.r = r
        sys.stdout = io.TextIOWrapper(io.FileIO(self.out, "w", closefd=False), encoding=sys.stdout.encoding,
                                      errors=sys.stdout.errors, line_buffering=True)
        self.thread = threading.Thread(target=self._read, name="acl-log", daemon=True)
        self.thread.start()
        ours = f"{ACL_TARGET}=trace"
        if os.environ.get("RUST_LOG"):  # the operator's own filter is kept, with the ACL's target added
            os.environ["RUST_LOG"] = f"{os.environ['RUST_LOG']},{ours}"
        import zenoh
        zenoh.init_log_from_env_or(ours)

    def _read(self) -> None:
        rest = b""
        while True:
            try:
                chunk = os.read(self.r, 1 << 16)
            except OSError:
                return
            if not chunk:
                return
            *lines, rest = (rest + chunk).split(b"\n")
            passed = []
            with self.lock:
                for raw in lines:
                    text = raw.decode("utf-8", "replace")
                    if not self.denials.feed(text) and ACL_TARGET not in text:  # not a line cut by a full pipe
                        passed.append(raw + b"\n")
            if passed:
                try:
                    os.write(self.out, b"".join(passed))
                except OSError:
                    pass

    def summary(self) -> dict:
        with self.lock:
            return self.denials.summary()

    def close(self) -> None:
        """Zenoh's later lines go to /dev/null (a full pipe with no reader would block its threads)."""
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, 1)
        os.close(null)


def watch_denials(log, clock=None, counted_in: str = "") -> DenialWatch:
    """Make this process's ACL denials visible: a warning line for the first of each kind, and a count
    (:meth:`DenialWatch.summary`). Call before the Zenoh session is opened."""
    w = DenialWatch(log, clock, counted_in)
    atexit.register(w.close)
    return w
