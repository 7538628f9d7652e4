"""Small hand-made Gymnasium envs with a scripted human, for the learner's tests.

`ToyFollowEnv`: keep a drifting target centred and at distance. The state is (bearing error,
distance error); the expert is linear in it; the scripted human takes over when the novice action is
unlikely under N(expert, σ²) (the paper's rule, ε = 0.05) and then applies the expert's action.
`ToyImageEnv`: the same task seen as a tiny channel-first uint8 image stack (any channel count and
depth), to exercise the CNN path and the frame store. Wrappers make the variants SB3 users bring:
offset observations (for VecNormalize), Dict observations, an `info` missing a key, a `raw_action`
outside the action space. All follow the convention of simulated-human envs: `info` has `takeover`,
`takeover_start`, `raw_action`.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

SIGMA = np.array([0.46, 0.14], dtype=np.float32)  # (throttle, steer), docs/contracts.md


def density(a: np.ndarray, mean: np.ndarray, sigma: np.ndarray = SIGMA) -> float:
    z = (a - mean) / sigma
    return float(np.exp(-0.5 * np.dot(z, z)) / (2 * np.pi * np.prod(sigma)))


class ToyFollowEnv(gym.Env):
    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012

    def __init__(self, episode_steps: int = 100, epsilon: float = 0.05, human: bool = True) -> None:
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.episode_steps, self.epsilon, self.human = episode_steps, epsilon, human
        self.state = np.zeros(2, dtype=np.float32)
        self.prev = np.zeros(2, dtype=np.float32)
        self.t, self.drift, self.was_taken_over = 0, 0.0, False

    def expert(self) -> np.ndarray:
        bearing, dist = self.state
        return np.clip(np.array([1.5 * dist, 2.0 * bearing], dtype=np.float32), -1, 1)

    def _obs(self) -> np.ndarray:
        return np.concatenate([self.state, self.prev]).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.state = self.np_random.uniform(-0.5, 0.5, size=2).astype(np.float32)
        self.prev = self.state.copy()
        self.t, self.was_taken_over = 0, False
        self.drift = float(self.np_random.uniform(-0.5, 0.5))
        return self._obs(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        novice = np.clip(np.asarray(action, dtype=np.float32), -1, 1)
        expert = self.expert()
        takeover = self.human and density(novice, expert) < self.epsilon
        applied = expert if takeover else novice
        if self.np_random.random() < 0.05:
            self.drift = float(self.np_random.uniform(-0.5, 0.5))
        self.prev = self.state.copy()
        bearing, dist = self.state
        bearing += 0.2 * (self.drift - applied[1])
        dist += 0.2 * (0.3 * self.drift - applied[0])
        self.state = np.clip(np.array([bearing, dist], dtype=np.float32), -2, 2)
        self.t += 1
        lost = bool(np.abs(self.state).max() >= 2)
        info = {"takeover": bool(takeover), "takeover_start": bool(takeover and not self.was_taken_over),
                "raw_action": applied.copy()}
        self.was_taken_over = bool(takeover)
        reward = -float(np.abs(self.state).sum())
        return self._obs(), reward, lost, self.t >= self.episode_steps and not lost, info


class ToyImageEnv(ToyFollowEnv):
    """ToyFollowEnv seen through a stack of `stack` uint8 frames of `frame_channels` channels, channel-first.

    The default is 5 frames of 4 channels, 24x24 ([20, 24, 24], RGB-D-like); `frame_channels=3` is RGB,
    1 grey. With `record=True`, `emitted` keeps every observation returned (to check stored stacks).
    """

    def __init__(self, frame_channels: int = 4, stack: int = 5, size: int = 24, record: bool = False,
                 **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.frame_channels, self.n_stack, self.size = frame_channels, stack, size
        self.observation_space = gym.spaces.Box(0, 255, shape=(frame_channels * stack, size, size), dtype=np.uint8)
        self.stack: list[np.ndarray] = []
        self.emitted: list[np.ndarray] | None = [] if record else None

    def _frame(self) -> np.ndarray:
        frame = np.zeros((self.frame_channels, self.size, self.size), dtype=np.uint8)
        mid = self.size // 2
        col = int(np.clip(mid + 5 * self.state[0], 0, self.size - 1))
        row = int(np.clip(mid + 5 * self.state[1], 1, self.size - 1))
        frame[:, row, col] = 255
        frame[-1, 0] = np.uint8(self.t % 256)  # a time stamp row: no two frames of an episode are equal
        return frame

    def _obs(self) -> np.ndarray:
        frame = self._frame()
        if not self.stack or self.t == 0:
            self.stack = [frame] * self.n_stack
        else:
            self.stack = [*self.stack[1:], frame]
        obs = np.concatenate(self.stack, axis=0)
        if self.emitted is not None:
            self.emitted.append(obs.copy())
        return obs


class OffsetObs(gym.ObservationWrapper):
    """Observations 100 + 10·obs: far from zero mean and unit scale, as VecNormalize is there to fix."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, env.observation_space.shape, dtype=np.float32)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return (100.0 + 10.0 * observation).astype(np.float32)


class DictObs(gym.ObservationWrapper):
    """ToyFollowEnv's observation as a Dict: `state` (bearing, distance errors) and `prev` (the last state)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        box = gym.spaces.Box(-np.inf, np.inf, (2,), dtype=np.float32)
        self.observation_space = gym.spaces.Dict({"state": box, "prev": box})

    def observation(self, observation: np.ndarray) -> dict[str, np.ndarray]:
        return {"state": observation[:2].copy(), "prev": observation[2:].copy()}


class DropInfoKey(gym.Wrapper):
    """An env that forgot one of the simulated-human keys of `info`."""

    def __init__(self, env: gym.Env, key: str) -> None:
        super().__init__(env)
        self.key = key

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        info.pop(self.key, None)
        return obs, reward, terminated, truncated, info


class OverdriveHuman(gym.Wrapper):
    """Reports the human's `raw_action` times `gain`: outside the action space, as a raw stick can be."""

    def __init__(self, env: gym.Env, gain: float = 3.0) -> None:
        super().__init__(env)
        self.gain = gain

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["raw_action"] = info["raw_action"] * self.gain
        return obs, reward, terminated, truncated, info


class TakeoverLog(BaseCallback):
    """SB3 callback: the `info["takeover"]` flag of every step `learn()` takes."""

    def __init__(self) -> None:
        super().__init__()
        self.takeovers: list[bool] = []

    def _on_step(self) -> bool:
        self.takeovers.append(bool(self.locals["infos"][0]["takeover"]))
        return True


class VecLog(BaseCallback):
    """SB3 callback: per step and env index, the observation the step started from and its `info`."""

    def __init__(self) -> None:
        super().__init__()
        self.steps: list[tuple[int, Any, dict[str, Any]]] = []

    def _on_step(self) -> bool:
        last = self.model._last_obs  # still the step's s: SB3 moves it on after the callback
        for i, info in enumerate(self.locals["infos"]):
            obs = {k: v[i].copy() for k, v in last.items()} if isinstance(last, dict) else last[i].copy()
            self.steps.append((i, obs, dict(info)))
        return True
