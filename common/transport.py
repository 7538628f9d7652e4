"""Zenoh sessions, publishers with the QoS of each stream, liveliness, matching (docs/how-it-works.md, "What travels").

Open sessions with `with open_session(cfg) as session:`; declare publishers once with
`declare_publisher(session, key, STREAM)`. Callbacks handed to Zenoh must neither block nor call
Zenoh: put the sample into a channel and let a thread of yours do the work.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from pvp4real.common.config import ConfigError, NetConfig, endpoint_is_loopback

log = logging.getLogger("pvp4real.transport")
DEFAULT_LISTEN = ["tcp/127.0.0.1:0"]
SECURE_PROTOCOLS = ("tls", "quic")  # TLS links; the rest (tcp, udp, ws, ...) are plaintext
INSECURE_REPEAT_S = 60.0  # an --insecure process repeats its warning this often while its session is open
SECURE_HINT = ("use the secure configs of deploy/ (deploy/fleet.py, --zenoh-config; docs/real-robot.md), "
               "or pass --insecure to accept an open network")


@dataclass(frozen=True)
class StreamQoS:
    """How one stream is sent (one row of docs/how-it-works.md's table of streams)."""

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
    bound_link_buffers(conf, net.link_buffer_kib)
    return conf


LINK_BUFFER_KEYS = tuple(f"transport/link/{proto}/{buf}" for proto in ("tcp", "tls")
                         for buf in ("so_sndbuf", "so_rcvbuf"))


def bound_link_buffers(conf: zenoh.Config, kib: int) -> None:
    """Every TCP/TLS link's socket send and receive buffers to `kib` KiB, unless the config sets its own (0:
    leave the system's autotuning). Autotuned, a link carrying Weights keeps up to hundreds of KB in flight,
    and at the bottleneck of a WiFi hop Takeovers on other links queue behind all of it; a small receive
    buffer caps the peer's window, so the bytes in flight, and the segments TCP builds, at about `kib` KiB."""
    if kib <= 0:
        return
    for key in LINK_BUFFER_KEYS:
        if _json(conf, key) is None:
            conf.insert_json5(key, json.dumps(kib * 1024))


def open_session(net: NetConfig) -> zenoh.Session:
    """Opens a session; use it as a context manager so every declared entity is closed at exit.

    Refuses (InsecureEndpointError) an exposed config without `net.insecure`: see `check_exposure`."""
    if net.zenoh_config and not Path(net.zenoh_config).is_file():
        raise FileNotFoundError(f"zenoh_config: no such file {net.zenoh_config}")
    conf = zenoh_config(net)
    warning = check_exposure(conf, net.mode, net.insecure)
    session = zenoh.open(conf)
    if warning:
        warn_while_open(session, warning)
    return session


# ------------------------------------------------------------------------------------------ exposure
class InsecureEndpointError(ConfigError):
    """A non-loopback endpoint without TLS + mTLS + user/password, and no `--insecure`."""


is_loopback = endpoint_is_loopback  # True for an endpoint only this machine can reach


def _json(conf: zenoh.Config, key: str) -> Any:
    try:
        return json.loads(conf.get_json(key))
    except (zenoh.ZError, ValueError):
        return None


def _endpoints(conf: zenoh.Config, side: str, mode: str) -> list[str]:
    raw = _json(conf, f"{side}/endpoints")
    if isinstance(raw, dict):  # zenoh's default: one list per mode
        raw = raw.get(mode, [])
    return [str(e) for e in raw or []]


def link_gaps(conf: zenoh.Config, side: str) -> list[str]:
    """What the config lacks for an authenticated TLS link on `side` ("listen" or "connect"); [] when none."""
    tls = _json(conf, "transport/link/tls") or {}
    auth = _json(conf, "transport/auth/usrpwd") or {}
    gaps = []
    if not tls.get("root_ca_certificate"):
        gaps.append("no tls root_ca_certificate")
    if tls.get("enable_mtls") is not True:
        gaps.append("tls enable_mtls is not true")
    if not (tls.get(f"{side}_certificate") and tls.get(f"{side}_private_key")):
        gaps.append(f"no tls {side}_certificate/{side}_private_key")
    if side == "connect" and tls.get("verify_name_on_connect") is False:
        gaps.append("tls verify_name_on_connect is false")
    if side == "connect" and not (auth.get("user") and auth.get("password")):
        gaps.append("no usrpwd user/password")
    if side == "listen" and not auth.get("dictionary_file"):
        gaps.append("no usrpwd dictionary_file")
    return gaps


def security_issues(conf: zenoh.Config, mode: str) -> list[str]:
    """Each way this config is reachable beyond loopback without TLS + mTLS + user/password ([]: safe)."""
    issues = []
    for side, verb in (("listen", "listens on"), ("connect", "connects to")):
        gaps = link_gaps(conf, side)
        for endpoint in _endpoints(conf, side, mode):
            if is_loopback(endpoint):
                continue
            if not endpoint.startswith(tuple(p + "/" for p in SECURE_PROTOCOLS)):
                issues.append(f"{verb} {endpoint} without TLS")
            elif gaps:
                issues.append(f"{verb} {endpoint} with {', '.join(gaps)}")
    if _json(conf, "scouting/multicast/enabled") is True and link_gaps(conf, "connect"):
        issues.append("multicast scouting joins the LAN without TLS + mTLS + user/password")
    return issues


def _warning_text(issues: list[str]) -> str:
    return (f"INSECURE: {'; '.join(issues)[:300]}: anyone on that network can read the robots' data, "
            "drive them and push weights (--insecure)")


def check_exposure(conf: zenoh.Config, mode: str, insecure: bool) -> str:
    """Raises InsecureEndpointError for an exposed config unless `insecure`; returns its warning ("" if safe)."""
    issues = security_issues(conf, mode)
    if issues and not insecure:
        raise InsecureEndpointError(f"refusing to start: it {issues[0]}; {SECURE_HINT}")
    return _warning_text(issues) if issues else ""


def security_warning(net: NetConfig) -> str:
    """The warning an --insecure process shows (the actor puts it in Status.warning); "" when not exposed."""
    issues = security_issues(zenoh_config(net), net.mode)
    return _warning_text(issues) if issues else ""


def warn_while_open(session: zenoh.Session, warning: str, every_s: float | None = None) -> threading.Thread:
    """Logs `warning` now and every `every_s` (INSECURE_REPEAT_S) seconds until the session closes."""
    log.warning(warning)
    period = INSECURE_REPEAT_S if every_s is None else every_s

    def repeat() -> None:
        last = time.monotonic()
        while not session.is_closed():
            time.sleep(min(period, 1.0))
            if not session.is_closed() and time.monotonic() - last >= period:
                log.warning(warning)
                last = time.monotonic()

    thread = threading.Thread(target=repeat, name="insecure-warning", daemon=True)
    thread.start()
    return thread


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
