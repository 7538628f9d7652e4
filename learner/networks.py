"""Networks of PVP4Real as stable-baselines3 parts (design §5, paper §III "Implementation Details").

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
from stable_baselines3.common.preprocessing import is_image_space, is_image_space_channels_first
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor

from pvp4real.common import policy_net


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
        return self.linear(self.cnn(observations))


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


def twin_q(critic: ContinuousCritic, obs: th.Tensor, actions: th.Tensor, extra_rows: th.Tensor,
           extra_actions: th.Tensor) -> tuple[list[th.Tensor], list[th.Tensor]]:
    """Each critic's Q(s, a) on the batch and Q(s[rows], a') on some rows, with one feature pass.

    The proxy-value term needs Q(s, a_n) only where the human intervened; reusing the features of
    those rows makes it cost two small MLP passes instead of a second CNN pass.
    """
    with th.set_grad_enabled(th.is_grad_enabled() and not critic.share_features_extractor):
        features = critic.extract_features(obs, critic.features_extractor)
    n = features.shape[0]
    inputs = th.cat([th.cat([features, actions], dim=1),
                     th.cat([features[extra_rows], extra_actions], dim=1)], dim=0)
    outputs = [q_net(inputs) for q_net in critic.q_networks]
    return [q[:n] for q in outputs], [q[n:] for q in outputs]
