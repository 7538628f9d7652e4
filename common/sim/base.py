"""What both tasks' simulators share: seeding, the control step with collision substeps, end reasons."""

from __future__ import annotations

import collections
import math
from typing import Any

import numpy as np

from .human import NOT_SEEN, STALL_S, Watch
from .profiles import CONTROL_DT, SUBSTEPS, Profile, get_profile
from .robot import Robot

STALL_STEPS = round(STALL_S / CONTROL_DT)

REASONS = ("success", "collision", "stuck", "lost", "too_close", "too_far", "timeout")
FAILURES = tuple(r for r in REASONS if r != "success")


class BaseSim:
    """One robot in one task's world, stepped at the 5 Hz control rate.

    Deterministic by seed: an episode seed fixes the world (scenario), the actuator noise and the sensor noise,
    each from its own stream, so a world does not change with the policy that drives in it.
    """

    task = ""
    max_steps = 300

    def __init__(self, embodiment: str | Profile = "coco", seed: int = 0, scenario: str = "train",
                 **profile_overrides: float) -> None:
        self.profile = get_profile(embodiment, **profile_overrides)
        self.scenario = scenario
        self._episode_seeds = np.random.default_rng(seed)
        self.outcome: str | None = None
        self.reset(seed=seed)

    # ------------------------------------------------------------------ episode
    def reset(self, seed: int | None = None, scenario: str | None = None) -> dict[str, np.ndarray]:
        """Starts an episode (a fresh seed from the sim's own sequence when `seed` is None); returns the frame."""
        if scenario is not None:
            self.scenario = self._check_scenario(scenario)
        self.episode_seed = int(self._episode_seeds.integers(2**31)) if seed is None else int(seed)
        world_ss, motion_ss, sensor_ss = np.random.SeedSequence([self.episode_seed, len(self.task)]).spawn(3)
        self.world_rng = np.random.default_rng(world_ss)
        self.sensor_rng = np.random.default_rng(sensor_ss)
        self.robot = Robot(self.profile, np.random.default_rng(motion_ss))
        self.steps, self.t = 0, 0.0
        self.outcome = None
        self.last_reward = 0.0
        self._expert_cache: tuple[int, np.ndarray] | None = None
        self._build(self._check_scenario(self.scenario))
        self._restart_trail()
        self.frame = self._observe()
        return self.frame

    def _restart_trail(self) -> None:
        self._trail: collections.deque[tuple[float, float]] = collections.deque(maxlen=STALL_STEPS + 1)
        self._trail.append((self.robot.x, self.robot.y))

    def step(self, action: np.ndarray) -> dict[str, np.ndarray]:
        """One control period (1/5 s) under the normalised action; returns the new frame."""
        if self.outcome is not None:
            raise RuntimeError(f"episode over ({self.outcome}): call reset()")
        action = np.nan_to_num(np.asarray(action, dtype=np.float64).reshape(2), nan=0.0, posinf=0.0, neginf=0.0)
        self.robot.send(np.clip(action, -1.0, 1.0))
        self._begin_step()
        for _ in range(SUBSTEPS):
            self._move_world(self.robot.dt)
            before = self.robot.advance()
            if self._collides():
                self.robot.undo(before)
                self.robot.stop()
                self.outcome = "collision"
                break
        self.steps += 1
        self.t = self.steps * CONTROL_DT
        self._trail.append((self.robot.x, self.robot.y))
        self.frame = self._observe()  # first: what the robot sees now can end the episode (a lost person)
        self._after_step()
        if self.outcome is None and self.steps >= self.max_steps:
            self.outcome = "timeout"
        return self.frame

    @property
    def done(self) -> bool:
        return self.outcome is not None

    def expert_action(self) -> np.ndarray:
        """The privileged expert's normalised action for the current state (computed once per step)."""
        if self._expert_cache is None or self._expert_cache[0] != self.steps:
            self._expert_cache = (self.steps, np.clip(self._expert(), -1.0, 1.0).astype(np.float32))
        return self._expert_cache[1].copy()

    def watch(self, a_n: np.ndarray) -> Watch:
        """What a person watching sees besides the action (`human.Watch`): the distance moved over the last
        second (`NOT_SEEN` before a second has passed), and the time to contact if the robot kept `a_n`."""
        moved = NOT_SEEN
        if len(self._trail) == self._trail.maxlen:
            (x0, y0), (x1, y1) = self._trail[0], self._trail[-1]
            moved = math.hypot(x1 - x0, y1 - y0)
        return Watch(moved_m=moved, ttc_s=self._time_to_contact(np.asarray(a_n, np.float64).reshape(2)))

    def _time_to_contact(self, a_n: np.ndarray) -> float:
        """Seconds until the robot, keeping `a_n`, would touch something that ends the episode (a task with
        nothing to run into: `NOT_SEEN`)."""
        return NOT_SEEN

    def sim_state(self) -> dict[str, Any]:
        """Privileged state for a remote simulated human (the SimState message): plain floats, lists, arrays."""
        r = self.robot
        state: dict[str, Any] = {
            "task": self.task, "embodiment": self.profile.name, "scenario": self.scenario,
            "episode_seed": self.episode_seed, "step": self.steps, "t": self.t,
            "robot": {"x": r.x, "y": r.y, "theta": r.theta, "v": r.v, "w": r.w},
            "expert_action": self.expert_action(),
            "outcome": self.outcome,
        }
        state.update(self._world_state())
        return state

    # ------------------------------------------------------------------ per task
    def _check_scenario(self, scenario: str) -> str:
        raise NotImplementedError

    def _build(self, scenario: str) -> None:
        raise NotImplementedError

    def _begin_step(self) -> None:
        """Before the substeps of one control period (a task may precompute its collision checks here)."""

    def _move_world(self, dt: float) -> None:
        raise NotImplementedError

    def _collides(self) -> bool:
        raise NotImplementedError

    def _after_step(self) -> None:
        raise NotImplementedError

    def _observe(self) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def _expert(self) -> np.ndarray:
        raise NotImplementedError

    def _world_state(self) -> dict[str, Any]:
        return {}

