"""Person detectors: a frame (RGB uint8) in, person boxes in pixels out. Pluggable by name.

What ships with OpenCV 4 and needs no download: the Dalal-Triggs HOG people detector (whole bodies,
front or back: the person walking ahead of the robot at 2-8 m) and the Haar frontal-face cascade (a person
facing the robot, too close for a whole body), whose face box is grown to the body it belongs to.
OpenCV 5 moved both out of its main wheel, hence `opencv-python-headless<5` in the dependencies.

A stronger detector (a DNN) plugs in with `@register_detector("name")` on a `PersonDetector` subclass.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np


class DetectorUnavailableError(RuntimeError):
    """The detector cannot run with this OpenCV build (the message says what to install)."""


@dataclass(frozen=True)
class Detection:
    """A person box in pixels (x, y = top-left) with a confidence score (larger is surer)."""

    x: float
    y: float
    w: float
    h: float
    score: float

    def clipped(self, width: int, height: int) -> Detection:
        x0, y0 = max(0.0, self.x), max(0.0, self.y)
        x1, y1 = min(float(width), self.x + self.w), min(float(height), self.y + self.h)
        return Detection(x0, y0, max(0.0, x1 - x0), max(0.0, y1 - y0), self.score)


class PersonDetector(ABC):
    """Finds people in one RGB frame; called from the actor's thread at the control rate."""

    @abstractmethod
    def detect(self, rgb: np.ndarray) -> list[Detection]:
        """Person boxes in pixel coordinates of `rgb` (uint8 HxWx3, RGB order), best first."""


DETECTORS: dict[str, Callable[[], PersonDetector]] = {}


def register_detector(name: str) -> Callable[[Callable[[], PersonDetector]], Callable[[], PersonDetector]]:
    def add(factory: Callable[[], PersonDetector]) -> Callable[[], PersonDetector]:
        DETECTORS[name] = factory
        return factory

    return add


def make_detector(name: str) -> PersonDetector:
    """The detector registered as `name`; DetectorUnavailableError if unknown or unsupported here."""
    if name not in DETECTORS:
        raise DetectorUnavailableError(f"person detector {name!r}: unknown (known: {', '.join(sorted(DETECTORS))})")
    return DETECTORS[name]()


def _need(attr: str) -> None:
    if not hasattr(cv2, attr):
        raise DetectorUnavailableError(
            f"OpenCV {cv2.__version__} has no cv2.{attr} (OpenCV 5 moved it out of the main wheel): "
            "pip install 'opencv-python-headless>=4.8,<5'"
        )


@register_detector("hog")
class HogDetector(PersonDetector):
    """OpenCV's HOG + linear SVM people detector (64x128 window), over an image pyramid."""

    def __init__(self, scale: float = 1.08, hit_threshold: float = 0.3, min_height_px: int = 128) -> None:
        _need("HOGDescriptor")
        self._hog = cv2.HOGDescriptor()
        self._hog.setSVMDetector(cv2.HOGDescriptor_getDefaultPeopleDetector())
        self._scale = scale
        self._hit = hit_threshold
        self._min_h = min_height_px

    def detect(self, rgb: np.ndarray) -> list[Detection]:
        boxes, weights = self._hog.detectMultiScale(
            np.ascontiguousarray(rgb), hitThreshold=self._hit, winStride=(8, 8), scale=self._scale
        )
        found = [Detection(*map(float, b), float(s)) for b, s in zip(boxes, np.ravel(weights), strict=True)]
        return sorted((d for d in found if d.h >= self._min_h), key=lambda d: -d.score)


def _cascade_file(name: str) -> str:
    _need("CascadeClassifier")
    folder = getattr(getattr(cv2, "data", None), "haarcascades", "")
    path = Path(folder) / name
    if not folder or not path.is_file():
        raise DetectorUnavailableError(
            f"OpenCV {cv2.__version__} ships no {name}: pip install 'opencv-python-headless>=4.8,<5'"
        )
    return str(path)


@register_detector("face")
class FaceBodyDetector(PersonDetector):
    """Haar frontal faces, each grown to an upper-body box (a head is about 1/7 of a body's height)."""

    WIDTH_PER_FACE = 3.0  # shoulders
    HEIGHT_PER_FACE = 7.0  # head to feet; the box is clipped to the frame by the caller

    def __init__(self, downscale: float = 0.5, neighbours: int = 5) -> None:
        self._cascade = cv2.CascadeClassifier(_cascade_file("haarcascade_frontalface_default.xml"))
        self._downscale = downscale  # faces of a person close enough to matter are large: search a smaller image
        self._neighbours = neighbours

    def detect(self, rgb: np.ndarray) -> list[Detection]:
        small = cv2.resize(rgb, None, fx=self._downscale, fy=self._downscale, interpolation=cv2.INTER_AREA)
        grey = cv2.equalizeHist(cv2.cvtColor(small, cv2.COLOR_RGB2GRAY))
        faces, _, weights = self._cascade.detectMultiScale3(grey, 1.1, self._neighbours, outputRejectLevels=True)
        found = [self._body(f / self._downscale, float(s)) for f, s in zip(faces, np.ravel(weights), strict=True)]
        return sorted(found, key=lambda d: -d.score)

    def _body(self, face: np.ndarray, score: float) -> Detection:
        x, y, w, h = map(float, face)
        bw, bh = self.WIDTH_PER_FACE * w, self.HEIGHT_PER_FACE * h
        return Detection(x + w / 2 - bw / 2, y - 0.15 * h, bw, bh, score)


@register_detector("hog+face")
class CombinedDetector(PersonDetector):
    """Whole bodies first; faces only where no body was found (a close person facing the robot)."""

    def __init__(self) -> None:
        self._body = HogDetector()
        self._face = FaceBodyDetector()

    def detect(self, rgb: np.ndarray) -> list[Detection]:
        bodies = self._body.detect(rgb)
        return bodies if bodies else self._face.detect(rgb)
