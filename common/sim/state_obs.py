"""The nav corridor's privileged state as a fixed-length vector: an upper bound to debug perception against.

Only what the robot's camera could show: positions, sizes and velocities, never a person's kind, a walker's
plan or trigger, or the expert's memory (docs/benchmarks.md, "Nav on the privileged state"). Everything is in
corridor coordinates relative to the robot's position (x along the corridor, y across it), so the vector is
Markov without the robot's x, and every entry is scaled to [-1, 1] (clipped):

- robot (5): (y - MID_Y) / LATERAL_M, cos θ, sin θ, v / v_max, w / w_max (the walls are visible, so is y);
- goal (1): (GOAL_X - x) / LENGTH_M (the end wall is visible);
- the next `N_OBSTACLES` static obstacles (boxes; bins as their bounding squares) within `RANGE_M`, nearest
  first, each (present, dx / RANGE_M, dy / LATERAL_M, half-length x / SIZE_M, half-width y / SIZE_M) of its
  centre;
- the `N_PEOPLE` nearest people in the corridor within `RANGE_M`, each (present, dx / RANGE_M, dy / LATERAL_M,
  vx / SPEED_MPS, vy / SPEED_MPS).

Lateral positions are in metres (`LATERAL_M` = 1): which side an obstacle leaves free is decided by 0.2 to 0.4 m
of offset, and a network trained with Adam at lr 1e-4 for a few thousand updates moves its first-layer weights
by about 1e-4 per update, so its sensitivity to an input grows with that input's scale (docs/benchmarks.md,
"Why static avoidance was not learned"). Offsets beyond 1 m clip: a thing 1 m to the side of the robot's
centre is clear of it.

Absent slots are all zero. A thing counts when it is at most `BEHIND_M` behind the robot (beside it, it still
matters) and its nearest point is within `RANGE_M`; a person standing inside a door recess (out of the corridor)
is hidden by the door jamb, so does not count.
"""

from __future__ import annotations

import math

import numpy as np

from .nav import NavSim
from .nav_world import GOAL_X, LENGTH_M, MID_Y, WIDTH_M

RANGE_M = 8.0  # how far ahead things count (and the scale of dx)
BEHIND_M = 1.0  # things this far behind the robot still count (beside it, a turn can hit them)
SIZE_M = 0.5  # scale of half-extents: today's obstacles are 0.2 to 0.45 m
LATERAL_M = 1.0  # scale of y offsets (robot from the centre line, things from the robot)
SPEED_MPS = 2.0  # scale of a person's velocity: people walk at up to 1.7 m/s
N_OBSTACLES, N_PEOPLE = 2, 3
ROBOT_FIELDS = ("y", "cos_theta", "sin_theta", "v", "w", "goal_dx")
OBSTACLE_FIELDS = ("present", "dx", "dy", "half_x", "half_y")
PERSON_FIELDS = ("present", "dx", "dy", "vx", "vy")
FIELDS = (*ROBOT_FIELDS, *(f"obstacle{i}_{f}" for i in range(N_OBSTACLES) for f in OBSTACLE_FIELDS),
          *(f"person{i}_{f}" for i in range(N_PEOPLE) for f in PERSON_FIELDS))
STATE_DIM = len(FIELDS)


def privileged_obs(sim: NavSim) -> np.ndarray:
    """float32[STATE_DIM] of the corridor now, laid out as `FIELDS`, every entry in [-1, 1]."""
    r, p = sim.robot, sim.profile
    robot = [(r.y - MID_Y) / LATERAL_M, math.cos(r.theta), math.sin(r.theta), r.v / p.v_max, r.w / p.w_max,
             (GOAL_X - r.x) / LENGTH_M]
    vec = np.concatenate([robot, _slots(_obstacles(sim), N_OBSTACLES), _slots(_people(sim), N_PEOPLE)])
    return np.clip(vec, -1.0, 1.0).astype(np.float32)


def _obstacles(sim: NavSim) -> list[tuple[float, list[float]]]:
    """(distance, entry) of every static obstacle in range, as axis-aligned boxes (x0, y0, x1, y1)."""
    w, rx, ry = sim.world, sim.robot.x, sim.robot.y
    squares = [tuple(b) for b in w.boxes] + [(x - rad, y - rad, x + rad, y + rad) for x, y, rad, _ in w.bins]
    found = []
    for x0, y0, x1, y1 in squares:
        distance = math.hypot(max(x0 - rx, 0.0, rx - x1), max(y0 - ry, 0.0, ry - y1))
        if x1 >= rx - BEHIND_M and distance <= RANGE_M:
            entry = [1.0, ((x0 + x1) / 2 - rx) / RANGE_M, ((y0 + y1) / 2 - ry) / LATERAL_M,
                     (x1 - x0) / 2 / SIZE_M, (y1 - y0) / 2 / SIZE_M]
            found.append((distance, entry))
    return found


def _people(sim: NavSim) -> list[tuple[float, list[float]]]:
    """(distance, entry) of every person in the corridor and in range."""
    rx, ry = sim.robot.x, sim.robot.y
    found = []
    for person in sim.world.walkers:
        distance = math.hypot(person.x - rx, person.y - ry)
        in_corridor = 0.0 <= person.y <= WIDTH_M
        if in_corridor and person.x >= rx - BEHIND_M and distance <= RANGE_M:
            entry = [1.0, (person.x - rx) / RANGE_M, (person.y - ry) / LATERAL_M, person.vx / SPEED_MPS,
                     person.vy / SPEED_MPS]
            found.append((distance, entry))
    return found


def _slots(found: list[tuple[float, list[float]]], n: int) -> np.ndarray:
    """The `n` nearest entries, nearest first, zero-padded to n slots of 5."""
    rows = [entry for _, entry in sorted(found, key=lambda item: item[0])[:n]]
    out = np.zeros((n, 5))
    if rows:
        out[:len(rows)] = rows
    return out.ravel()


class StateObserver:
    """`privileged_obs` of a sim behind a frame stack's interface (`reset(frame)`, `push(frame)`): the frame is
    ignored, the state read from the sim that produced it."""

    def __init__(self, sim: NavSim) -> None:
        self.sim = sim

    def reset(self, frame: object) -> np.ndarray:
        return privileged_obs(self.sim)

    def push(self, frame: object) -> np.ndarray:
        return privileged_obs(self.sim)
