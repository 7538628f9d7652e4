"""Frames, stacked observations and their Gymnasium spaces (docs/contracts.md).

Light on purpose (numpy; gymnasium only when a space is asked for): the actor builds its observations with this
module on the robot, and the fake robot's Gymnasium envs with the very same code, so what the learner sees is
identical.

A *frame* is one tick's sensor data, a `dict[str, np.ndarray]`:
- nav: `rgb` uint8[84,84,3] (RGB order) and `depth` float32[84,84] in metres, clipped to [0, DEPTH_MAX_M];
- follow: `box` float32[5] = (cx, cy, w, h, valid), normalised by the image size, all zero when not valid.
An *observation* stacks the last `N_FRAMES` frames, oldest first: nav uint8[84,84,20] (R, G, B, depth·255/DEPTH_MAX_M
per frame), follow float32[25].
"""

from __future__ import annotations

from collections import deque
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from gymnasium import spaces

TASKS = ("nav", "follow")
N_FRAMES = 5
IMAGE_SIZE = 84
DEPTH_MAX_M = 10.0
BOX_DIM = 5
NAV_CHANNELS = 4


def _check_task(task: str) -> str:
    if task not in TASKS:
        raise ValueError(f"task {task!r}: must be one of {TASKS}")
    return task


def frame_shape(task: str) -> tuple[int, ...]:
    """Shape of one frame's slice of the observation."""
    return (IMAGE_SIZE, IMAGE_SIZE, NAV_CHANNELS) if _check_task(task) == "nav" else (BOX_DIM,)


def observation_shape(task: str) -> tuple[int, ...]:
    if _check_task(task) == "nav":
        return (IMAGE_SIZE, IMAGE_SIZE, NAV_CHANNELS * N_FRAMES)
    return (BOX_DIM * N_FRAMES,)


def observation_space(task: str) -> spaces.Box:
    """The Gymnasium space of a stacked observation."""
    from gymnasium import spaces

    if _check_task(task) == "nav":
        return spaces.Box(0, 255, observation_shape(task), dtype=np.uint8)
    return spaces.Box(0.0, 1.0, observation_shape(task), dtype=np.float32)


def action_space() -> spaces.Box:
    """Normalised (throttle, steer) in [-1, 1]²."""
    from gymnasium import spaces

    return spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)


def depth_to_uint8(depth: np.ndarray) -> np.ndarray:
    """Depth in metres → 0..255 (DEPTH_MAX_M and beyond → 255)."""
    scaled = np.clip(depth, 0.0, DEPTH_MAX_M) * (255.0 / DEPTH_MAX_M)
    return (scaled + 0.5).astype(np.uint8)


def encode_frame(task: str, frame: dict[str, np.ndarray]) -> np.ndarray:
    """One frame as its slice of the observation: uint8[84,84,4] (nav) or float32[5] (follow)."""
    if _check_task(task) == "nav":
        rgb, depth = np.asarray(frame["rgb"]), np.asarray(frame["depth"])
        if rgb.shape != (IMAGE_SIZE, IMAGE_SIZE, 3) or depth.shape != (IMAGE_SIZE, IMAGE_SIZE):
            raise ValueError(f"nav frame: rgb {rgb.shape} / depth {depth.shape}, expected (84, 84, 3) / (84, 84)")
        out = np.empty((IMAGE_SIZE, IMAGE_SIZE, NAV_CHANNELS), np.uint8)
        out[..., :3] = rgb
        out[..., 3] = depth_to_uint8(depth)
        return out
    box = np.asarray(frame["box"], dtype=np.float32)
    if box.shape != (BOX_DIM,):
        raise ValueError(f"follow frame: box shape {box.shape}, expected (5,)")
    if box[4] < 0.5:  # an invalid detection carries no numbers (contract: all zero)
        return np.zeros(BOX_DIM, np.float32)
    return np.clip(box, 0.0, 1.0)


class FrameStack:
    """The last N_FRAMES encoded frames, oldest first, as one observation array (a fresh array per call)."""

    def __init__(self, task: str) -> None:
        self.task = _check_task(task)
        self._frames: deque[np.ndarray] = deque(maxlen=N_FRAMES)

    def reset(self, frame: dict[str, np.ndarray]) -> np.ndarray:
        """Starts an episode: every slot holds the first frame."""
        encoded = encode_frame(self.task, frame)
        self._frames.clear()
        self._frames.extend(encoded for _ in range(N_FRAMES))
        return self.observation()

    def push(self, frame: dict[str, np.ndarray]) -> np.ndarray:
        """Shifts one frame in (the oldest drops out)."""
        if not self._frames:
            return self.reset(frame)
        self._frames.append(encode_frame(self.task, frame))
        return self.observation()

    def observation(self) -> np.ndarray:
        if not self._frames:
            raise RuntimeError("FrameStack: reset() before observation()")
        return np.concatenate(list(self._frames), axis=-1)
