"""Safe navigation (docs/how-it-works.md): traverse the corridor on RGB-D camera frames without hitting anything.

Ends with `success` at x ≥ 19 m, `collision` on contact with a wall, an obstacle or a person, `stuck` when the
robot made less than 0.3 m of progress in 6 s, `timeout` after 300 steps. `hazard_verdicts()` scores the hazards
one at a time, the paper's trials of the static and dynamic sub-tasks ("the robot succeeds each time it passes an
obstacle without collision"); `score` is the fraction of the corridor's hazards passed.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from . import nav_expert
from .base import BaseSim
from .camera import RGBDRenderer
from .geometry import point_box_distance, point_segment_distance
from .human import NOT_SEEN
from .nav_world import GOAL_X, NAV_SCENARIOS, ZONE_HALF_M, ZONES_X, NavWorld, build_world, check_look
from .profiles import CONTROL_DT

STUCK_WINDOW_STEPS = 30
STUCK_MIN_PROGRESS_M = 0.3
KEEP_CLEAR_M = 0.05  # people stop walking this far from touching the robot
TTC_DT, TTC_HORIZON_S = 0.1, 1.5


def hazard_verdicts(hazards: int, passed: int, outcome: str | None) -> list[str]:
    """The trials of one corridor of `hazards` hazards, of which the robot passed the first `passed` before its
    episode ended with `outcome`: "success" for each hazard passed, then the end reason (collision, stuck,
    timeout, ...) for the hazard it failed at; the hazards never reached after that failure are no trials, nor
    is a hazard still ahead of an episode not ended (`outcome` None)."""
    verdicts = ["success"] * passed
    if passed < hazards and outcome not in (None, "success"):
        verdicts.append(outcome)
    return verdicts


class NavSim(BaseSim):
    """The corridor task; frames are {"rgb": uint8[84,84,3], "depth": float32[84,84]}."""

    task = "nav"
    max_steps = 300
    camera = True  # False: no frames rendered (the dynamics and the expert, which reads privileged state, only)

    def __init__(self, embodiment="coco", seed: int = 0, scenario: str = "train", look: str = "building",
                 **overrides: float) -> None:
        self.renderer: RGBDRenderer | None = None
        self.look = check_look(look)
        super().__init__(embodiment, seed, scenario, **overrides)

    def _check_scenario(self, scenario: str) -> str:
        if scenario not in NAV_SCENARIOS:
            raise ValueError(f"nav scenario {scenario!r}: must be one of {NAV_SCENARIOS}")
        return scenario

    def _build(self, scenario: str) -> None:
        if self.renderer is None:
            self.renderer = RGBDRenderer(self.profile.nav_camera)
        self._start(build_world(scenario, self.world_rng, self.look))

    def _start(self, world: NavWorld) -> None:
        self.world = world
        self.robot.place(*world.start)
        self._x_history = [self.robot.x]
        self.passed = [False] * len(world.hazards)
        self.expert_memory = nav_expert.Memory()

    def load_world(self, world: NavWorld) -> dict[str, np.ndarray]:
        """Restarts the episode in a hand-built world (tests, demos); returns the first frame."""
        self._start(world)
        self.steps, self.t, self.outcome, self._expert_cache = 0, 0.0, None, None
        self._restart_trail()
        self.frame = self._observe()
        return self.frame

    # ------------------------------------------------------------------ physics
    def _move_world(self, dt: float) -> None:
        keep = self.profile.radius_m + KEEP_CLEAR_M
        xy = (self.robot.x, self.robot.y)
        for w in self.world.walkers:
            w.update(dt, self.robot.t, xy, keep + w.radius)

    def _begin_step(self) -> None:
        # walls and obstacles farther than the robot can travel in one period need no check in its substeps
        reach = 1.3 * max(self.profile.v_max, self.profile.v_reverse) * CONTROL_DT + 0.05
        self._static_far = self._static_clearance() > reach

    def _collides(self) -> bool:
        if self._people_clearance() < 0.0:
            return True
        return not self._static_far and self._static_clearance() < 0.0

    def contact_distance(self) -> float:
        """Clearance between the robot's body and the nearest wall, obstacle or person (< 0: contact)."""
        return min(self._static_clearance(), self._people_clearance())

    def _static_clearance(self) -> float:
        return self._static_clearance_at(self.robot.x, self.robot.y)

    def _static_clearance_at(self, x: float, y: float) -> float:
        r, w = self.profile.radius_m, self.world
        d = float(point_segment_distance(x, y, w.walls).min())
        if len(w.boxes):
            d = min(d, float(point_box_distance(x, y, w.boxes).min()))
        for bx, by, br, _ in w.bins:
            d = min(d, math.hypot(bx - x, by - y) - br)
        return d - r

    def _people_clearance(self) -> float:
        x, y = self.robot.x, self.robot.y
        d = min((math.hypot(p.x - x, p.y - y) - p.radius for p in self.world.walkers), default=math.inf)
        return d - self.profile.radius_m

    def _time_to_contact(self, a_n: np.ndarray) -> float:
        """The robot rolled forward under `a_n` (first-order velocity lag, after its latency), people at their
        velocity, in `TTC_DT` steps over `TTC_HORIZON_S`: the first instant of contact."""
        p, r = self.profile, self.robot
        v_cmd, w_cmd = p.command(np.clip(a_n, -1.0, 1.0))
        x, y, th, v, w = r.x, r.y, r.theta, r.v, r.w
        for k in range(1, round(TTC_HORIZON_S / TTC_DT) + 1):
            t = k * TTC_DT
            if t > p.latency_s:
                v += (v_cmd - v) * (1.0 - math.exp(-TTC_DT / p.tau_v))
                w += (w_cmd - w) * (1.0 - math.exp(-TTC_DT / p.tau_w))
            th += w * TTC_DT
            x, y = x + v * math.cos(th) * TTC_DT, y + v * math.sin(th) * TTC_DT
            people = min((math.hypot(q.x + q.vx * t - x, q.y + q.vy * t - y) - q.radius for q in self.world.walkers),
                         default=math.inf)
            if min(self._static_clearance_at(x, y), people - p.radius_m) < 0.0:
                return t
        return NOT_SEEN

    def _after_step(self) -> None:
        x = self.robot.x
        self.last_reward = x - self._x_history[-1] - 0.01
        self._x_history.append(x)
        for i, (zone, _) in enumerate(self.world.hazards):
            self.passed[i] = self.passed[i] or (self.outcome is None and x > ZONES_X[zone] + ZONE_HALF_M)
        if self.outcome == "collision":
            self.last_reward -= 10.0
        elif x >= GOAL_X:
            self.outcome = "success"
            self.last_reward += 10.0
        elif self.steps >= STUCK_WINDOW_STEPS and x - self._x_history[-1 - STUCK_WINDOW_STEPS] < STUCK_MIN_PROGRESS_M:
            self.outcome = "stuck"
            self.last_reward -= 5.0

    def hazard_verdicts(self) -> list[str]:
        """One verdict per hazard met, in the order met (`hazard_verdicts` below)."""
        return hazard_verdicts(len(self.passed), sum(self.passed), self.outcome)

    @property
    def score(self) -> float:
        """Fraction of the hazards passed (1/0 for success/failure when the corridor has none)."""
        if not self.passed:
            return 1.0 if self.outcome == "success" else 0.0
        return float(np.mean(self.passed))

    # ------------------------------------------------------------------ sensing
    def _observe(self) -> dict[str, np.ndarray]:
        if not self.camera:  # frames draw only on sensor_rng: the world and the robot move the same without them
            return {}
        rgb, depth = self.renderer.render(self.robot.pose(), self.world.scene(), self.world.look, self.sensor_rng)
        return {"rgb": rgb, "depth": depth}

    def _expert(self) -> np.ndarray:
        return nav_expert.act(self)

    def _world_state(self) -> dict[str, Any]:
        w = self.world
        people = np.array([[p.x, p.y, p.vx, p.vy, p.radius] for p in w.walkers], np.float64).reshape(-1, 5)
        # every static obstacle as a circle (x, y, radius): the SimState message's obstacle rows
        box_circles = [((x0 + x1) / 2, (y0 + y1) / 2, math.hypot(x1 - x0, y1 - y0) / 2) for x0, y0, x1, y1 in w.boxes]
        obstacles = np.array(box_circles + [tuple(b[:3]) for b in w.bins], np.float64).reshape(-1, 3)
        return {
            "obstacles": obstacles, "box_extents": w.boxes.copy(), "bins": w.bins.copy(), "people": people,
            "people_kinds": [p.kind for p in w.walkers],
            "hazards": [kind for _, kind in w.hazards], "passed": list(self.passed),
        }
