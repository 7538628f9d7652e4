"""A policy spec's validity and size, in plain Python (no torch): checked before anything is built.

`check_spec(spec, limits)` validates the fields of a spec (it may come from the network) and bounds the
network it describes — layer count, widths, kernels, observation shape, parameter count and
multiply-adds per inference — so a hostile spec is refused before torch allocates a byte. The wire
decoder uses it to bound a Weights message by the parameters its spec implies (`param_count`); the
torch module builder (`common.policy_net`) uses it before building. Errors are ValueError("policy spec: ...").
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping
from typing import Any

SPEC_VERSION = 1
KINDS = ("mlp", "cnn")


@dataclasses.dataclass(frozen=True)
class SpecLimits:
    """Bounds of a policy network received from the network (the defaults hold the paper's nets with room)."""

    max_layers: int = 8  # hidden layers of the head; conv layers of the trunk
    max_width: int = 4096  # units of a hidden layer, of the CNN's features, channels of a conv layer
    max_kernel: int = 16  # conv kernel side
    max_stride: int = 8
    max_obs_dims: int = 3  # observation rank
    max_obs_side: int = 1024  # each observation dimension
    max_obs_elements: int = 1 << 20  # 84x84x20 is 141,120
    max_act_dim: int = 16
    max_params: int = 1 << 23  # 8.4 M float32 = 32 MiB; the RGB-D policy has 1.07 M, the box policy 73 k
    max_macs: int = 1 << 27  # multiply-adds of one inference: 134 M; the RGB-D policy needs 12 M


DEFAULT_LIMITS = SpecLimits()


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(f"policy spec: {message}")


def _ints(values: Any, low: int, high: int, allow_empty: bool = False) -> bool:
    return (isinstance(values, list) and (allow_empty or len(values) > 0)
            and all(isinstance(v, int) and not isinstance(v, bool) and low <= v <= high for v in values))


def check_spec(spec: Mapping[str, Any], limits: SpecLimits = DEFAULT_LIMITS) -> dict[str, Any]:
    """A plain-dict copy of `spec` if it is a valid architecture within `limits`; ValueError saying why not."""
    _require(isinstance(spec, Mapping), "must be a mapping")
    try:
        spec = json.loads(json.dumps(spec))  # a deep, JSON-only copy: nothing but plain data survives
    except (TypeError, ValueError, RecursionError) as exc:
        raise ValueError(f"policy spec: not plain JSON data ({exc})") from None
    _require(spec.get("version") == SPEC_VERSION, f"version must be {SPEC_VERSION}, got {spec.get('version')!r}")
    _require(spec.get("kind") in KINDS, f"kind must be one of {KINDS}, got {spec.get('kind')!r}")
    lim = limits
    hidden = spec.get("hidden")
    _require(_ints(hidden, 1, lim.max_width, allow_empty=True) and len(hidden) <= lim.max_layers,
             f"hidden must be at most {lim.max_layers} ints in [1, {lim.max_width}]")
    _require(_ints([spec.get("act_dim")], 1, lim.max_act_dim), f"act_dim must be an int in [1, {lim.max_act_dim}]")
    shape = spec.get("obs_shape")
    _require(_ints(shape, 1, lim.max_obs_side) and len(shape) <= lim.max_obs_dims
             and math.prod(shape) <= lim.max_obs_elements,
             f"obs_shape must be 1 to {lim.max_obs_dims} ints in [1, {lim.max_obs_side}], "
             f"at most {lim.max_obs_elements} elements")
    if spec["kind"] == "cnn":
        _check_cnn(spec, lim)
    params, macs = param_count(spec), mac_count(spec)
    _require(params <= lim.max_params, f"{params} parameters exceed {lim.max_params}")
    _require(macs <= lim.max_macs, f"{macs} multiply-adds per inference exceed {lim.max_macs}")
    return spec


def _check_cnn(spec: dict[str, Any], lim: SpecLimits) -> None:
    _require(len(spec["obs_shape"]) == 3, "obs_shape of a cnn must be [H, W, C]")
    cnn = spec.get("cnn")
    _require(isinstance(cnn, dict), "cnn section missing")
    for key, high in (("channels", lim.max_width), ("kernels", lim.max_kernel), ("strides", lim.max_stride)):
        _require(_ints(cnn.get(key), 1, high) and len(cnn[key]) <= lim.max_layers,
                 f"cnn.{key} must be 1 to {lim.max_layers} ints in [1, {high}]")
    _require(len(cnn["channels"]) == len(cnn["kernels"]) == len(cnn["strides"]),
             "cnn: channels, kernels and strides must be of one length")
    _require(_ints([cnn.get("features_dim")], 1, lim.max_width),
             f"cnn.features_dim must be an int in [1, {lim.max_width}]")
    h, w, _ = spec["obs_shape"]
    for k, s in zip(cnn["kernels"], cnn["strides"], strict=True):
        h, w = (h - k) // s + 1, (w - k) // s + 1
        _require(h >= 1 and w >= 1, f"a {spec['obs_shape'][0]}x{spec['obs_shape'][1]} input is too small for "
                                    "these kernels and strides")


def _layers(spec: Mapping[str, Any]) -> list[tuple[int, int]]:
    """(parameters, multiply-adds) of each layer of a spec whose fields are valid."""
    layers = []
    if spec["kind"] == "cnn":
        h, w, c = spec["obs_shape"]
        cnn = spec["cnn"]
        for out, k, s in zip(cnn["channels"], cnn["kernels"], cnn["strides"], strict=True):
            h, w = (h - k) // s + 1, (w - k) // s + 1
            layers.append((c * out * k * k + out, h * w * out * c * k * k))
            c = out
        features = cnn["features_dim"]
        layers.append((c * h * w * features + features, c * h * w * features))
        width = features
    else:
        width = math.prod(spec["obs_shape"])
    for out in [*spec["hidden"], spec["act_dim"]]:
        layers.append((width * out + out, width * out))
        width = out
    return layers


def param_count(spec: Mapping[str, Any]) -> int:
    """The float32 parameters of the network `spec` describes (its fields must be valid: see check_spec)."""
    return sum(p for p, _ in _layers(spec))


def mac_count(spec: Mapping[str, Any]) -> int:
    """Multiply-adds of one inference on one observation."""
    return sum(m for _, m in _layers(spec))


def tensor_count(spec: Mapping[str, Any]) -> int:
    """The named arrays (weight and bias of each layer) of the network `spec` describes."""
    return 2 * len(_layers(spec))
