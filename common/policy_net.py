"""The policy network in plain torch, shared by the actor (robot, no SB3) and the learner.

A *spec* is a JSON-able dict that fixes the architecture; `build_policy(spec)` makes the module, and
the learner's `PVP4Real.export_policy()` gives `(spec, {name: float32 array})` whose names are this
module's `state_dict()` keys. The layer layout mirrors stable-baselines3's TD3 actor exactly
(`features_extractor.*` then `mu.*`), so the same arrays load into either and give the same outputs.

Input: an observation batch as the actor builds it (docs/contracts.md): `uint8[B, 84, 84, 20]`
channel-last for the RGB-D task, `float32[B, 25]` for the box task. Output: actions in [-1, 1].
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from pvp4real.common.netspec import (  # noqa: F401 - re-exported: the spec's checks live in plain Python
    DEFAULT_LIMITS,
    KINDS,
    SPEC_VERSION,
    SpecLimits,
    check_spec,
    mac_count,
    param_count,
    tensor_count,
)

# The paper's CNN: channels 16-32-64-128. Kernels and strides follow the Nature-DQN
# pattern; one forward+backward at N = 1024 then costs about 1.7 s on the 2-core CPU (docs/benchmarks.md).
CNN_CHANNELS = (16, 32, 64, 128)
CNN_KERNELS = (8, 4, 3, 3)
CNN_STRIDES = (4, 2, 1, 1)
FEATURES_DIM = 256
HIDDEN = (256, 256)


def mlp_spec(obs_dim: int, act_dim: int = 2, hidden: Sequence[int] = HIDDEN) -> dict[str, Any]:
    """Spec of the box-task policy: flatten, then the MLP head."""
    return {"version": SPEC_VERSION, "kind": "mlp", "obs_shape": [int(obs_dim)], "obs_dtype": "float32",
            "act_dim": int(act_dim), "hidden": [int(h) for h in hidden], "activation": "relu", "squash": "tanh"}


def cnn_spec(obs_shape: Sequence[int] = (84, 84, 20), act_dim: int = 2, hidden: Sequence[int] = HIDDEN,
             channels: Sequence[int] = CNN_CHANNELS, kernels: Sequence[int] = CNN_KERNELS,
             strides: Sequence[int] = CNN_STRIDES, features_dim: int = FEATURES_DIM) -> dict[str, Any]:
    """Spec of the RGB-D policy: channel-last uint8 in, scaled by 1/255, CNN to `features_dim`, MLP head."""
    return {"version": SPEC_VERSION, "kind": "cnn", "obs_shape": [int(s) for s in obs_shape], "obs_dtype": "uint8",
            "layout": "hwc", "scale": 1.0 / 255.0, "act_dim": int(act_dim), "hidden": [int(h) for h in hidden],
            "activation": "relu", "squash": "tanh",
            "cnn": {"channels": [int(c) for c in channels], "kernels": [int(k) for k in kernels],
                    "strides": [int(s) for s in strides], "features_dim": int(features_dim)}}


def spec_hash(spec: Mapping[str, Any]) -> str:
    """A stable hash of the architecture (key order and whitespace do not matter)."""
    text = json.dumps(spec, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def cnn_layers(in_channels: int, height: int, width: int, channels: Sequence[int], kernels: Sequence[int],
               strides: Sequence[int], features_dim: int) -> tuple[nn.Sequential, nn.Sequential]:
    """The CNN trunk `(cnn, linear)` on channel-first input; the learner's SB3 extractor uses these too."""
    if not len(channels) == len(kernels) == len(strides) or not channels:
        raise ValueError("cnn: channels, kernels and strides must be non-empty and of one length")
    layers: list[nn.Module] = []
    c, h, w = in_channels, height, width
    for out, k, s in zip(channels, kernels, strides, strict=True):
        layers += [nn.Conv2d(c, out, kernel_size=k, stride=s), nn.ReLU()]
        c, h, w = out, (h - k) // s + 1, (w - k) // s + 1
        if h < 1 or w < 1:
            raise ValueError(f"cnn: a {height}x{width} input is too small for these kernels and strides")
    layers.append(nn.Flatten())
    return nn.Sequential(*layers), nn.Sequential(nn.Linear(c * h * w, features_dim), nn.ReLU())


