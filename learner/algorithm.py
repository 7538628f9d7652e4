"""PVP4Real as a stable-baselines3 algorithm: a `TD3` subclass (the paper's Section III; docs/how-it-works.md).

Two ways to use it:
- `PVP4Real("MlpPolicy" | "CnnPolicy" | "MultiInputPolicy", env).learn(n)` on a Gymnasium env (or a
  VecEnv of several, each with its own human; VecNormalize too) whose `info` carries `takeover`
  (bool) and `raw_action` (the applied action) on every step, and optionally `takeover_start`; the
  novice action is the one the model passed to `env.step`. No reward is used.
- the feed API of the learner service: `PVP4Real.from_spaces(obs_space, act_space)`,
  `add_transition(..., source=robot)`, `train(gradient_steps)`, `export_policy()`.

`train()` keeps SB3's TD3 order: no-grad target, critic step, delayed actor step, Polyak update.
"""

from __future__ import annotations

import sys
import time
from typing import Any, ClassVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import TD3
from stable_baselines3.common.logger import HumanOutputFormat, Logger
from stable_baselines3.common.preprocessing import is_image_space, is_image_space_channels_first
from stable_baselines3.common.type_aliases import GymEnv
from stable_baselines3.common.utils import configure_logger, polyak_update
from stable_baselines3.common.vec_env import VecTransposeImage

from pvp4real.common.policy_net import build_policy
from pvp4real.learner import losses, networks
from pvp4real.learner.augment import augment
from pvp4real.learner.buffers import HumanNoviceBuffers, Obs
from pvp4real.learner.networks import default_policy_kwargs, policy_spec


