"""`pvp4real bench tracker [--json FILE]`: frames per second of detector + tracker on 640x360 frames.

The frames are real photographs shipped by scikit-image (the astronaut, walking across a grey 640x360 view)
when it is installed (the `dev` extra), else a synthetic frame with a bright upright figure; the table
says which. Target (issue 7): >= 5 Hz on the robot's CPU.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np

from pvp4real.actor.perception import DETECTORS, PersonTracker, make_detector

WIDTH, HEIGHT = 640, 360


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


def cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="pvp4real bench tracker", description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--json", type=Path, default=None, help="write the figures here")
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--detector", action="append", default=None, help=f"one of {sorted(DETECTORS)} (repeatable)")
    args = parser.parse_args(argv)
    rows = [measure(name, args.frames) for name in (args.detector or ["hog", "hog+face"])]
    print(f"{'detector':<10} {'frames':>6} {'fps':>7} {'ms/frame':>9} {'valid':>6}  frames of")
    for r in rows:
        print(f"{r['detector']:<10} {r['frames']:>6} {r['fps']:>7.1f} {r['ms_per_frame']:>9.1f} "
              f"{r['valid_fraction']:>6.2f}  {r['size']} {r['source']}")
    if args.json:
        args.json.write_text(json.dumps({"benchmark": "tracker", "target_fps": 5.0, "results": rows}, indent=2))
    return 0
