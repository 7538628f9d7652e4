"""Zenoh sessions, publishers with the QoS of each stream, liveliness, matching (design §3).

Open sessions with `with open_session(cfg) as session:`; declare publishers once with
`declare_publisher(session, key, STREAM)`. Callbacks handed to Zenoh must neither block nor call
Zenoh: put the sample into a channel and let a thread of yours do the work.
"""

from __future__ import annotations

import json
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from pvp4real.common.config import NetConfig

DEFAULT_LISTEN = ["tcp/127.0.0.1:0"]


@dataclass(frozen=True)
class StreamQoS:
    """How one stream is sent (design §3's stream table)."""

    priority: zenoh.Priority
    congestion: zenoh.CongestionControl
    express: bool = False


TAKEOVER = StreamQoS(zenoh.Priority.REAL_TIME, zenoh.CongestionControl.DROP, express=True)
STEP = StreamQoS(zenoh.Priority.DATA, zenoh.CongestionControl.BLOCK)
WEIGHTS = StreamQoS(zenoh.Priority.DATA_LOW, zenoh.CongestionControl.BLOCK)
STATUS = StreamQoS(zenoh.Priority.DATA_LOW, zenoh.CongestionControl.DROP)
SIM_STATE = StreamQoS(zenoh.Priority.INTERACTIVE_HIGH, zenoh.CongestionControl.DROP, express=True)


def zenoh_config(net: NetConfig) -> zenoh.Config:
    """A Zenoh config from our fields: mode, endpoints, multicast scouting, lease (and an optional file)."""
    conf = zenoh.Config.from_file(net.zenoh_config) if net.zenoh_config else zenoh.Config()
    conf.insert_json5("mode", json.dumps(net.mode))
    if net.connect:
        conf.insert_json5("connect/endpoints", json.dumps(net.connect))
    if net.listen:
        conf.insert_json5("listen/endpoints", json.dumps(net.listen))
    elif not net.zenoh_config and net.mode != "client":
        # a default peer listens on every interface: keep it local unless told otherwise
        conf.insert_json5("listen/endpoints", json.dumps(DEFAULT_LISTEN))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(net.multicast_scouting))
    conf.insert_json5("transport/link/tx/lease", json.dumps(net.lease_ms))
    return conf


def open_session(net: NetConfig) -> zenoh.Session:
    """Opens a session; use it as a context manager so every declared entity is closed at exit."""
    if net.zenoh_config and not Path(net.zenoh_config).is_file():
        raise FileNotFoundError(f"zenoh_config: no such file {net.zenoh_config}")
    return zenoh.open(zenoh_config(net))


def declare_publisher(session: zenoh.Session, key: str, qos: StreamQoS) -> zenoh.Publisher:
    return session.declare_publisher(
        key, congestion_control=qos.congestion, priority=qos.priority, express=qos.express
    )


def declare_token(session: zenoh.Session, key: str) -> zenoh.LivelinessToken:
    """Announces that this process is alive; the token vanishes when the session closes or its lease ends."""
    return session.liveliness().declare_token(key)


def wait_matching(publisher: Any, timeout: float) -> bool:
    """Blocks until the publisher has a matching subscriber (True) or `timeout` seconds pass (False)."""
    matched = threading.Event()

    def on_status(status: zenoh.MatchingStatus) -> None:
        if status.matching:
            matched.set()

    listener = publisher.declare_matching_listener(on_status)
    try:
        if publisher.matching_status.matching:
            return True
        return matched.wait(timeout)
    finally:
        listener.undeclare()


class LivelinessWatch:
    """Tracks which liveliness tokens under a key expression are alive, including those declared before us."""

    def __init__(self, session: zenoh.Session, key_expr: str) -> None:
        self._alive: set[str] = set()
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._sub = session.liveliness().declare_subscriber(key_expr, self._on_sample, history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        with self._changed:
            key = str(sample.key_expr)
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(key)
            else:
                self._alive.discard(key)
            self._changed.notify_all()

    def alive(self) -> set[str]:
        with self._lock:
            return set(self._alive)

    def wait(self, predicate: Any, timeout: float) -> bool:
        """Waits until `predicate(alive_keys)` holds; False on timeout."""
        with self._changed:
            return self._changed.wait_for(lambda: predicate(self._alive), timeout)

    def close(self) -> None:
        self._sub.undeclare()