class PVP4Real(TD3):
    """TD3 with two buffers, the proxy-value critic loss and the masked BC policy loss.

    Paper defaults: N = 1024, lr 1e-4, B = `proxy_value` = 1, λ_BC = `bc_weight` = 2 (see below), γ = 0.99,
    τ = 0.05, no exploration noise (the human is the exploration), training from the first step.
    λ_BC weighs the BC error averaged over action dimensions, as the reference code does (so it does not grow
    with the action size); its default 2 equals the paper's λ_BC = 1 on the sum over 2-D actions, the setting
    every follow result here was measured with: at 1 the mean form learned measurably worse (10 seeds of the
    CI learning run, takeover over the last 200 steps 0.104 ± 0.071 against 0.061 ± 0.046; docs/benchmarks.md).
    `buffer_size` is the capacity of each of D_h and D_n. `policy_delay` is 1, not TD3's 2: the paper
    updates the policy at every interaction, and on the Follow task with the simulated human the
    takeover rate over steps 400-600 was 0.05 with 1 against 0.21 with 2 (N = 256, mean of 3 seeds).
    `augment`: shift every sampled image batch (s and s', independently per sample) by DrQ's random shift
    (`learner.augment`); off until measured (docs/benchmarks.md); image observations only, a no-op otherwise.
    """

    LOG_KEYS: ClassVar[tuple[str, ...]] = ("critic_td_loss", "critic_proxy_loss", "q_human", "q_novice")

    def __init__(self, policy: str | type, env: GymEnv | str | None, variant: str = "pvp4real",
                 learning_rate: float = 1e-4, buffer_size: int = 100_000, learning_starts: int = 0,
                 batch_size: int = 1024, tau: float = 0.05, gamma: float = 0.99, proxy_value: float = 1.0,
                 bc_weight: float = 2.0, policy_delay: int = 1, replay_buffer_class: type | None = None,
                 augment: bool = False, _init_setup_model: bool = True, **kwargs: Any) -> None:
        self.variant = losses.check_variant(variant)
        self.augment = bool(augment)
        self.proxy_value = float(proxy_value)
        self.bc_weight = float(bc_weight)
        super().__init__(policy, env, learning_rate=learning_rate, buffer_size=buffer_size,
                         learning_starts=learning_starts, batch_size=batch_size, tau=tau, gamma=gamma,
                         policy_delay=policy_delay, replay_buffer_class=replay_buffer_class or HumanNoviceBuffers,
                         _init_setup_model=False, **kwargs)
        if _init_setup_model:
            self._setup_model()

    @classmethod
    def from_spaces(cls, observation_space: spaces.Space, action_space: spaces.Box, policy: str | None = None,
                    **kwargs: Any) -> PVP4Real:
        """A model with no env, fed by `add_transition`; channel-last image spaces are accepted as is."""
        if is_image_space(observation_space) and not is_image_space_channels_first(observation_space):
            observation_space = VecTransposeImage.transpose_space(observation_space)  # what SB3 does to envs
        policy = policy or _default_policy(observation_space)
        model = cls(policy, None, _init_setup_model=False, **kwargs)
        model.observation_space, model.action_space, model.n_envs = observation_space, action_space, 1
        model._setup_model()
        return model

    def _setup_model(self) -> None:
        # The paper's networks unless the caller chose others (idempotent: saved kwargs already hold them).
        self.policy_kwargs = {**default_policy_kwargs(self.observation_space), **self.policy_kwargs}
        super()._setup_model()
        if not hasattr(self, "_logger"):  # fed or loaded models train without learn(), which sets one up
            self.set_logger(_logger(self.verbose, self.tensorboard_log))

    # ---------------------------------------------------------------- training
    def train(self, gradient_steps: int = 1, batch_size: int | None = None) -> None:
        """`gradient_steps` PVP4Real updates on balanced batches; a no-op while both buffers are empty."""
        if self.replay_buffer is None or self.replay_buffer.size() == 0 or gradient_steps <= 0:
            return
        start = time.perf_counter()
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])
        critic_parts, actor_parts = [], []
        for _ in range(gradient_steps):
            self._n_updates += 1
            sampled = self.replay_buffer.sample(batch_size or self.batch_size, env=self._vec_normalize_env)
            batch = self._prepared(sampled)
            actor_due = self._n_updates % self.policy_delay == 0
            shared = self._shared_features(batch, actor_due)
            critic_parts.append(self._critic_step(batch, shared))
            if actor_due:
                actor_parts.append(self._actor_step(batch, shared))
                self._polyak_update()
        self._log_train(critic_parts, actor_parts, gradient_steps / (time.perf_counter() - start))

    def _prepared(self, batch: losses.TransitionBatch) -> losses.TransitionBatch:
        """Observations preprocessed once for every network of the update (`networks.prepare`); with `augment`,
        first randomly shifted, s and s' each with their own offsets (as DrQ does). Shifting the sampled uint8
        images before the float conversion moves a quarter of the bytes (docs/benchmarks.md)."""
        space, normalize = self.observation_space, self.policy.normalize_images
        obs, next_obs = batch.observations, batch.next_observations
        if self.augment:
            obs, next_obs = augment(obs, space), augment(next_obs, space)
        return batch._replace(observations=networks.prepare(obs, space, normalize),
                              next_observations=networks.prepare(next_obs, space, normalize))

    def _shared_features(self, batch: losses.TransitionBatch, actor_due: bool) -> th.Tensor | None:
        """With one extractor shared by actor and critic (SB3's `share_features_extractor`): the features of s,
        computed once for the critic step (detached: as in SB3, the critic does not train it) and the actor
        step. The critic step leaves the extractor unchanged, so these are the values SB3 computes twice."""
        if self.critic.features_extractor is not self.actor.features_extractor:
            return None
        with th.set_grad_enabled(actor_due):
            return networks.features(self.actor, batch.observations)

    def _critic_step(self, batch: losses.TransitionBatch, shared: th.Tensor | None) -> th.Tensor:
        with th.no_grad():
            policy, critic = networks.target_nets(self.actor_target, self.critic_target)
            target = losses.td_target(batch, policy, critic, self.gamma, self.target_policy_noise,
                                      self.target_noise_clip)
        rows = batch.intervened_rows
        q_applied, q_novice = networks.twin_q(self.critic, batch.observations, batch.actions, rows,
                                              batch.novice_actions[rows], None if shared is None else shared.detach())
        loss, parts = losses.critic_loss(batch, q_applied, q_novice, target, self.proxy_value)
        self.critic.optimizer.zero_grad()
        loss.backward()
        self.critic.optimizer.step()
        return th.stack(parts)

    def _actor_step(self, batch: losses.TransitionBatch, shared: th.Tensor | None) -> th.Tensor:
        actions = networks.act(self.actor, batch.observations, shared)
        # Q1's weights get no gradient from the policy loss (SB3 computes and then discards it): freezing
        # them saves a third of the backward pass through Q1. Only the Q heads: a features extractor shared
        # with the actor must still learn from this loss.
        heads = self.critic.q_networks[0]
        heads.requires_grad_(False)
        try:
            q1 = None if self.variant == "bc" else self._q1(batch.observations, actions, shared)
            loss, parts = losses.actor_loss(batch, actions, q1, self.bc_weight, self.variant)
            self.actor.optimizer.zero_grad()
            loss.backward()
        finally:
            heads.requires_grad_(True)
        self.actor.optimizer.step()
        return th.stack(parts)

    def _q1(self, obs: losses.Observations, actions: th.Tensor, shared: th.Tensor | None) -> th.Tensor:
        """Q1(s, π(s)) as SB3's `q1_forward`. The features of s do not depend on the action, so they need no
        gradient (the critic's own are computed without; shared ones are detached, as SB3 does)."""
        if shared is None:
            with th.no_grad():
                feats = networks.features(self.critic, obs)
        else:
            feats = shared.detach()
        return self.critic.q_networks[0](th.cat([feats, actions], dim=1))

    def _polyak_update(self) -> None:
        polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
        polyak_update(self.actor.parameters(), self.actor_target.parameters(), self.tau)
        polyak_update(self.critic_batch_norm_stats, self.critic_batch_norm_stats_target, 1.0)
        polyak_update(self.actor_batch_norm_stats, self.actor_batch_norm_stats_target, 1.0)

    def _log_train(self, critic_parts: list[th.Tensor], actor_parts: list[th.Tensor], updates_per_s: float) -> None:
        # One device sync per train() call, not one per logged number per update.
        critic = th.stack(critic_parts).mean(0).tolist()
        for key, value in zip(self.LOG_KEYS, critic, strict=True):
            self.logger.record(f"train/{key}", value)
        self.logger.record("train/critic_loss", critic[0] + critic[1])
        if actor_parts:
            q_term, bc_term = th.stack(actor_parts).mean(0).tolist()
            self.logger.record("train/actor_q_loss", q_term)
            self.logger.record("train/actor_bc_loss", bc_term)
        self.logger.record("train/buffer_human", self.replay_buffer.human.size())
        self.logger.record("train/buffer_novice", self.replay_buffer.novice.size())
        self.logger.record("train/updates_per_s", updates_per_s)
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")

    # ---------------------------------------------------------------- feed API
    def add_transition(self, obs: Obs, next_obs: Obs, a_n: np.ndarray, a_h: np.ndarray | None,
                       intervened: bool, takeover_start: bool = False, done: bool = False,
                       timeout: bool = False, source: str = "") -> None:
        """One transition `(s, a_n, a_h, I, s')` as the actor built it (channel-last uint8 images are fine);
        `source` is the robot that sent it (frames are deduplicated per source)."""
        self.replay_buffer.add_transition(obs, next_obs, a_n, a_h, intervened, takeover_start, done, timeout,
                                          source=source)
        self.num_timesteps += 1

    def export_policy(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """`(spec, {name: float32 array})` of the actor, for `common.policy_net.build_policy`/`load_params`."""
        spec = policy_spec(self.actor, self.observation_space, int(np.prod(self.action_space.shape)))
        state = self.actor.state_dict()
        with th.random.fork_rng(devices=[]):  # the throw-away net's random init must not move training's RNG
            names = build_policy(spec).state_dict().keys()
        # a copy (never a view of the live weights), in C order whatever the tensor's memory format
        return spec, {name: np.array(state[name].detach().cpu().numpy(), dtype=np.float32, order="C", copy=True)
                      for name in names}


def _default_policy(space: spaces.Space) -> str:
    if isinstance(space, spaces.Dict):
        return "MultiInputPolicy"
    return "CnnPolicy" if is_image_space(space) else "MlpPolicy"


def _logger(verbose: int, tensorboard_log: str | None) -> Logger:
    """SB3's logger without a folder unless TensorBoard needs one (SB3's default makes a /tmp/SB3-* per model)."""
    if tensorboard_log is not None:
        return configure_logger(verbose, tensorboard_log, "PVP4Real")
    return Logger(folder=None, output_formats=[HumanOutputFormat(sys.stdout)] if verbose >= 1 else [])
