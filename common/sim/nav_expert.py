"""The navigation expert: privileged state in, a smooth normalised (throttle, steer) out.

Three parts, each simple: (1) a lane target, the nearest point of the free gap beside the next obstacle (boxes,
bins, people walking along the corridor); (2) pure pursuit of that lane; (3) a speed governor that rolls the
robot's own pure-pursuit motion forward 3 s at a few speeds, with the people predicted at constant velocity, and
keeps the fastest speed that stays clear. People crossing or stepping in front are never swerved around: the
governor makes the robot wait for them, which is the e-stop behaviour of the paper. The expert tells the two
apart by how a person moves (`walking_along`), never by what the simulator knows of them.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, Protocol

import numpy as np

from .nav_world import CRUISE_MPS, MID_Y, WIDTH_M, X_MAX, X_MIN
from .robot import wrap

if TYPE_CHECKING:
    from .nav_world import NavWorld
    from .profiles import Profile
    from .robot import Robot
    from .walkers import Walker

LOOKAHEAD_M = 6.0
PEOPLE_LOOKAHEAD_M = 8.0
WALL_MARGIN_M, OBSTACLE_MARGIN_M, PEOPLE_MARGIN_M = 0.1, 0.12, 0.15
PURSUIT_M = 1.6  # pure pursuit looks this far ahead on the lane ...
PURSUIT_MIN_M = 0.5  # ... and closer (steering harder) when an obstacle to get round is near
HEADING_GAIN = 1.8
LANE_SLEW_M = 0.22  # per step: the lane target glides, so steering stays smooth
THROTTLE_RISE = 0.15  # per step; braking is never limited
CANDIDATES = np.array([*(CRUISE_MPS * np.array([1.0, 0.8, 0.6, 0.45, 0.3, 0.15])), 0.0, -0.25])
CREEP_MPS = 0.3 * CRUISE_MPS
_CREEPING = (CANDIDATES > 0.0) & (CANDIDATES < CREEP_MPS)
HORIZON_STEPS, HORIZON_DT = 20, 0.15
WALKING_MPS = 0.25  # slower than this along the corridor, a person counts as standing
BACK_OFF_MPS = -0.25
EMERGENCY_V = 0.25  # m/s: faster than this when a stop is needed, the expert brakes hard (throttle -1)


@dataclasses.dataclass
class Memory:
    """What the expert carries from step to step (kept by the sim, reset with each episode)."""

    lane_y: float | None = None
    reach: float = PURSUIT_M
    throttle: float = 0.0
    sides: dict[int, int] = dataclasses.field(default_factory=dict)  # obstacle → chosen gap (0 low, 1 high)


class NavScene(Protocol):
    """What the expert reads of a nav simulator (its privileged state), so it depends on no simulator class."""

    robot: Robot
    profile: Profile
    world: NavWorld
    expert_memory: Memory


def act(sim: NavScene) -> np.ndarray:
    mem, robot = sim.expert_memory, sim.robot
    target, mem.reach = lane_target(sim)
    # close to a wall and off the lane: aim nearer, i.e. steer away harder (a person would, before the scrape)
    wall_clearance = min(robot.y, WIDTH_M - robot.y) - sim.profile.radius_m
    mem.reach = min(mem.reach, max(PURSUIT_MIN_M, 3.0 * wall_clearance))
    mem.lane_y = target if mem.lane_y is None else mem.lane_y + float(np.clip(target - mem.lane_y, -LANE_SLEW_M,
                                                                               LANE_SLEW_M))
    v, people_block = safe_speed(sim, target, mem.reach)  # judged on where it heads for, not on the gliding lane
    if v <= 0.0 and not people_block:
        v, mem.reach = _unblock(sim, target, mem.reach)
    w = pursuit(robot.x, robot.y, robot.theta, mem.lane_y, mem.reach, sim.profile.w_max)
    if v < 0.0:
        w = 0.0  # backing off: straight back, then the steeper approach
    heading_error = abs(wrap(math.atan2(mem.lane_y - robot.y, mem.reach) - robot.theta))
    if v > 0.0:
        v = min(v, CRUISE_MPS * max(0.0, math.cos(heading_error)))  # turn first when facing away
    throttle = float(sim.profile.normalise(v, 0.0)[0])
    if v <= 0.0 and robot.v > EMERGENCY_V:
        # must stop while still moving: full brake, as a person would yank the stick back. (It also makes the
        # simulated human take over from a novice that cruises on: 0.6 vs 0 is only 1.3 σ of throttle.)
        throttle = -1.0
    throttle = min(throttle, max(mem.throttle, 0.0) + THROTTLE_RISE)  # from a brake, back to 0 at once
    mem.throttle = throttle
    return np.array([throttle, w / sim.profile.w_max], np.float32)


def pursuit(x: float | np.ndarray, y, theta, lane_y: float, reach: float, w_max: float):
    """Angular velocity steering towards the point `reach` metres ahead on the lane."""
    return np.clip(HEADING_GAIN * wrap(np.arctan2(lane_y - y, reach) - theta), -w_max, w_max)


# ------------------------------------------------------------------------------------------------ lane
def lateral_obstacles(sim: NavScene) -> list[tuple[int, float, float, float, float]]:
    """(id, x0, x1, y0, y1) of everything to pass beside, inflated by the robot's radius and a margin."""
    r, world = sim.profile.radius_m, sim.world
    out = []
    for i, (x0, y0, x1, y1) in enumerate(world.boxes):
        m = r + OBSTACLE_MARGIN_M
        out.append((i, x0 - m, x1 + m, y0 - m, y1 + m))
    for i, (bx, by, br, _) in enumerate(world.bins):
        m = br + r + OBSTACLE_MARGIN_M
        out.append((100 + i, bx - m, bx + m, by - m, by + m))
    for i, p in enumerate(world.walkers):
        if not walking_along(p):
            continue  # someone crossing, stepping out or standing in the way is waited for, not passed
        m = p.radius + r + PEOPLE_MARGIN_M
        x_meet = _meeting_x(sim, p.x, p.vx)
        out.append((200 + i, min(p.x, x_meet) - m, max(p.x, x_meet) + m, p.y - m, p.y + m))
    return out


