"""Scripted people of the navigation corridor: they walk waypoints once triggered, and never walk into the robot.

A person whose way the robot blocks does what people do: steps aside and walks round it (never a standoff). Only
when neither side is free (a wall on one, the robot on the other) do they wait, and a waypoint the robot stands
on is given up once they are next to it.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

IN_FRONT_GAP_M = 0.4  # a person stops this much farther off when the robot stands straight ahead of them
SIDESTEP_SPEED = 0.7  # of their walking speed, while stepping round the robot
GIVE_UP_M = 0.5  # a waypoint blocked by the robot within this much more than the keep-clear distance is skipped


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
    y_limits: tuple[float, float] = (-float("inf"), float("inf"))  # where a sidestep may take them (the walls)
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
        ux, uy = (dx / dist, dy / dist) if dist > 1e-9 else (0.0, 0.0)
        step = min(goal.speed * dt, dist)
        nx, ny = self.x + ux * step, self.y + uy * step
        if self._blocked_by_robot(nx, ny, ux, uy, robot_xy, keep_clear):
            if dist < keep_clear + GIVE_UP_M:
                self._arrive(t, goal)  # the robot stands on it: walk on to the next one
                return
            side = self._sidestep(ux, uy, goal.speed * SIDESTEP_SPEED * dt, robot_xy, keep_clear)
            if side is None:
                return
            nx, ny = side
        self.vx, self.vy = (nx - self.x) / dt, (ny - self.y) / dt
        self.x, self.y = nx, ny
        if math.hypot(goal.x - nx, goal.y - ny) < 1e-6:
            self._arrive(t, goal)

    def _arrive(self, t: float, goal: Waypoint) -> None:
        self.arrived_at.append(t)
        self._pause_left = goal.wait_s
        self._leg += 1

    def _sidestep(self, ux: float, uy: float, step: float, robot_xy: tuple[float, float],
                  keep_clear: float) -> tuple[float, float] | None:
        """Where a step round the robot takes them: half forward, half aside, on the side away from the robot
        first; then straight aside; None when no such step keeps clear of the robot and inside the walls."""
        rx, ry = robot_xy[0] - self.x, robot_xy[1] - self.y
        gap_before = math.hypot(rx, ry)
        away = -1.0 if (-uy * rx + ux * ry) > 0 else 1.0  # the normal (-uy, ux) points at the robot: go the other way
        for sign in (away, -away):
            nx_, ny_ = -uy * sign, ux * sign
            for fwd in (0.5, 0.0):
                sx, sy = fwd * ux + nx_, fwd * uy + ny_
                norm = math.hypot(sx, sy)
                cx, cy = self.x + sx / norm * step, self.y + sy / norm * step
                inside = self.y_limits[0] <= cy <= self.y_limits[1] or abs(cy - self.y) < 1e-9
                gap_after = math.hypot(robot_xy[0] - cx, robot_xy[1] - cy)
                if inside and (gap_after >= keep_clear or gap_after > gap_before):
                    return cx, cy
        return None

    def _blocked_by_robot(self, nx: float, ny: float, ux: float, uy: float, robot_xy: tuple[float, float],
                          keep_clear: float) -> bool:
        """People never touch the robot, and keep farther off when it stands right in their way."""
        rx, ry = robot_xy[0] - nx, robot_xy[1] - ny
        gap_after = math.hypot(rx, ry)
        if gap_after >= math.hypot(robot_xy[0] - self.x, robot_xy[1] - self.y):
            return False  # moving away
        in_front = rx * ux + ry * uy > 0.8 * gap_after
        return gap_after < keep_clear + (IN_FRONT_GAP_M if in_front else 0.0)


def random_colours(rng: np.random.Generator) -> np.ndarray:
    """Trousers, shirt, head (skin or hair): three bands of one person."""
    trousers = rng.uniform(0.05, 0.6, 3)
    shirt = rng.uniform(0.05, 0.95, 3)
    skin = np.array([0.85, 0.65, 0.5]) * rng.uniform(0.4, 1.1)
    return np.clip(np.stack([trousers, shirt, skin]), 0, 1).astype(np.float32)
