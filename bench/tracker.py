"""`pvp4real bench tracker [--json FILE]`: frames per second of detector + tracker on 640x360 frames.

The frames are real photographs shipped by scikit-image (the astronaut, walking across a grey 640x360 view)
when it is installed (the `dev` extra), else a synthetic frame with a bright upright figure; the table
says which. Target: >= 5 Hz on the robot's CPU (docs/benchmarks.md).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from pvp4real.actor.perception import DETECTORS, PersonTracker, make_detector
from pvp4real.bench.common import Column, json_option, options, print_table, write_json
from pvp4real.common.config import ConfigError, option

WIDTH, HEIGHT = 640, 360
TARGET_FPS = 5.0


@dataclass
class TrackerBench:
    """pvp4real bench tracker: frames per second of detector + tracker on 640x360 frames."""

    frames: int = option(30, "frames tracked per detector")
    detector: list[str] = option(["hog", "hog+face"], f"detectors to time, of {sorted(DETECTORS)}")
    json: str = json_option()

    def validate(self) -> None:
        unknown = [name for name in self.detector if name not in DETECTORS]
        if unknown:
            raise ConfigError(f"detector: unknown {unknown[0]!r} (one of {', '.join(sorted(DETECTORS))})")


def _person_photo() -> tuple[np.ndarray, str]:
    try:
        from skimage import data
    except ImportError:
        figure = np.full((240, 100, 3), 40, np.uint8)
        cv2.ellipse(figure, (50, 30), (18, 24), 0, 0, 360, (220, 190, 170), -1)
        cv2.rectangle(figure, (20, 55), (80, 240), (200, 60, 40), -1)
        return figure, "synthetic figure"
    photo = data.astronaut()
    return cv2.resize(photo, None, fx=0.6, fy=0.6, interpolation=cv2.INTER_AREA), "skimage astronaut photo"


def frames(count: int) -> tuple[list[np.ndarray], str]:
    """`count` 640x360 RGB frames: the photo sliding 24 px a frame from left to right (as in the tests)."""
    photo, source = _person_photo()
    h, w = min(photo.shape[0], HEIGHT), photo.shape[1]
    out = []
    for i in range(count):
        frame = np.full((HEIGHT, WIDTH, 3), 128, np.uint8)
        x = (24 * i) % max(24, WIDTH - w)
        frame[:h, x:x + w] = photo[:h]
        out.append(frame)
    return out, source


def measure(detector: str, count: int) -> dict[str, float | str]:
    tracker = PersonTracker(make_detector(detector))
    images, source = frames(count)
    tracker.update(images[0])  # warm-up (OpenCV allocates its pyramid buffers)
    valid, start = 0, time.perf_counter()
    for image in images:
        valid += int(tracker.update(image)[4] > 0.5)
    elapsed = time.perf_counter() - start
    return {"detector": detector, "frames": count, "fps": count / elapsed, "ms_per_frame": 1e3 * elapsed / count,
            "valid_fraction": valid / count, "source": source, "size": f"{WIDTH}x{HEIGHT}"}


COLUMNS = (Column("detector", "detector"), Column("frames", "frames"), Column("fps", "fps", ".1f"),
           Column("ms/frame", "ms_per_frame", ".1f"), Column("valid", "valid_fraction", ".2f"),
           Column("size", "size"), Column("frames of", "source", align="<"))


def cli(argv: list[str]) -> int:
    cfg = options(TrackerBench, "tracker", argv)
    rows = [measure(name, cfg.frames) for name in cfg.detector]
    print_table(COLUMNS, rows)
    write_json(cfg.json, "tracker", cfg, rows, {"target_fps": TARGET_FPS})
    return 0
