"""Random-shift augmentation of image batches (DrQ: Kostrikov, Yarats and Fergus 2020), for pixel efficiency.

Each image of a batch is padded by `PAD` pixels by replicating its edges and cropped back to its size at an
offset drawn per sample, the same offset for every channel (all five frames of an RGB-D stack shift together).
Padding then cropping is one gather with clamped indices: row r of the crop at offset dy is row
clamp(r + dy - PAD, 0, H - 1) of the image. Options and measurements: docs/benchmarks.md.
"""

from __future__ import annotations

import gymnasium as gym
import torch as th
from stable_baselines3.common.preprocessing import is_image_space

PAD = 4  # DrQ's pad for 84x84 images

Observations = th.Tensor | dict[str, th.Tensor]


def shift(images: th.Tensor, dy: th.Tensor, dx: th.Tensor, pad: int = PAD) -> th.Tensor:
    """Images [N, C, H, W] padded by `pad` (edge replication) and cropped to H x W at offsets (dy[i], dx[i]) in
    [0, 2 pad] of the padded image (pad, pad: unshifted). The result is channels-last in memory, as the CNN
    takes it (`networks.prepare`)."""
    n, _, h, w = images.shape
    dy, dx = dy.to(images.device, th.long), dx.to(images.device, th.long)
    rows = (th.arange(h, device=images.device) + (dy - pad)[:, None]).clamp_(0, h - 1)
    cols = (th.arange(w, device=images.device) + (dx - pad)[:, None]).clamp_(0, w - 1)
    batch = th.arange(n, device=images.device)[:, None, None]
    hwc = images.permute(0, 2, 3, 1)  # a view: contiguous when the batch is channels-last
    return hwc[batch, rows[:, :, None], cols[:, None, :]].permute(0, 3, 1, 2)


def random_shift(images: th.Tensor, pad: int = PAD, generator: th.Generator | None = None) -> th.Tensor:
    """`shift` by offsets drawn uniformly from [0, 2 pad], independently per sample and axis (torch's global
    generator unless one is given, so a seeded model shifts reproducibly)."""
    device = generator.device if generator is not None else images.device
    offsets = th.randint(0, 2 * pad + 1, (2, images.shape[0]), generator=generator, device=device)
    return shift(images, offsets[0], offsets[1], pad)


def augment(obs: Observations, space: gym.Space, pad: int = PAD, generator: th.Generator | None = None) -> Observations:
    """A batch with every image shifted (`random_shift`), of a space's image parts; anything else unchanged."""
    if isinstance(space, gym.spaces.Dict):
        return {k: augment(v, space[k], pad, generator) for k, v in obs.items()}
    if is_image_space(space, check_channels=False) and obs.dim() == 4:
        return random_shift(obs, pad, generator)
    return obs
