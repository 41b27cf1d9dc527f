"""Zenoh sessions for the agent and plant processes: configuration and a single event inbox.

Every Zenoh callback only pushes (kind, key, bytes) into one inbox (urgent lane first); the process's
main thread decodes and acts, so all control runs on one thread and every
rejected message is counted in one place.
"""
from __future__ import annotations

import collections
import json
import os
import queue
import re
import socket
import threading
from contextlib import closing

import zenoh

from tubempc.protocol.actions import (Answer, Finish, Log, Observe, Publish, Query, Serve, Subscribe, Token,
                                      Unsubscribe, Watch)


class NetError(RuntimeError):
    pass


STOP = threading.Event()  # set by SIGTERM/SIGINT; the main loops stop at their next wait


class Stopped(KeyboardInterrupt):
    """The process was asked to stop (signal); raised only at a wait, never mid-computation."""


def _why(exc: Exception) -> str:
    """Zenoh's error text on one line, without the Rust source locations."""
    text = " ".join(str(exc).split())
    return re.sub(r"\s*at /\S+\.rs:\d+\.?", "", text).strip() or type(exc).__name__


_WAIT_BEFORE_DROP = "transport/link/tx/queue/congestion_control/drop/wait_before_drop"
WAIT_BEFORE_DROP_US = 20000  # a droppable (realtime) message waits up to 20 ms for a full queue before it is dropped:
# long enough that a CPU-starved sender loses nothing (1 ms lost plans), short enough that a partitioned peer costs
# a publisher at most 20 ms per message


_DATA_QUEUE = "transport/link/tx/queue/size/data"
DATA_QUEUE_BATCHES = 16  # a realtime message is dropped only when 16 batches wait for the link (Zenoh's default: 2)


def config(listen: list[str], connect: list[str], config_file: str | None = None,
           mode: str | None = None) -> zenoh.Config:
    """A Zenoh config: the JSON5 file (or $ZENOH_CONFIG) if given, else an embedded default
    (peer, multicast scouting off); --listen/--connect/--mode override either."""
    path = config_file or os.environ.get("ZENOH_CONFIG")
    if path:
        try:
            conf = zenoh.Config.from_file(path)
        except Exception as exc:  # noqa: BLE001 - zenoh raises its own error type
            raise NetError(f"cannot load Zenoh config '{path}': {_why(exc)}") from None
    else:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
    try:
        if mode:
            conf.insert_json5("mode", json.dumps(mode))
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(listen))
        if connect:
            conf.insert_json5("connect/endpoints", json.dumps(connect))
    except Exception as exc:  # noqa: BLE001
        raise NetError(f"invalid --listen/--connect/--mode: {_why(exc)}") from None
    if conf.get_json(_WAIT_BEFORE_DROP) == "1000":  # Zenoh's default, 1 ms: too short on a busy machine
        conf.insert_json5(_WAIT_BEFORE_DROP, str(WAIT_BEFORE_DROP_US))
    if conf.get_json(_DATA_QUEUE) == "2":  # Zenoh's default: 2 batches, which a stalled sender fills in a burst
        conf.insert_json5(_DATA_QUEUE, str(DATA_QUEUE_BATCHES))
    return conf


def set_rt_priority(priority: int | None) -> None:
    """SCHED_FIFO at `priority` for the calling thread and the threads it starts from now on (open the Zenoh
    session after this call, so that its receive threads inherit it); a solver process forked before keeps
    SCHED_OTHER. None: unchanged. A refusal by the OS is a NetError of one line."""
    if priority is None:
        return
    if not 1 <= priority <= 99:
        raise NetError(f"--rt-priority {priority}: SCHED_FIFO priorities are 1 to 99")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        raise NetError(f"--rt-priority {priority}: the OS refused SCHED_FIFO ({exc.strerror}; it needs root or "
                       "CAP_SYS_NICE, or an RLIMIT_RTPRIO of at least the priority)") from None


def check_rt_priority(priority: int | None) -> None:
    """NetError of one line if this process could not set SCHED_FIFO at `priority` (tried in a passing thread)."""
    if priority is None:
        return
    err: list[NetError] = []

    def probe() -> None:
        try:
            set_rt_priority(priority)
        except NetError as exc:
            err.append(exc)
    t = threading.Thread(target=probe, name="tubempc-rt-probe")
    t.start()
    t.join()
    if err:
        raise err[0]


