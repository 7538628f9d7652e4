"""The takeover client: an input device turned into Takeover messages (docs/how-it-works.md).

Every change of the device's state is published at once (an engage must not wait for the next
resend); between changes the newest state is re-sent at `cfg.rate_hz` (>= 20 Hz), so the actor's
freshness deadline holds while the person keeps the deadman down. A device that is gone or silent
reports `connected=False`, which is always sent as `engaged=False`: never a stale engage. On exit one
last released Takeover goes out before the liveliness token is withdrawn.

`Takeover.t` is when the device state was read (`DeviceInput.read_at`), not when the message is composed
or sent: a teleop paused between reading and sending (a scheduler stall, SIGSTOP, a slow read) sends the
old reading with its old time, and the guard's sender clock finds it as old as it is. Just before the put,
a reading older than `cfg.takeover_deadline_s` is sent released instead (its old time kept: the guard
counts it stale and the robot stops), counted in `ClientStats.stale_readings`.

In-process use (tests, the demo): `run_client(cfg, session, device, stop_event)`.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import os
import re
import secrets
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any, Protocol, TextIO

import numpy as np
import zenoh

from pvp4real.common import topics, transport
from pvp4real.common.protocol import DecodeError, Status, Takeover, decode, encode
from pvp4real.common.recording import Recorder
from pvp4real.teleop.config import TeleopConfig
from pvp4real.teleop.device import DeviceInput, DeviceUnavailableError, InputDevice, make_device

DEVICE_MODULES = ("gamepad", "joystick", "keyboard", "simulated")
DISPLAY_PERIOD_S = 0.1


def load_devices() -> None:
    """Imports the device modules so each registers itself (a module not written yet is skipped)."""
    for name in DEVICE_MODULES:
        module = f"pvp4real.teleop.{name}"
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name != module:
                raise


class TakeoverSink(Protocol):
    """Where Takeover messages go: the Zenoh publisher, or the terminal in a dry run."""

    def send(self, msg: Takeover, changed: bool) -> None: ...

    def close(self) -> None: ...


class ZenohSink:
    """Publishes on `pvp4real/robot/<id>/takeover` with the Takeover QoS (REAL_TIME, express, DROP)."""

    def __init__(self, session: zenoh.Session, robot: str, recorder: Recorder | None = None) -> None:
        self.key = topics.takeover(robot)
        self.publisher = transport.declare_publisher(session, self.key, transport.TAKEOVER)
        self.recorder = recorder

    def send(self, msg: Takeover, changed: bool) -> None:
        data = encode(msg)
        self.publisher.put(data)
        if self.recorder is not None:  # after the put: recording never delays a Takeover
            self.recorder.write(self.key, "Takeover", data)

    def close(self) -> None:
        self.publisher.undeclare()


class PrintSink:
    """`--dry-run`: prints every change, and the re-sent state once a second, instead of publishing."""

    def __init__(self, out: TextIO | None = None, repeat_s: float = 1.0) -> None:
        self.out = out or sys.stdout
        self.repeat_s = repeat_s
        self.resent = 0
        self.last_print = -math.inf

    def send(self, msg: Takeover, changed: bool) -> None:
        now = time.monotonic()
        if not changed:
            self.resent += 1
            if now - self.last_print < self.repeat_s:
                return
        self.last_print = now
        note = "change" if changed else f"re-sent x{self.resent}"
        self.resent = 0
        self.out.write(f"would send {format_takeover(msg)}  ({note})\n")
        self.out.flush()

    def close(self) -> None:
        pass


def format_takeover(msg: Takeover) -> str:
    return (f"seq={msg.seq} engaged={msg.engaged!s:5} a_h=({msg.a_h[0]:+.3f}, {msg.a_h[1]:+.3f}) "
            f"estop={msg.estop!s:5} device={msg.device}")


@dataclass
class RobotView:
    """What the client knows of the robot: the newest Status and when it arrived (local clock)."""

    status: Status | None = None
    received_at: float = -math.inf
    bad: int = 0
    one_way_min: float = math.inf  # min(arrival - sender stamp): clock offset + best-case delay
    jitter_s: float = 0.0  # this Status's delay above the best case seen (no clock comparison needed)

    def age(self, now: float) -> float:
        return now - self.received_at

    def take(self, payload: bytes, now: float) -> None:
        try:
            status = decode(payload, Status)
        except DecodeError:
            self.bad += 1
            return
        self.status, self.received_at = status, now
        self.one_way_min = min(self.one_way_min, now - status.t)
        self.jitter_s = (now - status.t) - self.one_way_min


@dataclass
class ClientStats:
    """Counters of one client run (for tests, the bench and the display)."""

    sent: int = 0
    changes: int = 0
    stale_readings: int = 0  # engaged readings older than the deadline when sent, sent released
    last: Takeover | None = None


def default_teleop_id() -> str:
    """`<hostname>-<pid>-<4 hex>`: unique per process start, one key chunk (the liveliness token's last)."""
    host = re.sub(r"[^A-Za-z0-9_.-]", "_", socket.gethostname())[:40] or "teleop"
    return f"{host}-{os.getpid()}-{secrets.token_hex(2)}"


def takeover_of(state: DeviceInput, cfg: TeleopConfig, seq: int, teleop: str = "") -> Takeover:
    """The message for a device state: engaged only while connected and not e-stopped; a_h clamped."""
    engaged = bool(state.engaged and state.connected and not state.estop)
    action = np.nan_to_num(np.asarray(state.action, np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    a_h = np.clip(action, -1.0, 1.0).astype(np.float32) if engaged else np.zeros(2, np.float32)
    return Takeover(robot=cfg.robot, t=state.read_at, seq=seq, engaged=engaged, a_h=a_h,
                    device=cfg.device, estop=bool(state.estop), teleop=teleop or cfg.teleop_id,
                    sim_seq=int(state.sim_seq))


def same_intent(a: Takeover | None, b: Takeover) -> bool:
    return (a is not None and a.engaged == b.engaged and a.estop == b.estop and a.sim_seq == b.sim_seq
            and bool(np.array_equal(a.a_h, b.a_h)))


class Client:
    """One takeover client: device in, Takeover messages out, Status in for the display."""

    def __init__(self, cfg: TeleopConfig, session: zenoh.Session | None, device: InputDevice,
                 sink: TakeoverSink, display: Any = None, recorder: Recorder | None = None) -> None:
        self.cfg, self.session, self.device, self.sink, self.display = cfg, session, device, sink, display
        self.recorder = recorder
        self.teleop = cfg.teleop_id or default_teleop_id()
        self.period = 1.0 / cfg.rate_hz
        self.stats = ClientStats()
        self.robot = RobotView()
        self.state = DeviceInput(connected=False, detail="not polled yet")
        self._status_sub: Any = None
        self._next_send = -math.inf
        self._next_display = -math.inf

    def open(self) -> None:
        if self.session is not None:
            self._status_sub = self.session.declare_subscriber(
                topics.status(self.cfg.robot), zenoh.handlers.RingChannel(1))

    def step(self) -> None:
        """One iteration: wait for input (at most until the next resend), publish, refresh the display."""
        wake = self._next_send if self.display is None else min(self._next_send, self._next_display)
        timeout = max(0.0, wake - time.monotonic())
        self.state = self.device.poll(timeout)
        now = time.monotonic()
        msg = takeover_of(self.state, self.cfg, self.stats.sent, self.teleop)
        changed = not same_intent(self.stats.last, msg)
        if changed or now >= self._next_send:
            self.publish(msg, changed)
        self._take_status(now)
        if self.display is not None and now >= self._next_display:
            self._next_display = now + DISPLAY_PERIOD_S
            self.display.update(self.state, self.stats.last, self.robot, now)

    def publish(self, msg: Takeover, changed: bool) -> None:
        if msg.engaged and time.monotonic() - msg.t > self.cfg.takeover_deadline_s:
            msg = dataclasses.replace(msg, engaged=False, a_h=np.zeros(2, np.float32))
            self.stats.stale_readings += 1
        self.sink.send(msg, changed)
        self.stats.sent += 1
        self.stats.changes += int(changed)
        self.stats.last = msg
        self._next_send = time.monotonic() + self.period  # from the send, not the reading: an old one never floods

    def _take_status(self, now: float) -> None:
        if self._status_sub is None:
            return
        sample = self._status_sub.try_recv()
        if sample is not None:
            data = sample.payload.to_bytes()
            self.robot.take(data, now)
            if self.recorder is not None:
                self.recorder.write(str(sample.key_expr), "Status", data)

    def release(self) -> None:
        """The last word on exit: released, so the actor never holds a stale engage."""
        estop = self.stats.last.estop if self.stats.last is not None else False
        msg = takeover_of(DeviceInput(connected=False, estop=estop), self.cfg, self.stats.sent, self.teleop)
        self.publish(msg, not same_intent(self.stats.last, msg))

    def close(self) -> None:
        if self._status_sub is not None:
            self._status_sub.undeclare()
        self.sink.close()


def run_client(cfg: TeleopConfig, session: zenoh.Session | None, device: InputDevice,
               stop_event: threading.Event, display: Any = None, sink: TakeoverSink | None = None) -> ClientStats:
    """Runs the client until `stop_event` is set: connects and closes `device`, declares the publisher
    and the liveliness token `pvp4real/robot/<id>/alive/teleop/<teleop>` (both withdrawn on return); the
    teleop id is `cfg.teleop_id` or `<hostname>-<pid>-<4 hex>`, in every Takeover too.

    With `session=None` (dry run) nothing goes on the network and messages are printed. With
    `cfg.record` set, the Takeovers sent and the Status received go to that MCAP file."""
    device.connect()  # first: a device that cannot start leaves nothing declared behind
    recorder = Recorder(cfg.record) if cfg.record and not cfg.dry_run else None
    if sink is None:
        sink = PrintSink() if session is None or cfg.dry_run else ZenohSink(session, cfg.robot, recorder)
    client = Client(cfg, session, device, sink, display, recorder)
    token = transport.declare_token(session, topics.teleop_alive(cfg.robot, client.teleop)) if session else None
    try:
        client.open()
        while not stop_event.is_set():
            client.step()
    finally:
        try:
            client.release()
        finally:
            _close_all(device, client, token, display, recorder)
    return client.stats


def _close_all(device: InputDevice, client: Client, token: Any, display: Any, recorder: Recorder | None) -> None:
    device.close()
    client.close()
    if token is not None:
        token.undeclare()
    if display is not None:
        display.close()
    if recorder is not None:
        recorder.close()


def _needs_session(cfg: TeleopConfig) -> bool:
    # the simulated human reads SimState from the network even when its output is only printed
    return not cfg.dry_run or cfg.device == "simulated"


def _run(cfg: TeleopConfig, session: zenoh.Session | None, stop: threading.Event) -> ClientStats:
    from pvp4real.teleop.display import DeviceLog, TerminalDisplay

    device = make_device(cfg, session)
    display = DeviceLog() if cfg.dry_run else TerminalDisplay(cfg, session=session)  # session: which actors live
    return run_client(cfg, session, device, stop, display=display)


def _stop_on_signals(stop: threading.Event) -> dict[int, Any]:
    """Ctrl-C and SIGTERM end the loop between polls, so the last released Takeover always goes out."""
    def handler(signum: int, frame: Any) -> None:
        stop.set()

    return {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}


def main(cfg: TeleopConfig) -> int:
    """`pvp4real teleop`: runs until Ctrl-C or SIGTERM; 2 if the device cannot start."""
    load_devices()
    stop = threading.Event()
    previous = _stop_on_signals(stop)
    try:
        if _needs_session(cfg):
            with transport.open_session(cfg) as session:
                _run(cfg, session, stop)
        else:
            _run(cfg, None, stop)
    except DeviceUnavailableError as exc:
        print(f"pvp4real teleop: {exc}", file=sys.stderr)
        return 2
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
    print("pvp4real teleop: stopped (released)", file=sys.stderr)
    return 0
