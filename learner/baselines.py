"""Baselines for the comparison tables only, never the method (the paper's Section V, "Baseline").

- `reward_td3`: plain SB3 `TD3` on the fake robot's task reward, no human, with PVP4Real's networks and
  hyper-parameters (N = 1024, lr 1e-4, τ = 0.05, γ = 0.99) plus Gaussian exploration noise, since
  nobody else explores for it.
- `collect_expert` + `offline_bc`: the paper's BC baseline: the expert drives alone for a number of
  steps, then the same policy network is trained offline with the MSE loss for many epochs.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import TD3
from stable_baselines3.common.noise import NormalActionNoise

from pvp4real.learner.algorithm import PVP4Real
from pvp4real.learner.augment import augment as shifted
from pvp4real.learner.losses import bc_term
from pvp4real.learner.networks import act, default_policy_kwargs, prepare

ENV_IDS = {"nav": "Pvp4Real/Nav-v0", "follow": "Pvp4Real/Follow-v0"}


def make_env(task: str, embodiment: str = "coco", human: bool = True, obs: str = "image",
             look: str | None = None) -> gym.Env:
    """The fake robot's Gymnasium env of a task (registered by `pvp4real.common.sim`); `obs` "state": nav's
    privileged state instead of the camera (`common.sim.state_obs`); `look`: nav's corridor appearance."""
    import pvp4real.common.sim  # noqa: F401  (registers the envs)
    from pvp4real.common.sim.envs import StateObservation, check_obs

    env = gym.make(ENV_IDS[task], embodiment=embodiment, human=human, look=look)
    return StateObservation(env) if check_obs(task, obs) == "state" else env


def reward_td3(env: gym.Env, seed: int = 0, batch_size: int = 1024, exploration_std: float = 0.1,
               **kwargs: Any) -> TD3:
    """SB3's TD3 on `env`'s reward (pass an env without the simulated human: `make_env(..., human=False)`)."""
    space = env.observation_space
    if len(space.shape) == 3:  # SB3 will transpose a channel-last image env; size the CNN for that
        space = spaces.Box(0, 255, (space.shape[2], *space.shape[:2]), dtype=np.uint8)
    noise = NormalActionNoise(np.zeros(2), np.full(2, exploration_std))
    options: dict[str, Any] = {"learning_rate": 1e-4, "batch_size": batch_size, "tau": 0.05, "gamma": 0.99,
                               "learning_starts": 0, "action_noise": noise, "seed": seed,
                               "policy_kwargs": default_policy_kwargs(space)}
    options.update(kwargs)
    return TD3("CnnPolicy" if len(space.shape) == 3 else "MlpPolicy", env, **options)


def collect_expert(task: str, embodiment: str, steps: int, seed: int, obs: str = "image",
                   look: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(observations, expert actions) of `steps` steps of the privileged expert driving alone (`make_env`'s
    `obs` and `look`)."""
    env = make_env(task, embodiment, human=False, obs=obs, look=look)
    sim = env.unwrapped.sim
    current, _ = env.reset(seed=seed)
    observations, actions = [], []
    for _ in range(steps):
        action = np.clip(sim.expert_action(), -1.0, 1.0).astype(np.float32)
        observations.append(current)
        actions.append(action)
        current, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            current, _ = env.reset()
    env.close()
    return np.stack(observations), np.stack(actions)


def offline_bc(observations: np.ndarray, actions: np.ndarray, observation_space: spaces.Space, epochs: int = 5000,
               batch_size: int = 1024, learning_rate: float = 1e-4, seed: int = 0, device: str = "auto",
               augment: bool = False) -> PVP4Real:
    """A PVP4Real model (variant `bc`) whose actor was fitted to (obs, action) pairs by MSE, offline.

    Only the actor is trained (the critic plays no part in BC); `export_policy()` works as usual. `augment`:
    every minibatch's images randomly shifted (`learner.augment`), as PVP4Real's `augment` does online.
    """
    model = PVP4Real.from_spaces(observation_space, spaces.Box(-1.0, 1.0, (2,), dtype=np.float32), variant="bc",
                                 learning_rate=learning_rate, batch_size=batch_size, seed=seed, device=device,
                                 augment=augment)
    raw = th.as_tensor(_model_layout(observations, model.observation_space), device=model.device)
    obs = prepare(raw, model.observation_space, model.policy.normalize_images)  # once, not once per minibatch
    target = th.as_tensor(actions, dtype=th.float32, device=model.device)
    generator = th.Generator().manual_seed(seed)
    model.actor.set_training_mode(True)
    for _ in range(epochs):
        order = th.randperm(len(obs), generator=generator).to(model.device)
        for chunk in order.split(batch_size):
            batch = shifted(obs[chunk], model.observation_space, generator=generator) if augment else obs[chunk]
            loss = bc_term(act(model.actor, batch), target[chunk])
            model.actor.optimizer.zero_grad()
            loss.backward()
            model.actor.optimizer.step()
    model.actor.set_training_mode(False)
    return model


def _model_layout(observations: np.ndarray, space: spaces.Space) -> np.ndarray:
    if observations.shape[1:] != space.shape and observations.ndim == 4:
        return np.ascontiguousarray(np.moveaxis(observations, -1, 1))  # channel-last stacks -> channel-first
    return observations
