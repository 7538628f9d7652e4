"""Perception on the robot: person detection and tracking for the following task.

`PersonTracker(make_detector("hog")).update(rgb)` turns each RGB frame into the box observation
(cx, cy, w, h, valid) of docs/contracts.md; detectors are pluggable (`register_detector`).
"""

from pvp4real.actor.perception.detectors import (
    DETECTORS,
    Detection,
    DetectorUnavailableError,
    PersonDetector,
    make_detector,
    register_detector,
)
from pvp4real.actor.perception.tracker import PersonTracker

__all__ = [
    "DETECTORS",
    "Detection",
    "DetectorUnavailableError",
    "PersonDetector",
    "PersonTracker",
    "make_detector",
    "register_detector",
]
