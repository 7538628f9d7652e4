"""The actor's observation pipeline: driver frame → normalised frame → 5-frame stack (docs/contracts.md).

Real cameras give frames of any size; they are resized to 84×84 here (depth by nearest neighbour, so no
mixed-edge depths appear) and clipped, then stacked by the very `FrameStack` the fake robot's envs use.
The Step carries only the newest normalised frame; the learner rebuilds the stack.
"""

from __future__ import annotations

import cv2
import numpy as np

from pvp4real.common.obs import DEPTH_MAX_M, IMAGE_SIZE, FrameStack

Frame = dict[str, np.ndarray]


def normalise_frame(task: str, frame: Frame) -> Frame:
    """The frame as the contract wants it: nav rgb uint8[84,84,3] + depth float32[84,84] m; follow box float32[5]."""
    if task == "nav":
        rgb = np.asarray(frame["rgb"], dtype=np.uint8)
        depth = np.asarray(frame["depth"], dtype=np.float32)
        size = (IMAGE_SIZE, IMAGE_SIZE)
        if rgb.shape[:2] != size:
            rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
        if depth.shape != size:
            depth = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST)
        depth = np.clip(np.nan_to_num(depth, nan=DEPTH_MAX_M, posinf=DEPTH_MAX_M, neginf=0.0), 0.0, DEPTH_MAX_M)
        return {"rgb": np.ascontiguousarray(rgb), "depth": depth.astype(np.float32)}
    box = np.nan_to_num(np.asarray(frame["box"], dtype=np.float32).reshape(5), nan=0.0, posinf=0.0, neginf=0.0)
    if box[4] < 0.5:
        box = np.zeros(5, np.float32)
    return {"box": np.clip(box, 0.0, 1.0).astype(np.float32)}


class ObservationPipeline:
    """Frames in, stacked observations out; `start` at an episode's first frame, `push` after."""

    def __init__(self, task: str) -> None:
        self.task = task
        self._stack = FrameStack(task)

    def start(self, raw: Frame) -> tuple[Frame, np.ndarray]:
        frame = normalise_frame(self.task, raw)
        return frame, self._stack.reset(frame)

    def push(self, raw: Frame) -> tuple[Frame, np.ndarray]:
        frame = normalise_frame(self.task, raw)
        return frame, self._stack.push(frame)