def walking_along(person: Walker) -> bool:
    """Whether a person walks along the corridor (to be passed beside) rather than across it or not at all: read
    off their motion, what five camera frames show, never off what the simulator knows they will do."""
    return abs(person.vx) > WALKING_MPS and abs(person.vy) < abs(person.vx)


def _meeting_x(sim: NavScene, px: float, pvx: float) -> float:
    """Where a person walking along the corridor meets the robot cruising on (their own x if they stand)."""
    ahead = px - sim.robot.x
    closing = CRUISE_MPS - pvx
    if ahead <= 0.0 or pvx >= 0.0 or closing <= 0.0:
        return px
    return px + pvx * ahead / closing


def free_gaps(blocks: list[tuple[float, float]], radius: float) -> list[tuple[float, float]]:
    """Free intervals of y for the robot's centre once the (inflated) blocked intervals are removed."""
    lo, hi = WALL_MARGIN_M + radius, WIDTH_M - WALL_MARGIN_M - radius
    gaps, y = [], lo
    for b0, b1 in sorted(blocks):
        if b0 > y:
            gaps.append((y, min(b0, hi)))
        y = max(y, b1)
    if y < hi:
        gaps.append((y, hi))
    return [(a, b) for a, b in gaps if b > a]


def lane_target(sim: NavScene) -> tuple[float, float]:
    """The y to drive at (the nearest point of the chosen gap beside the next obstacle, else the centre line)
    and how far ahead to aim: closer as the obstacle nears, so a late swerve still clears it."""
    x, y = sim.robot.x, sim.robot.y
    ahead = [o for o in lateral_obstacles(sim) if o[2] > x - 0.1 and o[1] - x < _reach(o[0])]
    if not ahead:
        return MID_Y, PURSUIT_M
    first = min(ahead, key=lambda o: o[1])
    overlapping = [o for o in ahead if o[1] < first[2] and o[2] > first[1]]
    gaps = free_gaps([(o[3], o[4]) for o in overlapping], sim.profile.radius_m)
    reach = float(np.clip(0.7 * (first[1] - x), PURSUIT_MIN_M, PURSUIT_M))
    if not gaps:
        return MID_Y, reach
    index = _choose_gap(gaps, y, sim.expert_memory.sides.get(first[0]))
    sim.expert_memory.sides[first[0]] = 1 if gaps[index][0] > y else 0
    a, b = gaps[index]
    inset = min(0.2, (b - a) / 2)
    return float(np.clip(y, a + inset, b - inset)), reach


def _reach(obstacle_id: int) -> float:
    return PEOPLE_LOOKAHEAD_M if obstacle_id >= 200 else LOOKAHEAD_M


def _choose_gap(gaps: list[tuple[float, float]], y: float, side: int | None) -> int:
    """Keeps the side chosen earlier (no dithering); else the gap nearest to reach, preferring wide ones."""
    if side is not None and len(gaps) > 1:
        return len(gaps) - 1 if side == 1 else 0
    costs = [abs(float(np.clip(y, a, b)) - y) - 0.5 * (b - a) for a, b in gaps]
    return int(np.argmin(costs))


