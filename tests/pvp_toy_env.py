"""Small hand-made Gymnasium envs with a scripted human, for the learner's tests.

`ToyFollowEnv`: keep a drifting target centred and at distance. The state is (bearing error,
distance error); the expert is linear in it; the scripted human takes over when the novice action is
unlikely under N(expert, σ²) (the paper's rule, ε = 0.05) and then applies the expert's action.
`ToyImageEnv`: the same task seen as a tiny channel-first uint8 image stack, to exercise the CNN path.
Both follow the convention of simulated-human envs: `info` has `takeover`, `takeover_start`, `raw_action`.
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
    """ToyFollowEnv seen through a 5-frame stack of 4-channel 24x24 uint8 frames (channel-first [20, 24, 24])."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.observation_space = gym.spaces.Box(0, 255, shape=(20, 24, 24), dtype=np.uint8)
        self.stack: list[np.ndarray] = []

    def _frame(self) -> np.ndarray:
        frame = np.zeros((4, 24, 24), dtype=np.uint8)
        col = int(np.clip(12 + 5 * self.state[0], 0, 23))
        row = int(np.clip(12 + 5 * self.state[1], 0, 23))
        frame[:, row, col] = 255
        frame[3] = np.uint8(self.t % 256)
        return frame

    def _obs(self) -> np.ndarray:
        frame = self._frame()
        if not self.stack or self.t == 0:
            self.stack = [frame] * 5
        else:
            self.stack = [*self.stack[1:], frame]
        return np.concatenate(self.stack, axis=0)


class TakeoverLog(BaseCallback):
    """SB3 callback: the `info["takeover"]` flag of every step `learn()` takes."""

    def __init__(self) -> None:
        super().__init__()
        self.takeovers: list[bool] = []

    def _on_step(self) -> bool:
        self.takeovers.append(bool(self.locals["infos"][0]["takeover"]))
        return True