def mlp_head(in_dim: int, act_dim: int, hidden: Sequence[int]) -> nn.Sequential:
    """Linear-ReLU layers then Linear-Tanh: the layout of SB3's TD3 `actor.mu`."""
    layers: list[nn.Module] = []
    for h in hidden:
        layers += [nn.Linear(in_dim, h), nn.ReLU()]
        in_dim = h
    return nn.Sequential(*layers, nn.Linear(in_dim, act_dim), nn.Tanh())


class CnnFeatures(nn.Module):
    """The CNN trunk under the attribute names of the learner's extractor (`cnn`, `linear`)."""

    def __init__(self, cnn: nn.Sequential, linear: nn.Sequential) -> None:
        super().__init__()
        self.cnn, self.linear = cnn, linear

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.linear(self.cnn(x))


class PolicyNet(nn.Module):
    """obs batch -> actions in [-1, 1]; preprocessing as SB3 does it (float, HWC -> CHW and /255 for images)."""

    def __init__(self, spec: Mapping[str, Any]) -> None:
        super().__init__()
        self.spec = validate_spec(spec)
        self.is_image = self.spec["kind"] == "cnn"
        if self.is_image:
            h, w, c = self.spec["obs_shape"]
            cnn = self.spec["cnn"]
            self.features_extractor: nn.Module = CnnFeatures(*cnn_layers(
                c, h, w, cnn["channels"], cnn["kernels"], cnn["strides"], cnn["features_dim"]))
            in_dim = cnn["features_dim"]
        else:
            self.features_extractor = nn.Flatten()
            in_dim = math.prod(self.spec["obs_shape"])
        self.mu = mlp_head(in_dim, self.spec["act_dim"], self.spec["hidden"])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs.float()
        if self.is_image:
            # Same arithmetic as SB3's preprocess_obs on the transposed image: x / 255.0.
            x = x.permute(0, 3, 1, 2) / 255.0
        return self.mu(self.features_extractor(x))


def validate_spec(spec: Mapping[str, Any], limits: SpecLimits = DEFAULT_LIMITS) -> dict[str, Any]:
    """Checks a spec's fields and bounds its size (it may come from the network); returns a plain-dict copy."""
    return check_spec(spec, limits)


def build_policy(spec: Mapping[str, Any]) -> PolicyNet:
    """The policy module for `spec`, in eval mode, with random initial weights; ValueError if it cannot be built
    (invalid or over DEFAULT_LIMITS, or torch fails: out of memory), never another exception."""
    try:  # PolicyNet checks and sizes the spec (validate_spec) before torch allocates anything
        return PolicyNet(spec).eval()
    except (RuntimeError, MemoryError, TypeError, OverflowError) as exc:
        raise ValueError(f"policy spec: torch could not build it ({type(exc).__name__}: {exc})") from None


def load_params(module: nn.Module, params: Mapping[str, np.ndarray]) -> None:
    """Loads named float32 arrays; raises ValueError naming the first missing, extra or bad array."""
    expected = module.state_dict()
    extra = sorted(set(params) - set(expected))
    if extra:
        raise ValueError(f"params: unexpected array {extra[0]!r}")
    tensors: dict[str, torch.Tensor] = {}
    for name, ref in expected.items():
        if name not in params:
            raise ValueError(f"params: missing array {name!r}")
        value = params[name]
        if not isinstance(value, np.ndarray) or value.dtype != np.float32:
            raise ValueError(f"params: {name!r} must be a float32 ndarray, got {getattr(value, 'dtype', type(value))}")
        if tuple(value.shape) != tuple(ref.shape):
            raise ValueError(f"params: {name!r} has shape {tuple(value.shape)}, expected {tuple(ref.shape)}")
        if not np.isfinite(value).all():
            raise ValueError(f"params: {name!r} holds NaN or inf")
        tensors[name] = torch.from_numpy(np.array(value, copy=True))
    try:
        module.load_state_dict(tensors)
    except RuntimeError as exc:  # all was checked above; a torch error still means "refused", not a crash
        raise ValueError(f"params: torch refused them ({exc})") from None