class normal_priority:
    """SCHED_OTHER for the calling thread within the block (and for the threads started in it), then back."""

    def __enter__(self):
        self._policy, self._param = os.sched_getscheduler(0), os.sched_getparam(0)
        if self._policy != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        return self

    def __exit__(self, *exc) -> None:
        if self._policy != os.SCHED_OTHER:
            os.sched_setscheduler(0, self._policy, self._param)


def open_session(conf: zenoh.Config) -> zenoh.Session:
    try:
        return zenoh.open(conf)
    except Exception as exc:  # noqa: BLE001
        raise NetError(f"cannot open a Zenoh session: {_why(exc)}") from None


def publisher(session: zenoh.Session, key: str, droppable: bool = False, express: bool = True):
    """Express: sent at once in a batch of its own; else batched with what is queued with it (a burst of
    plans then takes one queue slot, not one each). Not droppable: BLOCK congestion control (DROP loses
    messages when a queue fills, which stalls a lockstep run). Droppable (realtime data): DROP, so that a
    peer cut off by a partition cannot block the publisher, and through it everyone else."""
    cc = zenoh.CongestionControl.DROP if droppable else zenoh.CongestionControl.BLOCK
    return session.declare_publisher(key, express=express, congestion_control=cc)


class Inbox:
    """The raw events of every Zenoh callback of a process, ("msg", key, bytes) or ("live", key, alive),
    in two FIFO lanes: the urgent one (the feedback path) is always handed out first, so that a state or
    a command never waits behind the plans and solutions that arrived before it.  The lanes are deques;
    a C `SimpleQueue` holds one token per event, so that a wait and a wake-up cost no Python-level lock."""

    def __init__(self):
        self._tokens: queue.SimpleQueue = queue.SimpleQueue()
        self._urgent: collections.deque = collections.deque()
        self._normal: collections.deque = collections.deque()
        self.on_urgent = None  # handler(key, data) run on Zenoh's receive thread instead of the urgent lane
        self.on_lazy = None  # handler(key, data) of a lazy subscription's messages (the normal lane without one)

    def put(self, event, urgent: bool = False) -> None:
        (self._urgent if urgent else self._normal).append(event)  # before its token: a token always finds one
        self._tokens.put(None)

    def message_sink(self, sample, urgent: bool = False) -> None:
        try:
            self.put(("msg", str(sample.key_expr), sample.payload.to_bytes()), urgent)
        except Exception:  # noqa: BLE001 - a callback must never raise into Zenoh
            pass

    def urgent_sink(self, sample) -> None:
        """The feedback path: handed to `on_urgent` on the subscription's callback thread (zenoh-python runs a
        subscription's callbacks on a Python thread of its own; measured cheaper than Zenoh's receive threads
        calling Python directly, BENCHMARKS.md), so the loop is not woken for it; else queued first.  An
        exception of the handler goes to the loop as ("error", key, exc)."""
        self._hand(self.on_urgent, sample, True)

    def lazy_sink(self, sample) -> None:
        """A lazy subscription's message (`Subscribe.lazy`): to `on_lazy` on the callback thread, which may keep
        it for the loop's next pass; else queued like any other."""
        self._hand(self.on_lazy, sample, False)

    def _hand(self, handler, sample, urgent: bool) -> None:
        if handler is None:
            self.message_sink(sample, urgent)
            return
        key = ""
        try:
            key = str(sample.key_expr)
            handler(key, sample.payload.to_bytes())
        except BaseException as exc:  # noqa: BLE001 - a callback must never raise into Zenoh
            self.put(("error", key, exc))

    def liveliness_sink(self, sample) -> None:
        try:
            self.put(("live", str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))
        except Exception:  # noqa: BLE001
            pass

    def urgent_waiting(self) -> bool:
        return bool(self._urgent)

    def get(self, timeout: float | None):
        """The next event, urgent first, waiting at most `timeout` s (None: do not wait)."""
        if STOP.is_set():
            raise Stopped("interrupted")
        try:
            if timeout is None or timeout <= 0.0:
                self._tokens.get_nowait()
            else:
                self._tokens.get(timeout=min(timeout, 0.5))
        except queue.Empty:
            return None
        return self._urgent.popleft() if self._urgent else self._normal.popleft()


