"""Differential-drive robot: command latency, first-order velocity response, actuator noise, gait wobble."""

from __future__ import annotations

import collections
import math

import numpy as np

from .profiles import CONTROL_DT, SUBSTEPS, Profile


class Robot:
    """Pose (x, y, theta) and body velocities (v, w) of one robot, integrated in substeps.

    A command sent at time t takes effect at t + latency_s; the body velocity then follows it with the profile's
    time constants and acceleration limit. Noise is drawn once per control period (a slow, realistic
    disturbance, not white jitter in every substep).
    """

    def __init__(self, profile: Profile, rng: np.random.Generator) -> None:
        self.profile = profile
        self.rng = rng
        self.x = self.y = self.theta = 0.0
        self.v = self.w = 0.0
        self.t = 0.0
        self._pending: collections.deque[tuple[float, float, float]] = collections.deque()
        self._active = (0.0, 0.0)
        self._noise = (0.0, 0.0)
        self._wobble_phase = 0.0

    def place(self, x: float, y: float, theta: float) -> None:
        self.x, self.y, self.theta = x, y, theta
        self.v = self.w = 0.0
        self._pending.clear()
        self._active = (0.0, 0.0)
        self._wobble_phase = float(self.rng.uniform(0, 2 * math.pi))

    def send(self, action: np.ndarray) -> None:
        """Queues one normalised command and draws this period's actuator noise."""
        linear, angular = self.profile.command(action)
        self._pending.append((self.t + self.profile.latency_s - 1e-9, linear, angular))
        p = self.profile
        self._noise = (float(self.rng.normal(0.0, p.v_noise)), float(self.rng.normal(0.0, p.w_noise)))

    def stop(self) -> None:
        """A collision: the body stops dead."""
        self.v = self.w = 0.0

    @property
    def dt(self) -> float:
        return CONTROL_DT / SUBSTEPS

    def advance(self) -> tuple[float, float, float]:
        """One substep; returns the previous pose (so a caller can undo a colliding move)."""
        before = (self.x, self.y, self.theta)
        self._activate_due_commands()
        self._track_velocity()
        v_real = self.v * (1.0 + self._noise[0])
        w_real = self.w + self._noise[1] * min(1.0, abs(self.v) + abs(self.w)) + self._wobble()
        mid = self.theta + 0.5 * w_real * self.dt
        self.x += v_real * math.cos(mid) * self.dt
        self.y += v_real * math.sin(mid) * self.dt
        self.theta = _wrap(self.theta + w_real * self.dt)
        self.t += self.dt
        return before

    def undo(self, pose: tuple[float, float, float]) -> None:
        self.x, self.y, self.theta = pose

    def _activate_due_commands(self) -> None:
        while self._pending and self._pending[0][0] <= self.t:
            _, linear, angular = self._pending.popleft()
            self._active = (linear, angular)

    def _track_velocity(self) -> None:
        p, dt = self.profile, self.dt
        target_v, target_w = self._active
        dv = (target_v - self.v) * (1.0 - math.exp(-dt / p.tau_v))
        self.v += min(max(dv, -p.acc_max * dt), p.acc_max * dt)
        self.w += (target_w - self.w) * (1.0 - math.exp(-dt / p.tau_w))

    def _wobble(self) -> float:
        p = self.profile
        if p.wobble_w == 0.0:
            return 0.0
        # the gait's yaw oscillation grows with speed (a standing dog barely sways)
        gain = min(1.0, abs(self.v) / 0.5)
        return p.wobble_w * gain * math.sin(2 * math.pi * p.wobble_hz * self.t + self._wobble_phase)

    def pose(self) -> tuple[float, float, float]:
        return self.x, self.y, self.theta


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def wrap(angle: float | np.ndarray) -> float | np.ndarray:
    """Angle(s) to [-pi, pi)."""
    return (angle + np.pi) % (2 * np.pi) - np.pi
