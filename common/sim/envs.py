"""Gymnasium envs of the two tasks with the simulated human inside (how researchers run PVP4Real).

`step(a_n)` asks the simulated human about the novice action a_n; when it engages, its action a_h is applied
instead. `info` carries `takeover` (bool), `takeover_start` (first step of an engagement), `raw_action` (the
applied action), `a_n`, `expert_action`, and on the last step `reason` and `score`. The reward is the task reward,
for reward-based baselines only; PVP4Real never reads it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from ..obs import FrameStack, action_space, observation_space
from .base import BaseSim
from .follow import FollowSim
from .human import DEFAULT_EPSILON, DEFAULT_SIGMA, SimulatedHuman
from .nav import NavSim
from .state_obs import STATE_DIM, StateObserver, privileged_obs

ENV_IDS = {"nav": "Pvp4Real/Nav-v0", "follow": "Pvp4Real/Follow-v0"}
# "image": the camera's frame stack, as on the robot; "state": nav's privileged state (state_obs), an upper bound
OBS_KINDS = ("image", "state")


def make_sim(task: str, embodiment: str = "coco", seed: int = 0, scenario: str = "train", look: str | None = None,
             **profile_overrides: float) -> BaseSim:
    """The fake robot of one task (contracts.md); `profile_overrides` e.g. latency_s=0.2, v_noise=0; `look` (nav
    only): "building" (default, one corridor's appearance) or "random" (drawn per episode)."""
    if task == "nav":
        return NavSim(embodiment, seed, scenario, look=look or "building", **profile_overrides)
    if task == "follow":
        if look not in (None, "building"):
            raise ValueError(f"look {look!r}: only the nav task has looks")
        return FollowSim(embodiment, seed, scenario, **profile_overrides)
    raise ValueError(f"task {task!r}: must be nav or follow")


class Pvp4RealEnv(gym.Env):
    """One task of the fake robot as a Gymnasium env, stacked observations exactly as the actor builds them."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(self, task: str, embodiment: str = "coco", scenario: str = "train", human: bool = True,
                 sigma: Sequence[float] = DEFAULT_SIGMA, epsilon: float = DEFAULT_EPSILON,
                 render_mode: str | None = None, look: str | None = None, **profile_overrides: float) -> None:
        self.task = task
        self.sim = make_sim(task, embodiment, seed=0, scenario=scenario, look=look, **profile_overrides)
        self.stack = FrameStack(task)
        self.observation_space = observation_space(task)
        self.action_space = action_space()
        self.human = SimulatedHuman(sigma, epsilon) if human else None
        self.render_mode = render_mode

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        episode_seed = int(self.np_random.integers(2**31))
        frame = self.sim.reset(seed=episode_seed, scenario=(options or {}).get("scenario"))
        if self.human is not None:
            self.human.reset()
        info = {"episode_seed": episode_seed, "scenario": self.sim.scenario}
        return (self.stack.reset(frame) if frame else self._blank()), info

    def step(self, action: np.ndarray):
        a_n = np.clip(np.nan_to_num(np.asarray(action, np.float32).reshape(2)), -1.0, 1.0)
        expert = self.sim.expert_action()
        engaged, start, applied = False, False, a_n
        if self.human is not None:
            engaged, start, a_h = self.human.step(a_n, expert, self.sim.watch(a_n))
            applied = a_h if engaged else a_n
        frame = self.sim.step(applied)
        obs = self.stack.push(frame) if frame else self._blank()
        outcome = self.sim.outcome
        info: dict[str, Any] = {"takeover": engaged, "takeover_start": start, "raw_action": applied.copy(),
                                "a_n": a_n, "expert_action": expert}
        if outcome is not None:
            info.update(reason=outcome, score=self.sim.score)
        return obs, float(self.sim.last_reward), outcome not in (None, "timeout"), outcome == "timeout", info

    def _blank(self) -> np.ndarray:
        """The observation of a sim that renders no frames (a wrapper observes its state instead)."""
        return np.zeros(self.observation_space.shape, self.observation_space.dtype)

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        from .snapshot import camera_view

        return camera_view(self.sim)


class NavEnv(Pvp4RealEnv):
    def __init__(self, **kwargs: Any) -> None:
        super().__init__("nav", **kwargs)


class FollowEnv(Pvp4RealEnv):
    def __init__(self, **kwargs: Any) -> None:
        super().__init__("follow", **kwargs)


def register_envs() -> None:
    """Registers Pvp4Real/Nav-v0 and Pvp4Real/Follow-v0 (idempotent)."""
    for env_id, cls in ((ENV_IDS["nav"], "NavEnv"), (ENV_IDS["follow"], "FollowEnv")):
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=f"pvp4real.common.sim.envs:{cls}")


def check_obs(task: str, obs: str) -> str:
    if obs not in OBS_KINDS:
        raise ValueError(f"obs {obs!r}: must be one of {OBS_KINDS}")
    if obs == "state" and task != "nav":
        raise ValueError(f"obs 'state': only the nav task has a privileged state vector, not {task!r}")
    return obs


def observer(task: str, obs: str, sim: BaseSim) -> FrameStack | StateObserver:
    """What turns a sim's frames into observations: the actor's frame stack, or the privileged state."""
    return StateObserver(sim) if check_obs(task, obs) == "state" else FrameStack(task)


class StateObservation(gym.ObservationWrapper):
    """A nav env that observes `state_obs.privileged_obs` of its sim instead of the camera's frame stack
    (same simulated human, same rewards and infos): float32[STATE_DIM] in [-1, 1]."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        check_obs(env.unwrapped.task, "state")
        env.unwrapped.sim.camera = False  # nothing reads the frames: no need to render them (same episodes)
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (STATE_DIM,), dtype=np.float32)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return privileged_obs(self.env.unwrapped.sim)
