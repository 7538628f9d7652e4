"""Takeover arbitration and safety (design §4.3-4.4, §7): who drives the robot right now.

Three modes: `agent` (the policy's a_n), `human` (the newest fresh Takeover's a_h) and `stopped`
(zero velocity). Every command to the driver goes through `Arbiter`, under its lock, from two threads:
- the control loop at each tick (`tick`), with the policy's new a_n;
- the safety thread at once when a Takeover arrives (`on_takeover`: an engage is applied immediately,
  not at the next tick), when the teleop's liveliness token vanishes, or when the newest Takeover
  goes stale (`check`): an engaged robot then stops and stays stopped until a fresh Takeover arrives.
The deadline is measured on the actor's own clock from the message's arrival, never from its stamp.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from pvp4real.actor.driver import RobotDriver
from pvp4real.actor.inbox import history
from pvp4real.common.protocol import Takeover

ZERO = np.zeros(2, np.float32)


@dataclass
class Period:
    """What drove the robot at the end of a control period (it becomes that tick's Step)."""

    mode: str
    a_h: np.ndarray | None
    reason: str = ""


@dataclass
class ArbiterStats:
    nan_actions: int = 0
    stops: int = 0
    engages: int = 0
    engage_latency_ms: collections.deque = field(default_factory=history)  # Takeover stamp → driver command (same host)


class Arbiter:
    """The single place that commands velocities; thread-safe."""

    def __init__(self, driver: RobotDriver, deadline_s: float, clock: Callable[[], float] = time.monotonic,
                 on_mode: Callable[[str, str], None] | None = None) -> None:
        self.driver = driver
        self.deadline_s = deadline_s
        self.clock = clock
        self.on_mode = on_mode  # called (outside the lock) when the mode changes: publishes Status
        self.stats = ArbiterStats()
        self._lock = threading.Lock()
        self._mode = "agent"
        self._reason = ""
        self._a_n = ZERO.copy()
        self._a_h: np.ndarray | None = None
        self._received_at = -math.inf
        self._latched = ""  # non-empty: stopped for this reason until a fresh Takeover arrives

    @property
    def mode(self) -> str:
        return self._mode

    @property
    def reason(self) -> str:
        return self._reason

    # ------------------------------------------------------------------ safety thread
    def on_takeover(self, msg: Takeover) -> None:
        """A new Takeover: applied now (engage, new a_h, release or e-stop)."""
        changes: list[tuple[str, str]] = []
        with self._lock:
            self._received_at = self.clock()
            self._latched = ""
            if msg.estop:
                self._latched = "e-stop"
                self._apply("stopped", ZERO, "e-stop", changes)
            elif msg.engaged:
                engaging = self._mode != "human"
                self._a_h = msg.a_h.astype(np.float32)
                self._apply("human", self._a_h, "takeover", changes)
                if engaging:
                    self.stats.engages += 1
                    self.stats.engage_latency_ms.append((time.monotonic() - msg.t) * 1000.0)
            else:
                self._apply("agent", self._a_n, "", changes)
        self._notify(changes)

    def on_teleop_gone(self) -> None:
        """The teleop's liveliness token vanished: an engaged robot stops at once."""
        self._stop_if_engaged("teleop gone (liveliness token vanished)")

    def check(self) -> None:
        """Stops an engaged robot whose newest Takeover is older than the deadline (called every few ms)."""
        if self._mode == "human" and self.clock() - self._received_at > self.deadline_s:
            self._stop_if_engaged(f"takeover stale (> {self.deadline_s:.2f} s)")

    def _stop_if_engaged(self, reason: str) -> None:
        changes: list[tuple[str, str]] = []
        with self._lock:
            if self._mode == "human":
                self._latched = reason
                self._apply("stopped", ZERO, reason, changes)
        self._notify(changes)

    # ------------------------------------------------------------------ control loop
    def end_period(self) -> Period:
        """What drove the robot during the period that ends now (read before `tick`)."""
        with self._lock:
            a_h = None if self._mode != "human" or self._a_h is None else self._a_h.copy()
            return Period(self._mode, a_h, self._reason)

    def tick(self, a_n: np.ndarray) -> Period:
        """The tick's command: stopped if latched or the policy gave NaN, a_h if engaged and fresh, else a_n."""
        changes: list[tuple[str, str]] = []
        with self._lock:
            finite = bool(np.isfinite(a_n).all())
            self._a_n = np.clip(a_n, -1.0, 1.0).astype(np.float32) if finite else ZERO.copy()
            fresh = self.clock() - self._received_at <= self.deadline_s
            if self._mode == "human" and not fresh:
                self._latched = f"takeover stale (> {self.deadline_s:.2f} s)"
            if self._latched:
                self._apply("stopped", ZERO, self._latched, changes)
            elif not finite:
                self.stats.nan_actions += 1
                self._apply("stopped", ZERO, "policy output NaN/inf", changes)
            elif self._mode == "human" and self._a_h is not None:
                self._apply("human", self._a_h, "takeover", changes)
            else:
                self._apply("agent", self._a_n, "", changes)
            period = Period(self._mode, None if self._a_h is None else self._a_h.copy(), self._reason)
        self._notify(changes)
        return period

    # ------------------------------------------------------------------ both
    def _apply(self, mode: str, action: np.ndarray, reason: str, changes: list[tuple[str, str]]) -> None:
        """Commands the driver (lock held); clamps, maps to velocities; records a mode change."""
        linear, angular = self.driver.velocity(np.clip(action, -1.0, 1.0))
        if mode == "stopped":
            self.driver.stop()
        else:
            self.driver.send_velocity(linear, angular)
        if mode != self._mode:
            self.stats.stops += int(mode == "stopped")
            changes.append((mode, reason))
        self._mode, self._reason = mode, reason

    def _notify(self, changes: list[tuple[str, str]]) -> None:
        if self.on_mode is not None:
            for mode, reason in changes:
                self.on_mode(mode, reason)