class Shell:
    """Carries out a protocol session's actions on one Zenoh session (transport only)."""

    QUERY_TIMEOUT = 2.0

    def __init__(self, session: zenoh.Session, log, observer=None):
        self.s, self.log, self.observer = session, log, observer
        self.inbox = Inbox()
        self.decls: list = []
        self.pubs: dict[tuple[str, bool], object] = {}
        self.subscribed: set[str] = set()
        self.watched: set[str] = set()  # one liveliness subscriber per key: its events reach every session anyway
        self.refs: dict[str, int] = {}  # key -> Subscribes not yet undone (the sessions of a process share one)
        self.subscribers: dict[str, object] = {}
        self._declaring = threading.Lock()  # publishers are declared by the loop and by the feedback handler
        self.finished = None  # the first Finish action
        self.answers: list = []  # Answer actions, sent together by the host (agents.session.commands_message)

    def perform(self, actions, on_replies=None) -> list:
        """Carry out `actions` in order; replies of a Query go to on_replies(replies) whose
        actions are carried out too."""
        for a in actions:
            match a:
                case Publish():
                    self.publish(a)
                case Answer():
                    self.answers.append(a)
                case Subscribe():
                    self.refs[a.key] = self.refs.get(a.key, 0) + 1
                    if a.key not in self.subscribed:
                        self.subscribed.add(a.key)
                        sink = self.inbox.urgent_sink if a.urgent else self.inbox.lazy_sink if a.lazy \
                            else self.inbox.message_sink
                        sub = self.subscribers[a.key] = self.s.declare_subscriber(a.key, sink)
                        self.decls.append(sub)
                case Unsubscribe():
                    self.refs[a.key] = self.refs.get(a.key, 0) - 1
                    if self.refs[a.key] <= 0 and a.key in self.subscribed:
                        del self.refs[a.key]
                        self.subscribed.discard(a.key)
                        sub = self.subscribers.pop(a.key)
                        self.decls.remove(sub)
                        sub.undeclare()
                case Watch():
                    # the sessions of a process share one (25 hosted sessions, each watching alive/agent/*, made
                    # every token's event reach each session 25 times: 62500 calls a run of grid100 per process)
                    if a.key not in self.watched:
                        self.watched.add(a.key)
                        self.decls.append(self.s.liveliness().declare_subscriber(a.key, self.inbox.liveliness_sink,
                                                                                 history=True))
                case Token():
                    self.decls.append(self.s.liveliness().declare_token(a.key))
                case Serve():
                    self.decls.append(self.s.declare_queryable(a.key, lambda q, k=a.key, d=a.data: q.reply(k, d)))
                case Query():
                    get = self.s.liveliness().get if a.liveliness else self.s.get
                    replies = [(str(r.ok.key_expr), r.ok.payload.to_bytes())
                               for r in get(a.selector, timeout=self.QUERY_TIMEOUT) if r.ok is not None]
                    if on_replies is not None:
                        self.perform(on_replies(replies), on_replies)
                case Log():
                    getattr(self.log, "warning" if a.level == "WARN" else "info")("%s", a.text)
                    if self.observer is not None and a.observe:
                        self.observer.event(a.text.removeprefix("plant: "), a.level, t=a.t)
                case Observe():
                    if self.observer is not None:
                        getattr(self.observer, a.what)(*a.args)
                case Finish():
                    if self.finished is None:
                        self.finished = a
                case _:
                    raise TypeError(f"unknown action {a!r}")

    def publish(self, a: Publish) -> None:
        pub = self.pubs.get((a.key, a.droppable, a.urgent))
        if pub is None:
            pub = self._publisher(a)
        pub.put(a.data)

    def _publisher(self, a):
        with self._declaring:
            k = (a.key, a.droppable, a.urgent)
            if k not in self.pubs:
                self.pubs[k] = publisher(self.s, a.key, a.droppable, a.urgent)
                self.decls.append(self.pubs[k])
            return self.pubs[k]

    def close(self) -> None:
        for d in reversed(self.decls):
            try:
                d.undeclare()
            except Exception:  # noqa: BLE001 - already gone with the session
                pass
        self.decls.clear()
        self.pubs.clear()


def free_ports(n: int) -> list[int]:
    """n distinct free TCP ports on loopback."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            with closing(s):
                pass
