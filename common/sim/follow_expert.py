"""The following expert: steer at the person's predicted bearing, hold 2.5 m, match their pace.

A function of the present state only (the person's position and velocity relative to the robot, predicted over
the robot's own latency and lag), so it is smooth and a policy can learn it from a short history of boxes.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Protocol

import numpy as np

from .robot import wrap

if TYPE_CHECKING:
    from .person import Person
    from .profiles import Profile
    from .robot import Robot

TARGET_DIST_M = 2.5
K_BEARING = 2.0  # rad/s per rad of bearing
K_DIST = 0.8  # m/s per metre of distance error


class FollowScene(Protocol):
    """What the expert reads of a following simulator (its privileged state), so it depends on no simulator class."""

    person: Person
    robot: Robot
    profile: Profile


def act(sim: FollowScene) -> np.ndarray:
    p, r, prof = sim.person, sim.robot, sim.profile
    vx, vy = p.velocity
    lead = prof.latency_s + prof.tau_w  # where the person will be when a command bites
    dx, dy = p.x + vx * lead - r.x, p.y + vy * lead - r.y
    d = max(math.hypot(dx, dy), 1e-3)
    ux, uy = dx / d, dy / d
    bearing = float(wrap(math.atan2(dy, dx) - r.theta))
    radial, tangential = vx * ux + vy * uy, -vx * uy + vy * ux
    w = K_BEARING * bearing + tangential / d
    v = (radial + K_DIST * (d - TARGET_DIST_M)) * max(0.0, math.cos(bearing))
    v = float(np.clip(v, -prof.v_reverse, prof.v_max))
    return prof.normalise(v, float(np.clip(w, -prof.w_max, prof.w_max)))
