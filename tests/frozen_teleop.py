"""A teleop process for tests: the real client (`teleop.client.run_client`, Zenoh sink) driven by stdin, that
can freeze itself (SIGSTOP) between reading its device and sending the Takeover.

`python -m tests.frozen_teleop HUB TELEOP_ID`; stdin lines: `engage X Y`, `release`, `freeze-read X Y` (the
next reading is engaged with X Y; the process stops right after reading it, before the client composes the
Takeover; later readings are released), `freeze-send X Y` (the same, but it stops inside the sink, after the
client's own freshness check, just before the put; that reading is taken at least 30 ms after the previous put,
so the previous Takeover goes stale before this one can arrive). Before each freeze it prints `frozen READ_AT`
(monotonic); a `freeze-send` also prints `last-put T` (when the Takeover before it was put: the last one
before the freeze) and, once resumed, `put-frozen T` (when the frozen one was put)."""

from __future__ import annotations

import os
import signal
import sys
import threading
import time

import numpy as np

from pvp4real.common.config import NetConfig
from pvp4real.common.protocol import Takeover
from pvp4real.common.transport import open_session
from pvp4real.teleop.client import ZenohSink, run_client
from pvp4real.teleop.config import TeleopConfig
from pvp4real.teleop.device import DeviceInput, InputDevice

SEND_GAP_S = 0.03


class StdinDevice(InputDevice):
    name = "scripted"

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.changed = threading.Event()
        self.state = DeviceInput()
        self.pending: tuple[str, DeviceInput] | None = None  # (mode, the reading to freeze on)

    def connect(self) -> None:
        threading.Thread(target=self._read_stdin, daemon=True).start()

    def _read_stdin(self) -> None:
        for line in sys.stdin:
            words = line.split()
            with self.lock:
                if words[0] == "engage":
                    self.state = DeviceInput(True, np.array([float(words[1]), float(words[2])], np.float32))
                elif words[0] == "release":
                    self.state = DeviceInput()
                elif words[0] in ("freeze-read", "freeze-send"):
                    reading = DeviceInput(True, np.array([float(words[1]), float(words[2])], np.float32))
                    self.pending, self.state = (words[0], reading), DeviceInput()
            self.changed.set()

    def poll(self, timeout: float) -> DeviceInput:
        self.changed.wait(timeout)
        self.changed.clear()
        with self.lock:
            pending, self.pending = self.pending, None
            state = self.state
        if pending is None:
            return DeviceInput(state.engaged, state.action, read_at=time.monotonic())
        mode, reading = pending
        if mode == "freeze-send":  # SEND_GAP_S after the previous put at the earliest: that one goes stale first
            time.sleep(max(0.0, SINK.last_put + SEND_GAP_S - time.monotonic()))
        now = time.monotonic()
        reading = DeviceInput(True, reading.action, read_at=now)
        print(f"frozen {now:.9f}", flush=True)
        if mode == "freeze-read":
            os.kill(os.getpid(), signal.SIGSTOP)  # between reading and sending
        else:
            SINK.armed = reading.action
        return reading


class FreezingSink(ZenohSink):
    """Stops the process just before putting the armed reading (after the client's freshness check)."""

    armed: np.ndarray | None = None  # the action of the reading to freeze on
    last_put = -1.0

    def send(self, msg: Takeover, changed: bool) -> None:
        frozen = self.armed is not None and msg.engaged and np.array_equal(msg.a_h, self.armed)
        if frozen:
            self.armed = None
            print(f"last-put {self.last_put:.9f}", flush=True)
            os.kill(os.getpid(), signal.SIGSTOP)
        super().send(msg, changed)
        self.last_put = time.monotonic()
        if frozen:
            print(f"put-frozen {self.last_put:.9f}", flush=True)


SINK: FreezingSink


def main() -> int:
    global SINK
    hub, teleop = sys.argv[1], sys.argv[2]
    cfg = TeleopConfig(robot="robot0", device="keyboard", teleop_id=teleop, connect=[hub])
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with open_session(NetConfig(connect=[hub])) as session:
        SINK = FreezingSink(session, cfg.robot)
        print("ready", flush=True)
        stats = run_client(cfg, session, StdinDevice(), stop, sink=SINK)
    print(f"stale_readings {stats.stale_readings}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
