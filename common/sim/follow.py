"""Human following: keep a walking person in view, between 1 m and 5 m away (docs/how-it-works.md).

The observation is the person's bounding box as a detector on the robot's 1280×720 pinhole camera reports it:
the exact projection of the person (a 2·half_width × height upright rectangle facing the camera), then edge
noise, dropouts (more often when the person is cut by the image border) and, for the legged robot, camera shake.
Ends with `success` when the person's script is over, `too_close` (< 1 m), `too_far` (> 5 m), `lost` (out of the
image for 3 steps running: the tracker gives up), `timeout` after 300 steps.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from . import follow_expert
from .base import BaseSim
from .person import FOLLOW_SCENARIOS, Person, eval_script, train_script
from .profiles import Camera
from .robot import wrap

MIN_DIST_M, MAX_DIST_M = 1.0, 5.0
TARGET_DIST_M = 2.5
LOST_STEPS = 3
MIN_VISIBLE = 0.3  # fraction of the person's box inside the image for the detector to see them
MAX_RANGE_M = 20.0
CLIPPED_DROPOUT_GAIN = 3.0
BURST_REPEAT = 0.3  # a missed frame is followed by another miss with this probability


def project_person(camera: Camera, pose: tuple[float, float, float], px: float, py: float, height: float,
                   half_width: float, pitch_deg: float | None = None) -> tuple[np.ndarray, float] | None:
    """Pixel box (u0, v0, u1, v1) of the person, unclipped, and the fraction inside the image; None behind.

    Camera frame: forward along the robot's heading, left, up; the camera sits forward_offset_m ahead of the
    robot's centre at mount_height_m and is pitched by pitch_deg (up +). u grows to the right, v downwards.
    """
    x, y, theta = pose
    cx = x + camera.forward_offset_m * math.cos(theta)
    cy = y + camera.forward_offset_m * math.sin(theta)
    dx, dy = px - cx, py - cy
    fwd = dx * math.cos(theta) + dy * math.sin(theta)
    left = -dx * math.sin(theta) + dy * math.cos(theta)
    pitch = math.radians(camera.pitch_deg if pitch_deg is None else pitch_deg)
    lat = np.array([left + half_width, left - half_width, left + half_width, left - half_width])
    up = np.array([0.0, 0.0, height, height]) - camera.mount_height_m
    depth = fwd * math.cos(pitch) + up * math.sin(pitch)
    if depth.min() < 0.1:
        return None
    up_cam = -fwd * math.sin(pitch) + up * math.cos(pitch)
    u = camera.cx - camera.fx * lat / depth
    v = camera.cy - camera.fy * up_cam / depth
    box = np.array([u.min(), v.min(), u.max(), v.max()])
    area = (box[2] - box[0]) * (box[3] - box[1])
    clipped = np.clip(box, 0.0, [camera.width, camera.height, camera.width, camera.height])
    inside = max(0.0, clipped[2] - clipped[0]) * max(0.0, clipped[3] - clipped[1])
    return box, float(inside / area) if area > 0 else 0.0


class FollowSim(BaseSim):
    """The following task; frames are {"box": float32[5]} = (cx, cy, w, h, valid), normalised."""

    task = "follow"
    max_steps = 300

    def _check_scenario(self, scenario: str) -> str:
        if scenario not in FOLLOW_SCENARIOS:
            raise ValueError(f"follow scenario {scenario!r}: must be one of {FOLLOW_SCENARIOS}")
        return scenario

    def _build(self, scenario: str) -> None:
        rng = self.world_rng
        script, heading = train_script(rng) if scenario == "train" else eval_script(scenario, rng)
        dist = float(rng.uniform(2.3, 3.0))
        offset = float(rng.uniform(-0.3, 0.3))
        self._start(Person(dist, offset, heading, script, height=float(rng.uniform(1.55, 1.9)),
                           half_width=float(rng.uniform(0.22, 0.28))))

    def _start(self, person: Person) -> None:
        self.person = person
        self.robot.place(0.0, 0.0, 0.0)
        self.unseen_steps = 0
        self._dropped = False
        self.true_box: np.ndarray | None = None
        self.visible = 0.0
        self.person_path = [(person.x, person.y)]

    def load_person(self, person: Person) -> dict[str, np.ndarray]:
        """Restarts the episode with a hand-built person (the robot at the origin facing +x); the first frame."""
        self._start(person)
        self.steps, self.t, self.outcome, self._expert_cache = 0, 0.0, None, None
        self.frame = self._observe()
        return self.frame

    # ------------------------------------------------------------------ physics
    def _move_world(self, dt: float) -> None:
        self.person.update(dt)

    def _collides(self) -> bool:
        gap = math.hypot(self.person.x - self.robot.x, self.person.y - self.robot.y)
        return gap < self.person.half_width + self.profile.radius_m

    @property
    def distance(self) -> float:
        return math.hypot(self.person.x - self.robot.x, self.person.y - self.robot.y)

    @property
    def bearing(self) -> float:
        """Angle of the person from the robot's heading (+ left)."""
        r = self.robot
        return float(wrap(math.atan2(self.person.y - r.y, self.person.x - r.x) - r.theta))

    def _after_step(self) -> None:
        self.person_path.append((self.person.x, self.person.y))
        d = self.distance
        self.last_reward = 1.0 - abs(d - TARGET_DIST_M) / 2.5 - abs(self.bearing)
        if self.outcome is None:
            self.outcome = self._end_reason(d)
        if self.outcome not in (None, "success"):
            self.last_reward -= 10.0

    def _end_reason(self, d: float) -> str | None:
        if d < MIN_DIST_M:
            return "too_close"
        if d > MAX_DIST_M:
            return "too_far"
        if self.unseen_steps >= LOST_STEPS:
            return "lost"
        return "success" if self.person.finished else None

    @property
    def score(self) -> float:
        return 1.0 if self.outcome == "success" else 0.0

    # ------------------------------------------------------------------ sensing
    def _observe(self) -> dict[str, np.ndarray]:
        cam, p = self.profile.follow_camera, self.person
        pitch = cam.pitch_deg + float(self.sensor_rng.normal(0.0, self.profile.camera_jitter_deg))
        projected = project_person(cam, self.robot.pose(), p.x, p.y, p.height, p.half_width, pitch)
        in_view = projected is not None and projected[1] >= MIN_VISIBLE and self.distance <= MAX_RANGE_M
        self.true_box, self.visible = (projected[0], projected[1]) if projected is not None else (None, 0.0)
        self.unseen_steps = 0 if in_view else self.unseen_steps + 1
        box = self._detect(cam) if in_view else None
        self._dropped = box is None
        return {"box": box if box is not None else np.zeros(5, np.float32)}

    def _detect(self, cam: Camera) -> np.ndarray | None:
        """The detector's normalised box, or None for a missed frame."""
        rng, p = self.sensor_rng, self.profile
        miss = p.dropout * (CLIPPED_DROPOUT_GAIN if self.visible < 0.9 else 1.0)
        if rng.random() < (max(miss, BURST_REPEAT) if self._dropped else miss):
            return None
        u0, v0, u1, v1 = self.true_box
        size = np.array([u1 - u0, v1 - v0, u1 - u0, v1 - v0])
        noisy = self.true_box + rng.normal(0.0, 1.0, 4) * (p.detector_noise * size + p.detector_noise_px)
        u0, v0, u1, v1 = np.clip(noisy, 0.0, [cam.width, cam.height, cam.width, cam.height])
        if u1 - u0 < 2.0 or v1 - v0 < 2.0:
            return None
        return np.array([(u0 + u1) / 2 / cam.width, (v0 + v1) / 2 / cam.height,
                         (u1 - u0) / cam.width, (v1 - v0) / cam.height, 1.0], np.float32)

    # ------------------------------------------------------------------ expert
    def _expert(self) -> np.ndarray:
        return follow_expert.act(self)

    def _world_state(self) -> dict[str, Any]:
        p = self.person
        vx, vy = p.velocity
        return {
            "people": np.array([[p.x, p.y, vx, vy, p.half_width]], np.float64),  # the SimState message's rows
            "person": {"x": p.x, "y": p.y, "heading": p.heading, "vx": vx, "vy": vy, "height": p.height,
                       "half_width": p.half_width, "finished": p.finished},
            "distance": self.distance, "bearing": self.bearing,
            "true_box": None if self.true_box is None else self.true_box.copy(), "visible": self.visible,
        }
