"""One person tracked across frames: detections in, the box observation (cx, cy, w, h, valid) out.

A constant-velocity Kalman filter (OpenCV's) on the normalised box carries the track through short detector
dropouts (up to `max_missed` frames it reports the prediction as valid) and gives it up after that
(all zero, valid = 0, as docs/contracts.md requires). Each frame the detection nearest the prediction
within a gate updates the track; without a track the best detection starts one.
"""

from __future__ import annotations

import cv2
import numpy as np

from pvp4real.actor.perception.detectors import Detection, PersonDetector

BOX_DIM = 5


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two (cx, cy, w, h) boxes."""
    ax0, ay0, ax1, ay1 = a[0] - a[2] / 2, a[1] - a[3] / 2, a[0] + a[2] / 2, a[1] + a[3] / 2
    bx0, by0, bx1, by1 = b[0] - b[2] / 2, b[1] - b[3] / 2, b[0] + b[2] / 2, b[1] + b[3] / 2
    inter = max(0.0, min(ax1, bx1) - max(ax0, bx0)) * max(0.0, min(ay1, by1) - max(ay0, by0))
    union = a[2] * a[3] + b[2] * b[3] - inter
    return float(inter / union) if union > 0 else 0.0


def _kalman(process_noise: float, measurement_noise: float) -> cv2.KalmanFilter:
    """State (cx, cy, w, h, vcx, vcy, vw, vh) per frame; measurement (cx, cy, w, h)."""
    kf = cv2.KalmanFilter(8, 4)
    kf.transitionMatrix = np.eye(8, dtype=np.float32)
    kf.transitionMatrix[:4, 4:] = np.eye(4, dtype=np.float32)
    kf.measurementMatrix = np.eye(4, 8, dtype=np.float32)
    kf.processNoiseCov = np.eye(8, dtype=np.float32) * process_noise
    kf.processNoiseCov[4:, 4:] *= 0.25
    kf.measurementNoiseCov = np.eye(4, dtype=np.float32) * measurement_noise
    return kf


class PersonTracker:
    """Follows one person; `update(rgb)` once a frame returns float32[5] (cx, cy, w, h, valid), normalised."""

    def __init__(self, detector: PersonDetector, max_missed: int = 5, gate_iou: float = 0.1,
                 gate_dist: float = 0.25, process_noise: float = 1e-4, measurement_noise: float = 1e-3) -> None:
        self.detector = detector
        self.max_missed = max_missed
        self.gate_iou = gate_iou
        self.gate_dist = gate_dist
        self._noise = (process_noise, measurement_noise)
        self._kf: cv2.KalmanFilter | None = None
        self.missed = 0

    def reset(self) -> None:
        self._kf = None
        self.missed = 0

    def update(self, rgb: np.ndarray) -> np.ndarray:
        """Detects in `rgb` (uint8 HxWx3, RGB) and advances the track."""
        height, width = rgb.shape[:2]
        return self.update_detections(self.detector.detect(rgb), width, height)

    def update_detections(self, detections: list[Detection], width: int, height: int) -> np.ndarray:
        """Advances the track with this frame's detections (pixels of a width x height image)."""
        boxes = [self._normalise(d.clipped(width, height), width, height) for d in detections]
        boxes = [b for b in boxes if b[2] > 0 and b[3] > 0]
        if self._kf is None:
            return self._start(boxes[0]) if boxes else np.zeros(BOX_DIM, np.float32)
        predicted = self._kf.predict()[:4, 0]
        match = self._match(predicted, boxes)
        if match is None:
            return self._coast(predicted)
        self.missed = 0
        return self._observe(self._kf.correct(match.reshape(4, 1).astype(np.float32))[:4, 0])

    @staticmethod
    def _normalise(d: Detection, width: int, height: int) -> np.ndarray:
        return np.array([(d.x + d.w / 2) / width, (d.y + d.h / 2) / height, d.w / width, d.h / height], np.float32)

    def _start(self, box: np.ndarray) -> np.ndarray:
        self._kf = _kalman(*self._noise)
        self._kf.statePost = np.concatenate([box, np.zeros(4, np.float32)]).reshape(8, 1)
        self._kf.errorCovPost = np.diag([1e-3] * 4 + [1e-2] * 4).astype(np.float32)
        self.missed = 0
        return self._observe(box)

    def _match(self, predicted: np.ndarray, boxes: list[np.ndarray]) -> np.ndarray | None:
        """The box overlapping the prediction most, or else the nearest centre within the gate."""
        if not boxes:
            return None
        best = max(boxes, key=lambda b: _iou(predicted, b))
        if _iou(predicted, best) >= self.gate_iou:
            return best
        nearest = min(boxes, key=lambda b: float(np.hypot(*(b[:2] - predicted[:2]))))
        return nearest if float(np.hypot(*(nearest[:2] - predicted[:2]))) <= self.gate_dist else None

    def _coast(self, predicted: np.ndarray) -> np.ndarray:
        """No detection this frame: report the prediction while the track is young enough, else drop it."""
        self.missed += 1
        self._kf.statePost = self._kf.statePre.copy()  # keep the prediction as the state
        if self.missed > self.max_missed or not 0.0 <= predicted[0] <= 1.0:
            self.reset()
            return np.zeros(BOX_DIM, np.float32)
        return self._observe(predicted)

    @staticmethod
    def _observe(box: np.ndarray) -> np.ndarray:
        out = np.ones(BOX_DIM, np.float32)
        out[:4] = np.clip(box, 0.0, 1.0)
        return out
