"""Networks of PVP4Real as stable-baselines3 parts (the paper's Section III, "Implementation Details").

Box observations: SB3's flatten extractor, then 256-256 MLPs for the policy and for each twin critic.
RGB-D [84, 84, 20]: the paper's CNN (channels 16-32-64-128, then 256-d) as an SB3 features extractor,
one per network (policy and critic do not share it), then 256-256. The CNN layers are built by
`pvp4real.common.policy_net`, so the robot's plain-torch policy has exactly the learner's layout.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import torch as th
from stable_baselines3.common.policies import ContinuousCritic
from stable_baselines3.common.preprocessing import is_image_space, is_image_space_channels_first, preprocess_obs
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor
from stable_baselines3.td3.policies import Actor

from pvp4real.common import policy_net

Observations = th.Tensor | dict[str, th.Tensor]


class PaperCNN(BaseFeaturesExtractor):
    """The paper's CNN on channel-first images (SB3 transposes channel-last envs before the policy)."""

    def __init__(self, observation_space: gym.spaces.Box, features_dim: int = policy_net.FEATURES_DIM,
                 channels: Sequence[int] = policy_net.CNN_CHANNELS, kernels: Sequence[int] = policy_net.CNN_KERNELS,
                 strides: Sequence[int] = policy_net.CNN_STRIDES) -> None:
        super().__init__(observation_space, features_dim)
        if len(observation_space.shape) != 3 or not is_image_space_channels_first(observation_space):
            raise ValueError(f"PaperCNN: expected a channel-first image space, got {observation_space.shape}")
        c, h, w = observation_space.shape
        self.arch = {"channels": list(channels), "kernels": list(kernels), "strides": list(strides),
                     "features_dim": int(features_dim)}
        self.cnn, self.linear = policy_net.cnn_layers(c, h, w, channels, kernels, strides, features_dim)

    def forward(self, observations: th.Tensor) -> th.Tensor:
        # channels-last: ~3x faster convolutions on a CPU; a no-op on batches already `prepare`d
        return self.linear(self.cnn(observations.contiguous(memory_format=th.channels_last)))


def default_policy_kwargs(observation_space: gym.Space, net_arch: Sequence[int] = policy_net.HIDDEN,
                          features_dim: int = policy_net.FEATURES_DIM) -> dict[str, Any]:
    """The paper's networks for this observation space (SB3 `policy_kwargs` of a TD3 policy)."""
    kwargs: dict[str, Any] = {"net_arch": list(net_arch), "share_features_extractor": False}
    if is_image_space(observation_space):
        kwargs["features_extractor_class"] = PaperCNN
        kwargs["features_extractor_kwargs"] = {"features_dim": features_dim}
    return kwargs


def policy_spec(actor: th.nn.Module, observation_space: gym.Space, act_dim: int) -> dict:
    """The `common.policy_net` spec of an SB3 TD3 actor built from `default_policy_kwargs`."""
    layers = list(actor.mu)
    if any(isinstance(m, th.nn.Module) and not isinstance(m, th.nn.Linear | th.nn.ReLU | th.nn.Tanh) for m in layers):
        raise NotImplementedError("export of a policy head other than Linear-ReLU layers and a Tanh output")
    hidden = [m.out_features for m in layers if isinstance(m, th.nn.Linear)][:-1]
    extractor = actor.features_extractor
    if isinstance(extractor, PaperCNN):
        c, h, w = observation_space.shape
        return policy_net.cnn_spec((h, w, c), act_dim, hidden, **extractor.arch)
    if isinstance(extractor, FlattenExtractor) and not is_image_space(observation_space):
        return policy_net.mlp_spec(int(gym.spaces.flatdim(observation_space)), act_dim, hidden)
    raise NotImplementedError(f"export of a policy with a {type(extractor).__name__} extractor")


def prepare(obs: Observations, space: gym.Space, normalize_images: bool = True) -> Observations:
    """A sampled batch as every network of one update takes it: SB3's preprocessing (uint8 images to float
    in [0, 1], the same values) done once, with images in channels-last memory (still NCHW logically).

    SB3's `extract_features` preprocesses on every network call: five or six `x.float() / 255` of the batch
    per update, 63 ms each at N = 256 on RGB-D (2 threads), against 49 ms for this one pass. Channels-last
    makes the CPU convolutions about 3x faster (measured, docs/benchmarks.md).
    """
    if isinstance(space, gym.spaces.Dict):
        return {k: prepare(v, space[k], normalize_images) for k, v in obs.items()}
    if normalize_images and is_image_space(space) and obs.dim() == 4:
        out = th.empty(obs.shape, dtype=th.float32, device=obs.device, memory_format=th.channels_last)
        return out.copy_(obs).div_(255.0)  # one conversion pass, then in place: what preprocess_obs computes
    return preprocess_obs(obs, space, normalize_images=normalize_images)


def features(net: ContinuousCritic | Actor, obs: Observations) -> th.Tensor:
    """The features of a prepared batch (`prepare`): the extractor alone, without SB3's second preprocessing."""
    return net.features_extractor(obs)


def act(actor: Actor, obs: Observations, feats: th.Tensor | None = None) -> th.Tensor:
    """π(s) on a prepared batch (or on its features, when already computed)."""
    return actor.mu(features(actor, obs) if feats is None else feats)


def q_values(critic: ContinuousCritic, feats: th.Tensor, actions: th.Tensor) -> list[th.Tensor]:
    """Each twin critic's Q from features and actions."""
    inputs = th.cat([feats, actions], dim=1)
    return [q_net(inputs) for q_net in critic.q_networks]


def critic_features(critic: ContinuousCritic, obs: Observations) -> th.Tensor:
    """The critic's features; with a shared extractor they take no gradient from the critic (as in SB3)."""
    with th.set_grad_enabled(th.is_grad_enabled() and not critic.share_features_extractor):
        return features(critic, obs)


def target_nets(actor_target: Actor, critic_target: ContinuousCritic) -> tuple[Any, Any]:
    """(π̂, Q̂) on a prepared s', for `losses.td_target`. When the two share one extractor (SB3's
    `share_features_extractor`), the features of s' are computed once for both instead of twice."""
    if critic_target.features_extractor is not actor_target.features_extractor:
        return (lambda obs: act(actor_target, obs),
                lambda obs, actions: q_values(critic_target, features(critic_target, obs), actions))
    memo: dict[str, Any] = {}

    def feats(obs: Observations) -> th.Tensor:
        if memo.get("obs") is not obs:
            memo["obs"], memo["features"] = obs, features(actor_target, obs)
        return memo["features"]

    return (lambda obs: act(actor_target, obs, feats(obs)),
            lambda obs, actions: q_values(critic_target, feats(obs), actions))


def twin_q(critic: ContinuousCritic, obs: Observations, actions: th.Tensor, extra_rows: th.Tensor,
           extra_actions: th.Tensor, feats: th.Tensor | None = None) -> tuple[list[th.Tensor], list[th.Tensor]]:
    """Each critic's Q(s, a) on a prepared batch and Q(s[rows], a') on some rows, with one feature pass.

    The proxy-value term needs Q(s, a_n) only where the human intervened; reusing the features of
    those rows makes it cost two small MLP passes instead of a second CNN pass. `feats`: the features
    already computed (a shared extractor's, detached), else the critic computes its own.
    """
    feats = critic_features(critic, obs) if feats is None else feats
    n = feats.shape[0]
    outputs = q_values(critic, th.cat([feats, feats[extra_rows]], dim=0), th.cat([actions, extra_actions], dim=0))
    return [q[:n] for q in outputs], [q[n:] for q in outputs]
