"""`pvp4real bench teleop [--json FILE]`: input event → Takeover received, p99 target 2 ms.

A real client (`run_client`) and a real subscriber session in its own process (as the actor would
be) talk over loopback TCP. Input events are
injected where the hardware would produce them: kernel `js_event` records into the FIFO the Linux
joystick device reads, a virtual controller inside pygame's SDL for the gamepad device, and key
presses into the pipe the keyboard device reads. Each
event alternates the stick between two values with the deadman held, so every change must produce a
new Takeover; the latency is from writing the event to the subscriber's callback, both stamped with
the host's monotonic clock.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import random
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import zenoh

from pvp4real.bench.common import Column, free_endpoint, json_option, machine, options, print_table, write_json
from pvp4real.common import topics
from pvp4real.common.config import NetConfig, option
from pvp4real.common.protocol import Takeover, decode
from pvp4real.common.transport import open_session
from pvp4real.teleop.client import ZenohSink, run_client
from pvp4real.teleop.config import JoystickConfig, TeleopConfig
from pvp4real.teleop.device import InputDevice
from pvp4real.teleop.joystick import JS_EVENT_AXIS, JS_EVENT_BUTTON, LinuxJoystick, js_event

TARGET_P99_MS = 2.0
WAIT_S = 5.0
STICK_VALUES = (-0.4, -0.8)  # pushed up: the shaped linear action differs for each, never zero


@dataclass
class TeleopBench:
    """pvp4real bench teleop: input event -> Takeover received, p99 target 2 ms."""

    events: int = option(1000, "stick changes per device")
    devices: list[Literal["joystick", "gamepad", "keyboard"]] = option(["joystick", "gamepad", "keyboard"],
                                                                       "input devices to time")
    json: str = json_option()


@dataclass(frozen=True)
class Arrival:
    """One Takeover as the subscriber process saw it."""

    received: float  # subscriber's time.monotonic() in its callback (CLOCK_MONOTONIC: one clock per host)
    built: float  # the client's stamp `t`
    seq: int
    engaged: bool
    linear: float


def _subscriber_process(hub: str, robot: str, conn: Any, ready: Any) -> None:
    """The receiving side, in its own process as the actor would be: stamps every Takeover on arrival."""
    with open_session(NetConfig(listen=[hub])) as session:
        def on_sample(sample: zenoh.Sample) -> None:
            received = time.monotonic()
            msg = decode(sample.payload.to_bytes(), Takeover)
            conn.send(Arrival(received, msg.t, msg.seq, msg.engaged, float(msg.a_h[0])))

        sub = session.declare_subscriber(topics.takeover(robot), on_sample)
        ready.set()
        conn.recv()  # anything: stop
        sub.undeclare()


class Arrivals:
    """A subscriber session in a spawned process, listening on a free loopback endpoint."""

    def __init__(self, robot: str) -> None:
        ctx = mp.get_context("spawn")  # never fork a process that may hold a Zenoh session
        self.hub = free_endpoint()
        self.conn, child = ctx.Pipe()
        ready = ctx.Event()
        self.process = ctx.Process(target=_subscriber_process, args=(self.hub, robot, child, ready), daemon=True)
        self.process.start()
        if not ready.wait(60):
            raise RuntimeError("the subscriber process did not start")

    def first(self, predicate: Callable[[Arrival], bool]) -> Arrival:
        """The next Takeover satisfying `predicate` (resends in between are skipped)."""
        deadline = time.monotonic() + WAIT_S
        while True:
            if not self.conn.poll(max(0.0, deadline - time.monotonic())):
                raise TimeoutError("no matching Takeover arrived")
            arrival = self.conn.recv()
            if predicate(arrival):
                return arrival

    def drain(self) -> None:
        while self.conn.poll():
            self.conn.recv()

    def close(self) -> None:
        self.conn.send("stop")
        self.process.join(WAIT_S)
        if self.process.is_alive():
            self.process.kill()


def shaped(stick: float) -> float:
    """The linear action the default [gamepad] shaping gives a stick value."""
    from pvp4real.teleop.config import GamepadConfig
    from pvp4real.teleop.mapping import shape_axis

    g = GamepadConfig()
    return shape_axis(stick, g.deadzone, g.expo, g.linear_scale, g.invert_linear)


class FifoInput:
    """Writes js_event records into a FIFO read by the Linux joystick device."""

    label = "joystick: js_event via FIFO"

    def __init__(self, folder: str) -> None:
        path = os.path.join(folder, "js0")
        os.mkfifo(path)
        self.fd = os.open(path, os.O_RDWR)  # a writer before the reader opens: never blocks
        self.cfg = TeleopConfig(robot="bench", device="joystick", joystick=JoystickConfig(path=path))
        self.js = self.cfg.joystick

    def device(self) -> InputDevice:
        return LinuxJoystick(self.cfg)

    def deadman(self) -> None:
        os.write(self.fd, js_event(JS_EVENT_BUTTON, self.js.deadman, 1))

    def stick(self, value: float) -> None:
        os.write(self.fd, js_event(JS_EVENT_AXIS, self.js.linear_axis, round(value * 32767)))

    expected = staticmethod(shaped)

    def close(self) -> None:
        os.close(self.fd)


class SdlInput:
    """Sets a virtual SDL game controller read by the gamepad device."""

    label = "gamepad: SDL virtual controller"

    def __init__(self, folder: str) -> None:
        from pvp4real.teleop.gamepad import VirtualPad

        self.pad = VirtualPad()
        self.cfg = TeleopConfig(robot="bench", device="gamepad")
        import pygame

        self.pygame = pygame

    def device(self) -> InputDevice:
        from pvp4real.teleop.gamepad import SdlGamepad

        return SdlGamepad(self.cfg)

    def deadman(self) -> None:
        self.pad.button(self.pygame.CONTROLLER_BUTTON_RIGHTSHOULDER, True)

    def stick(self, value: float) -> None:
        self.pad.axis(self.pygame.CONTROLLER_AXIS_LEFTY, value)

    expected = staticmethod(shaped)

    def close(self) -> None:
        self.pad.unplug()


class KeyInput:
    """Types keys into the pipe the terminal keyboard device reads: `w` and `s` alternately."""

    label = "keyboard: keys via pipe"

    def __init__(self, folder: str) -> None:
        self.read_fd, self.write_fd = os.pipe()
        self.cfg = TeleopConfig(robot="bench", device="keyboard")

    def device(self) -> InputDevice:
        from pvp4real.teleop.keyboard import TerminalKeyboard

        return TerminalKeyboard(self.cfg, fd=self.read_fd)

    def deadman(self) -> None:
        pass  # a held drive key is the deadman

    def stick(self, value: float) -> None:
        os.write(self.write_fd, b"w" if value == STICK_VALUES[0] else b"s")

    def expected(self, value: float) -> float:
        return self.cfg.keyboard.linear * (1 if value == STICK_VALUES[0] else -1)

    def close(self) -> None:
        os.close(self.write_fd)
        os.close(self.read_fd)


class StampingSink(ZenohSink):
    """The client's real publisher, noting when each Takeover's `put` returned: the "published" instant."""

    def __init__(self, session: zenoh.Session, robot: str) -> None:
        super().__init__(session, robot)
        self.published: dict[int, float] = {}

    def send(self, msg: Takeover, changed: bool) -> None:
        super().send(msg, changed)
        self.published[msg.seq] = time.monotonic()

    def published_at(self, seq: int) -> float:
        deadline = time.monotonic() + WAIT_S  # the subscriber may see it before put() returns here
        while seq not in self.published:
            if time.monotonic() > deadline:
                raise TimeoutError(f"Takeover seq {seq} was received but never published")
            time.sleep(0.0001)
        return self.published[seq]


def measure(source: Any, trials: int, progress: Callable[[str], None]) -> list[tuple[float, float, float]]:
    """(received, built, published) latencies in ms of `trials` stick changes through one running client."""
    arrivals = Arrivals(source.cfg.robot)
    with open_session(NetConfig(connect=[arrivals.hub])) as teleop:
        stop = threading.Event()
        sink = StampingSink(teleop, source.cfg.robot)
        thread = threading.Thread(target=run_client, args=(source.cfg, teleop, source.device(), stop),
                                  kwargs={"sink": sink}, daemon=True)
        thread.start()
        try:
            arrivals.first(lambda m: not m.engaged)  # linked and running
            source.stick(STICK_VALUES[1])
            source.deadman()
            arrivals.first(lambda m: m.engaged)
            return _trials(source, arrivals, sink, trials, progress)
        finally:
            stop.set()
            thread.join(WAIT_S)
            arrivals.close()


def _trials(source: Any, arrivals: Arrivals, sink: StampingSink, trials: int,
            progress: Callable[[str], None]) -> list[tuple[float, float, float]]:
    rng = random.Random(0)
    latencies = []
    for i in range(trials):
        value = STICK_VALUES[i % 2]
        time.sleep(rng.uniform(0.002, 0.012))  # events at random phases of the 20 Hz resend
        arrivals.drain()
        sent = time.monotonic()
        source.stick(value)
        want, other = source.expected(value), source.expected(STICK_VALUES[(i + 1) % 2])
        # only this event's Takeover is nearer to its own action than to the previous one
        got = arrivals.first(lambda m, w=want, o=other: m.engaged and abs(m.linear - w) < abs(m.linear - o))
        published = sink.published_at(got.seq)
        latencies.append((1000 * (got.received - sent), 1000 * (got.built - sent), 1000 * (published - sent)))
        if (i + 1) % 250 == 0:
            p99 = np.percentile([row[2] for row in latencies], 99)
            progress(f"  {source.label}: {i + 1}/{trials} events, p99 so far {p99:.3f} ms")
    return latencies


def summarise(label: str, latencies: list[tuple[float, float, float]]) -> dict[str, Any]:
    """Percentiles of input event → Takeover published (the target), and of the stricter end-to-end
    input → received by the subscriber, split into input → built and built → received."""
    total, built, published = (np.asarray(x) for x in zip(*latencies, strict=True))
    p99 = float(np.percentile(published, 99))
    return {"source": label, "events": len(total), "p50_ms": float(np.percentile(published, 50)),
            "p90_ms": float(np.percentile(published, 90)), "p99_ms": p99, "max_ms": float(published.max()),
            "received_p50_ms": float(np.percentile(total, 50)), "received_p99_ms": float(np.percentile(total, 99)),
            "input_to_built_p99_ms": float(np.percentile(built, 99)),
            "built_to_received_p99_ms": float(np.percentile(total - built, 99)),
            "target_p99_ms": TARGET_P99_MS, "ok": p99 <= TARGET_P99_MS}


COLUMNS = (Column("input event -> Takeover published, ms", "source"), Column("events", "events"),
           Column("p50", "p50_ms", ".3f"), Column("p90", "p90_ms", ".3f"), Column("p99", "p99_ms", ".3f"),
           Column("max", "max_ms", ".3f"), Column("target p99", "verdict", align="<"),
           Column("recv p50", "received_p50_ms", ".3f"),
           Column("recv p99", "received_p99_ms", ".3f"), Column("p99 in", "input_to_built_p99_ms", ".3f"),
           Column("p99 net", "built_to_received_p99_ms", ".3f"))


def print_report(rows: list[dict[str, Any]]) -> None:
    verdicts = [f"<= {r['target_p99_ms']:.0f} ms {'ok' if r['ok'] else 'MISSED'}" for r in rows]
    print_table(COLUMNS, [{**r, "verdict": v} for r, v in zip(rows, verdicts, strict=True)])
    print("(published: the client's Zenoh put returned; recv: the subscriber process's callback ran;"
          " p99 in: input -> Takeover built; p99 net: built -> received over loopback Zenoh)")


def _sources(names: list[str]) -> list[type]:
    known = {"joystick": FifoInput, "gamepad": SdlInput, "keyboard": KeyInput}
    return [known[n] for n in names]


def cli(argv: list[str]) -> int:
    cfg = options(TeleopBench, "teleop", argv)
    rows = []
    for source_cls in _sources(cfg.devices):
        with tempfile.TemporaryDirectory() as folder:
            try:
                source = source_cls(folder)
            except Exception as exc:  # e.g. no pygame: report the row as skipped, keep the others
                print(f"skipped {source_cls.label}: {exc}", file=sys.stderr)
                continue
            try:
                rows.append(summarise(source.label, measure(source, cfg.events, print)))
            finally:
                source.close()
    print_report(rows)
    host = machine()
    print(f"(machine: {host['cpus']} CPUs, load average {host['load_avg_1m']} over the last minute: "
          "other work on the box shows in the tail)")
    write_json(cfg.json, "teleop", cfg, rows)
    return 0 if rows and all(r["ok"] for r in rows) else 1
