"""Helpers for the teleop tests: a scripted input device and a Takeover subscriber on a real session."""

from __future__ import annotations

import contextlib
import dataclasses
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh

from pvp4real.common import topics
from pvp4real.common.protocol import Takeover, decode
from pvp4real.teleop.client import run_client
from pvp4real.teleop.config import TeleopConfig
from pvp4real.teleop.device import DeviceInput, InputDevice

WAIT_S = 10.0


class ScriptedDevice(InputDevice):
    """A device whose state the test sets; `poll` returns early when a new state is pushed."""

    name = "scripted"

    def __init__(self) -> None:
        self.inbox: queue.Queue[DeviceInput] = queue.Queue()
        self.state = DeviceInput()
        self.connected = threading.Event()
        self.closed = threading.Event()

    def connect(self) -> None:
        self.connected.set()

    def push(self, engaged: bool = False, action: tuple[float, float] = (0.0, 0.0), estop: bool = False,
             connected: bool = True) -> None:
        self.inbox.put(DeviceInput(engaged, np.array(action, np.float32), estop, connected))

    def poll(self, timeout: float) -> DeviceInput:
        with contextlib.suppress(queue.Empty):
            self.state = self.inbox.get(timeout=timeout)
        return dataclasses.replace(self.state, read_at=time.monotonic())  # the person holds it: read now

    def close(self) -> None:
        self.closed.set()


class TakeoverInbox:
    """Every Takeover a real subscriber session receives, with its local arrival time."""

    def __init__(self, session: zenoh.Session, robot: str = "r0") -> None:
        self.messages: queue.Queue[tuple[float, Takeover]] = queue.Queue()
        self.sub = session.declare_subscriber(topics.takeover(robot), self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self.messages.put((time.monotonic(), decode(sample.payload.to_bytes(), Takeover)))

    def next(self, timeout: float = WAIT_S) -> Takeover:
        return self.messages.get(timeout=timeout)[1]

    def wait_for(self, predicate: Callable[[Takeover], bool], timeout: float = WAIT_S) -> Takeover:
        """The first received Takeover satisfying `predicate` (earlier ones are consumed)."""
        deadline = time.monotonic() + timeout
        while True:
            msg = self.next(max(0.0, deadline - time.monotonic()))
            if predicate(msg):
                return msg

    def close(self) -> None:
        self.sub.undeclare()


class ClientThread:
    """`run_client` in a thread of the test process, stopped and joined by `stop()`."""

    def __init__(self, cfg: TeleopConfig, session: zenoh.Session | None, device: InputDevice, **kwargs: Any) -> None:
        self.stop_event = threading.Event()
        self.stats: Any = None
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, args=(cfg, session, device), kwargs=kwargs, daemon=True)
        self.thread.start()

    def _run(self, cfg: TeleopConfig, session: zenoh.Session | None, device: InputDevice, **kwargs: Any) -> None:
        try:
            self.stats = run_client(cfg, session, device, self.stop_event, **kwargs)
        except BaseException as exc:  # surfaced by stop()
            self.error = exc

    def stop(self) -> Any:
        self.stop_event.set()
        self.thread.join(WAIT_S)
        assert not self.thread.is_alive(), "client did not stop"
        if self.error is not None:
            raise self.error
        return self.stats
