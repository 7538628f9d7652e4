"""What the fake robot sees, as one RGB picture a person can look at (Gymnasium's `render()`, `sim-render`)."""

from __future__ import annotations

import math

import numpy as np

from ..obs import DEPTH_MAX_M
from .base import BaseSim

SKETCH_W, SKETCH_H = 320, 180


def depth_colour(depth: np.ndarray) -> np.ndarray:
    """Depth in metres → an RGB image (near = bright yellow, far = dark blue, no return = black)."""
    import matplotlib

    rgba = matplotlib.colormaps["viridis_r"](np.clip(depth / DEPTH_MAX_M, 0, 1))
    rgb = (rgba[..., :3] * 255).astype(np.uint8)
    rgb[depth <= 0] = 0
    return rgb


def camera_view(sim: BaseSim) -> np.ndarray:
    """What the robot sees now, as one RGB image: nav RGB|depth side by side, follow a sketch with the box."""
    if sim.task == "nav":
        rgb, depth = sim.frame["rgb"], sim.frame["depth"]
        return np.kron(np.concatenate([rgb, depth_colour(depth)], axis=1), np.ones((3, 3, 1), np.uint8))
    return follow_sketch(sim)


def follow_sketch(sim) -> np.ndarray:
    """The follow camera's view drawn small: ground, sky, the person's silhouette, the detector's box in green."""
    cam = sim.profile.follow_camera
    s = SKETCH_W / cam.width
    img = np.empty((SKETCH_H, SKETCH_W, 3), np.uint8)
    horizon = int(np.clip((cam.cy + cam.fy * math.tan(math.radians(cam.pitch_deg))) * s, 0, SKETCH_H))
    img[:horizon] = (170, 200, 235)
    img[horizon:] = (120, 120, 110)
    if sim.true_box is not None:
        u0, v0, u1, v1 = (np.clip(sim.true_box * s, -1, [SKETCH_W, SKETCH_H, SKETCH_W, SKETCH_H])).astype(int)
        _fill(img, u0, int(v0 + 0.14 * (v1 - v0)), u1, v1, (60, 70, 140))  # body
        head = int(0.14 * (v1 - v0))
        _fill(img, int(u0 + 0.3 * (u1 - u0)), v0, int(u1 - 0.3 * (u1 - u0)), v0 + head, (220, 180, 150))
    box = sim.frame["box"]
    if box[4] > 0.5:
        cx, cy, w, h = box[0] * SKETCH_W, box[1] * SKETCH_H, box[2] * SKETCH_W, box[3] * SKETCH_H
        _outline(img, int(cx - w / 2), int(cy - h / 2), int(cx + w / 2), int(cy + h / 2), (0, 230, 0))
    return img


def _fill(img: np.ndarray, u0: int, v0: int, u1: int, v1: int, colour: tuple[int, int, int]) -> None:
    h, w = img.shape[:2]
    img[max(v0, 0):min(v1, h), max(u0, 0):min(u1, w)] = colour


def _outline(img: np.ndarray, u0: int, v0: int, u1: int, v1: int, colour: tuple[int, int, int]) -> None:
    for a, b, c, d in ((u0, v0, u1, v0 + 2), (u0, v1 - 2, u1, v1), (u0, v0, u0 + 2, v1), (u1 - 2, v0, u1, v1)):
        _fill(img, a, b, c, d, colour)


# ------------------------------------------------------------------------------------------------ episode
