"""Scripted people of the navigation corridor: they walk waypoints once triggered, and stop short of the robot."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

KINDS = ("crossing", "headon", "estop")
IN_FRONT_GAP_M = 0.4  # a person stops this much farther off when the robot stands straight ahead of them


@dataclasses.dataclass
class Waypoint:
    x: float
    y: float
    speed: float  # m/s on the way to this point
    wait_s: float = 0.0  # pause here before the next one


@dataclasses.dataclass
class Walker:
    """A person (a cylinder) who starts walking once the robot passes `trigger_x`."""

    kind: str
    x: float
    y: float
    path: list[Waypoint]
    trigger_x: float
    radius: float = 0.28
    height: float = 1.75
    colours: np.ndarray = dataclasses.field(default_factory=lambda: np.full((3, 3), 0.5, np.float32))
    lane_from_robot: bool = False  # estop: the first waypoint's y becomes the robot's y when triggered
    zone: int = -1
    vx: float = 0.0
    vy: float = 0.0
    triggered_at: float | None = None
    arrived_at: list[float] = dataclasses.field(default_factory=list)  # sim time reaching each waypoint
    departed_at: list[float] = dataclasses.field(default_factory=list)  # ... and leaving one after a pause
    _leg: int = 0
    _pause_left: float = 0.0

    def update(self, dt: float, t: float, robot_xy: tuple[float, float], keep_clear: float) -> None:
        """Moves one substep; a person never walks into the robot (they stop when about to touch it)."""
        self.vx = self.vy = 0.0
        if self.triggered_at is None:
            if robot_xy[0] < self.trigger_x:
                return
            self._trigger(t, robot_xy[1])
        if self._pause_left > 0.0:
            self._pause_left -= dt
            if self._pause_left <= 1e-9:
                self.departed_at.append(t + dt)
            return
        if self._leg >= len(self.path):
            return
        self._walk(dt, t, robot_xy, keep_clear)

    def _trigger(self, t: float, robot_y: float) -> None:
        self.triggered_at = t
        if self.lane_from_robot and self.path:
            self.path[0].y = float(np.clip(robot_y, 0.75, 1.75))

    def _walk(self, dt: float, t: float, robot_xy: tuple[float, float], keep_clear: float) -> None:
        goal = self.path[self._leg]
        dx, dy = goal.x - self.x, goal.y - self.y
        dist = math.hypot(dx, dy)
        step = min(goal.speed * dt, dist)
        nx = self.x + (dx / dist * step if dist > 1e-9 else 0.0)
        ny = self.y + (dy / dist * step if dist > 1e-9 else 0.0)
        if self._blocked_by_robot(nx, ny, dx / max(dist, 1e-9), dy / max(dist, 1e-9), robot_xy, keep_clear):
            return
        self.vx, self.vy = (nx - self.x) / dt, (ny - self.y) / dt
        self.x, self.y = nx, ny
        if dist - step < 1e-6:
            self.arrived_at.append(t)
            self._pause_left = goal.wait_s
            self._leg += 1

    def _blocked_by_robot(self, nx: float, ny: float, ux: float, uy: float, robot_xy: tuple[float, float],
                          keep_clear: float) -> bool:
        """People wait rather than touch the robot, and stop short when it stands right in their way."""
        rx, ry = robot_xy[0] - nx, robot_xy[1] - ny
        gap_after = math.hypot(rx, ry)
        if gap_after >= math.hypot(robot_xy[0] - self.x, robot_xy[1] - self.y):
            return False  # moving away
        in_front = rx * ux + ry * uy > 0.8 * gap_after
        return gap_after < keep_clear + (IN_FRONT_GAP_M if in_front else 0.0)

    @property
    def moving_laterally(self) -> bool:
        return abs(self.vy) > 0.3


def random_colours(rng: np.random.Generator) -> np.ndarray:
    """Trousers, shirt, head (skin or hair): three bands of one person."""
    trousers = rng.uniform(0.05, 0.6, 3)
    shirt = rng.uniform(0.05, 0.95, 3)
    skin = np.array([0.85, 0.65, 0.5]) * rng.uniform(0.4, 1.1)
    return np.clip(np.stack([trousers, shirt, skin]), 0, 1).astype(np.float32)
