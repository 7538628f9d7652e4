"""Person detection and tracking: real photographs shipped by scikit-image and matplotlib, and a synthetic
sequence with a dropout. The photos are pasted into a grey 640x360 frame (the size the robot detects on)."""

from __future__ import annotations

import cv2
import matplotlib.cbook
import numpy as np
import pytest

from pvp4real.actor.perception import (
    Detection,
    DetectorUnavailableError,
    PersonDetector,
    PersonTracker,
    make_detector,
)
from pvp4real.bench.tracker import cli as bench_cli

W, H = 640, 360


@pytest.fixture(scope="module")
def data():
    """scikit-image's bundled photographs (the dev extra); only the photo tests skip without it."""
    return pytest.importorskip("skimage.data", reason="scikit-image (dev extra) ships the photographs")


def grace_hopper() -> np.ndarray:
    path = matplotlib.cbook.get_sample_data("grace_hopper.jpg", asfileobj=False)
    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)


def paste(photo: np.ndarray, scale: float, x: int, y: int = 0) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    """The photo resized by `scale` at (x, y) in a grey 640x360 frame, and where it landed (x0, y0, x1, y1)."""
    im = cv2.resize(photo, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    frame = np.full((H, W, 3), 128, np.uint8)
    h, w = min(im.shape[0], H - y), min(im.shape[1], W - x)
    frame[y:y + h, x:x + w] = im[:h, :w]
    return frame, (x, y, x + w, y + h)


# Where the person is in each photo, as fractions of the photo (looked up by eye on the images):
# astronaut: body x 0.05-0.72, y 0.02-1.0; Grace Hopper: body x 0.05-0.95, y 0.05-1.0.
PEOPLE = {"astronaut": (0.05, 0.02, 0.72, 1.0), "grace_hopper": (0.05, 0.05, 0.95, 1.0)}


def person_region(name: str, placed: tuple[int, int, int, int]) -> tuple[float, float, float, float]:
    fx0, fy0, fx1, fy1 = PEOPLE[name]
    x0, y0, x1, y1 = placed
    return x0 + fx0 * (x1 - x0), y0 + fy0 * (y1 - y0), x0 + fx1 * (x1 - x0), y0 + fy1 * (y1 - y0)


@pytest.fixture(scope="module")
def detector() -> PersonDetector:
    return make_detector("hog+face")


@pytest.mark.parametrize(("name", "scale"), [("astronaut", 0.6), ("grace_hopper", 0.6)])
def test_finds_the_person_in_real_photographs(detector: PersonDetector, data, name: str, scale: float) -> None:
    photo = data.astronaut() if name == "astronaut" else grace_hopper()
    frame, placed = paste(photo, scale, x=120)
    found = detector.detect(frame)
    assert found, f"no person found in {name}"
    best = found[0].clipped(W, H)
    cx, cy = best.x + best.w / 2, best.y + best.h / 2
    x0, y0, x1, y1 = person_region(name, placed)
    assert x0 <= cx <= x1 and y0 <= cy <= y1, f"{name}: box centre ({cx:.0f}, {cy:.0f}) outside the person"
    assert best.h > 0.4 * (y1 - y0)  # a box of the person's size, not of a detail


@pytest.mark.parametrize("name", ["coffee", "chelsea", "rocket"])
def test_no_person_in_photographs_without_people(detector: PersonDetector, data, name: str) -> None:
    frame, _ = paste(getattr(data, name)(), 0.6, x=100)
    assert detector.detect(frame) == []


@pytest.mark.slow
def test_tracks_a_real_person_moving_across_the_view_and_loses_them_when_gone(detector: PersonDetector, data) -> None:
    tracker = PersonTracker(detector, max_missed=3)
    photo, step = data.astronaut(), 24
    boxes, truth = [], []
    for i in range(12):  # the photo slides right 24 px a frame; the detector misses it in some frames
        frame, placed = paste(photo, 0.6, x=step * i)
        boxes.append(tracker.update(frame))
        x0, _, x1, _ = person_region("astronaut", placed)
        truth.append((x0 + x1) / 2 / W)
    boxes = np.array(boxes)
    assert boxes[0, 4] == 1.0 and boxes[:, 4].all(), f"valid flags {boxes[:, 4]}: the track must survive misses"
    assert np.abs(boxes[:, 0] - np.array(truth)).max() < 0.12  # follows the person's centre
    assert boxes[-1, 0] - boxes[0, 0] > 0.5 * 11 * step / W  # and moves with them
    empty = np.full((H, W, 3), 128, np.uint8)
    after = [tracker.update(empty) for _ in range(5)]
    assert [b[4] for b in after] == [1, 1, 1, 0, 0]  # kept through 3 missed frames, then reported lost
    assert not after[-1].any()  # invalid boxes are all zero (docs/contracts.md)


class ScriptedDetector(PersonDetector):
    """Replays a synthetic sequence: one box per frame, or none (a dropout)."""

    def __init__(self, frames: list[Detection | None]) -> None:
        self.frames = list(frames)

    def detect(self, rgb: np.ndarray) -> list[Detection]:
        box = self.frames.pop(0)
        return [] if box is None else [box]


def walking(i: int) -> Detection:
    """A person 200 px tall walking right at 10 px a frame, getting closer (2 px taller a frame)."""
    return Detection(100 + 10 * i, 100 - i, 80 + i, 200 + 2 * i, 1.0)


def test_synthetic_sequence_with_a_dropout_is_bridged_then_lost_then_reacquired() -> None:
    script: list[Detection | None] = [walking(i) for i in range(10)] + [None] * 3 + [walking(i) for i in range(13, 16)]
    script += [None] * 6 + [walking(30)]
    tracker = PersonTracker(ScriptedDetector(script), max_missed=4)
    frame = np.zeros((H, W, 3), np.uint8)
    out = np.array([tracker.update(frame) for _ in script])
    assert out[:16, 4].all()  # valid through the 3-frame dropout
    for i in range(10, 13):  # the prediction during the dropout keeps walking with the person
        true_cx = (walking(i).x + walking(i).w / 2) / W
        assert abs(out[i, 0] - true_cx) < 0.02, (i, out[i, 0], true_cx)
    assert out[16:20, 4].all() and not out[20:22].any()  # lost after 4 missed frames, all zero
    assert out[22, 4] == 1.0 and abs(out[22, 0] - (walking(30).x + walking(30).w / 2) / W) < 1e-3  # re-acquired


def test_unknown_detector_is_a_clear_error() -> None:
    with pytest.raises(DetectorUnavailableError, match="unknown"):
        make_detector("yolo-from-the-internet")


def test_bench_prints_fps_and_writes_json(tmp_path, capsys) -> None:
    out = tmp_path / "tracker.json"
    assert bench_cli(["--frames", "3", "--detector", "hog", "--json", str(out)]) == 0
    assert "fps" in capsys.readouterr().out
    import json

    result = json.loads(out.read_text())["rows"][0]
    assert result["detector"] == "hog" and result["fps"] > 0
