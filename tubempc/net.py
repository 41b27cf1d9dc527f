"""Zenoh sessions for the agent and plant processes: configuration and a single event inbox.

Every Zenoh callback only pushes (kind, key, bytes) into one queue; the process's
main thread decodes and acts, so all control runs on one thread and every
rejected message is counted in one place.
"""
from __future__ import annotations

import json
import re
import os
import queue
import socket
import threading
from contextlib import closing

import zenoh


class NetError(RuntimeError):
    pass


STOP = threading.Event()  # set by SIGTERM/SIGINT; the main loops stop at their next wait


class Stopped(KeyboardInterrupt):
    """The process was asked to stop (signal); raised only at a wait, never mid-computation."""


def _why(exc: Exception) -> str:
    """Zenoh's error text on one line, without the Rust source locations."""
    text = " ".join(str(exc).split())
    return re.sub(r"\s*at /\S+\.rs:\d+\.?", "", text).strip() or type(exc).__name__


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
    return conf


def open_session(conf: zenoh.Config) -> zenoh.Session:
    try:
        return zenoh.open(conf)
    except Exception as exc:  # noqa: BLE001
        raise NetError(f"cannot open a Zenoh session: {_why(exc)}") from None


def publisher(session: zenoh.Session, key: str):
    """A publisher that never drops: BLOCK congestion control (the default DROP loses messages when a
    router's queue fills, which stalls a lockstep run) and express (no batching delay)."""
    return session.declare_publisher(key, express=True, congestion_control=zenoh.CongestionControl.BLOCK)


def worth_logging(count: int) -> bool:
    """Log the first ten rejected messages, then every hundredth: a flood must not flood the log."""
    return count <= 10 or count % 100 == 0


class Inbox:
    """One FIFO of raw events from every Zenoh callback of a process."""

    def __init__(self):
        self.q: queue.Queue = queue.Queue()

    def sink(self, kind: str):
        def cb(sample):
            try:
                self.q.put((kind, str(sample.key_expr), sample.payload.to_bytes(), sample.kind))
            except Exception:  # noqa: BLE001 - a callback must never raise into Zenoh
                pass
        return cb

    def get(self, timeout: float):
        if STOP.is_set():
            raise Stopped("interrupted")
        try:
            return self.q.get(timeout=max(timeout, 0.0))
        except queue.Empty:
            return None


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