# ----------------------------------------------------------------------------------------------- speed
def safe_speed(sim: NavScene, lane_y: float, reach: float) -> tuple[float, bool]:
    """The fastest candidate speed whose 3 s rollout keeps clear of walls, obstacles and (predicted) people, and
    whether people are what stops the robot driving on."""
    xs, ys = rollout(sim, lane_y, reach, CANDIDATES)
    people = _people_margin(sim, xs, ys).min(axis=1)
    margin = np.minimum(_static_margin(sim, xs, ys).min(axis=1), people)
    people_block = bool((people[CANDIDATES >= CREEP_MPS] <= 0.0).all())
    if people_block:
        margin[_CREEPING] = -1.0  # someone is in the way: stop and wait rather than creep towards them
    safe = np.flatnonzero(margin > 0.0)
    # none is safe (someone walks at the robot): the one that stays clearest
    return float(CANDIDATES[safe[0]] if len(safe) else CANDIDATES[np.argmax(margin)]), people_block


def _unblock(sim: NavScene, lane_y: float, reach: float) -> tuple[float, float]:
    """(speed, reach) out of a dead end of walls and obstacles (a robot handed over nose to a box or a wall): a
    steeper approach to the lane if one is safe, else straight back a little (nothing behind), else stand."""
    for steeper in (0.6 * reach, 0.3 * reach):
        v, _ = safe_speed(sim, lane_y, steeper)
        if v > 0.0:
            return v, steeper
    xs, ys = rollout(sim, lane_y, reach, np.array([BACK_OFF_MPS]), steer=False)
    clear = _static_margin(sim, xs, ys).min() > 0.0 and _people_margin(sim, xs, ys).min() > 0.0
    return (BACK_OFF_MPS if clear else 0.0), reach


def rollout(sim: NavScene, lane_y: float, reach: float, speeds: np.ndarray,
            steer: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Positions (S, T) of the robot under pure pursuit (or none) at each commanded speed, with its velocity lag."""
    p, r = sim.profile, sim.robot
    x = np.full(len(speeds), r.x)
    y = np.full(len(speeds), r.y)
    th = np.full(len(speeds), r.theta)
    xs, ys = np.empty((len(speeds), HORIZON_STEPS)), np.empty((len(speeds), HORIZON_STEPS))
    for k in range(HORIZON_STEPS):
        t = (k + 1) * HORIZON_DT
        lag = math.exp(-max(0.0, t - p.latency_s) / p.tau_v)
        v = speeds + (r.v - speeds) * lag
        if steer:
            th = th + pursuit(x, y, th, lane_y, reach, p.w_max) * HORIZON_DT
        x = x + v * np.cos(th) * HORIZON_DT
        y = y + v * np.sin(th) * HORIZON_DT
        xs[:, k], ys[:, k] = x, y
    return xs, ys


def _static_margin(sim: NavScene, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Clearance (S, T) from walls and obstacles beyond the required one (or beyond the current one if closer)."""
    r, w, x, y = sim.profile.radius_m, sim.world, sim.robot.x, sim.robot.y
    need = r + 0.02
    margin = np.minimum(ys - min(need, y - 0.01), max(WIDTH_M - need, y + 0.01) - ys)
    margin = np.minimum(margin, np.minimum(xs - X_MIN - r, X_MAX - r - xs))
    for x0, y0, x1, y1 in w.boxes:
        now = math.hypot(max(x0 - x, x - x1, 0.0), max(y0 - y, y - y1, 0.0))
        dx = np.maximum(np.maximum(x0 - xs, xs - x1), 0.0)
        dy = np.maximum(np.maximum(y0 - ys, ys - y1), 0.0)
        margin = np.minimum(margin, np.hypot(dx, dy) - min(r + 0.04, now - 0.005))
    for bx, by, br, _ in w.bins:
        now = math.hypot(x - bx, y - by) - br
        margin = np.minimum(margin, np.hypot(xs - bx, ys - by) - br - min(r + 0.04, now - 0.005))
    return margin


def _people_margin(sim: NavScene, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    margin = np.full(xs.shape, np.inf)
    t = np.arange(1, HORIZON_STEPS + 1) * HORIZON_DT
    for p in sim.world.walkers:
        if abs(p.x - sim.robot.x) > PEOPLE_LOOKAHEAD_M:
            continue
        px, py = p.x + p.vx * t, p.y + p.vy * t
        need = p.radius + sim.profile.radius_m + PEOPLE_MARGIN_M
        margin = np.minimum(margin, np.hypot(xs - px, ys - py) - need)
    return margin
