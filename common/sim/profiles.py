"""Embodiment profiles: velocity limits, dynamics, noise, latency and cameras of the two robots of the paper.

`coco` is the four-wheel delivery robot with a RealSense D435i (RGB 69°×42°, mounted low on the chassis);
`go2` is the Unitree Go2 quadruped: its velocity tracking lags more, its gait adds a yaw wobble, and its native
camera is wider, lower and tilted up a little.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

CONTROL_HZ = 5.0
CONTROL_DT = 1.0 / CONTROL_HZ
SUBSTEPS = 10  # collision checks per control period (0.02 s each)


@dataclasses.dataclass(frozen=True)
class Camera:
    """A forward pinhole camera on the robot (x forward, y left, z up; pitch > 0 looks up)."""

    width: int
    height: int
    hfov_deg: float
    vfov_deg: float
    mount_height_m: float
    pitch_deg: float = 0.0
    forward_offset_m: float = 0.2

    @property
    def fx(self) -> float:
        return 0.5 * self.width / math.tan(math.radians(self.hfov_deg) / 2)

    @property
    def fy(self) -> float:
        return 0.5 * self.height / math.tan(math.radians(self.vfov_deg) / 2)

    @property
    def cx(self) -> float:
        return 0.5 * self.width

    @property
    def cy(self) -> float:
        return 0.5 * self.height


@dataclasses.dataclass(frozen=True)
class Profile:
    """How normalised actions become motion, and what the robot's sensors look like."""

    name: str
    v_max: float  # m/s at throttle +1
    v_reverse: float  # m/s at throttle -1
    w_max: float  # rad/s at steer +1 (left)
    tau_v: float  # first-order response time of linear velocity (s)
    tau_w: float  # ... of angular velocity
    acc_max: float  # m/s², limit of linear acceleration
    latency_s: float  # command latency: a command takes effect this long after it is sent
    v_noise: float  # relative std of linear velocity noise (per control period)
    w_noise: float  # std of angular velocity noise, rad/s
    wobble_w: float  # amplitude of a periodic yaw rate from the gait, rad/s (0 for wheels)
    wobble_hz: float
    radius_m: float  # collision radius of the body
    nav_camera: Camera  # the RGB-D camera rendered at 84×84
    follow_camera: Camera  # the 1280×720 camera the person detector runs on
    detector_noise: float  # std of box edges, as a fraction of the box size
    detector_noise_px: float  # ... plus this many pixels
    dropout: float  # probability that the detector misses the person in one frame
    camera_jitter_deg: float  # std of the camera's pitch shake per frame (a walking dog bobs)

    def command(self, action: np.ndarray) -> tuple[float, float]:
        """Normalised [-1, 1]² (throttle, steer) → (linear m/s, angular rad/s)."""
        throttle = float(np.clip(action[0], -1.0, 1.0))
        steer = float(np.clip(action[1], -1.0, 1.0))
        linear = throttle * (self.v_max if throttle >= 0 else self.v_reverse)
        return linear, steer * self.w_max

    def normalise(self, linear: float, angular: float) -> np.ndarray:
        """(linear, angular) → the normalised action that commands it (clipped to [-1, 1])."""
        throttle = linear / (self.v_max if linear >= 0 else self.v_reverse)
        return np.clip(np.array([throttle, angular / self.w_max], np.float32), -1.0, 1.0)


COCO = Profile(
    name="coco",
    v_max=1.5, v_reverse=0.5, w_max=1.2,
    tau_v=0.2, tau_w=0.12, acc_max=1.6,
    latency_s=0.06, v_noise=0.03, w_noise=0.03, wobble_w=0.0, wobble_hz=0.0,
    radius_m=0.3,
    nav_camera=Camera(84, 84, 69.0, 42.0, mount_height_m=0.6),
    follow_camera=Camera(1280, 720, 69.4, 42.5, mount_height_m=0.6, pitch_deg=5.0),
    detector_noise=0.02, detector_noise_px=2.0, dropout=0.03, camera_jitter_deg=0.3,
)

GO2 = Profile(
    name="go2",
    v_max=1.5, v_reverse=0.6, w_max=1.6,
    tau_v=0.35, tau_w=0.22, acc_max=2.0,
    latency_s=0.12, v_noise=0.08, w_noise=0.08, wobble_w=0.12, wobble_hz=2.0,
    radius_m=0.3,
    nav_camera=Camera(84, 84, 90.0, 58.0, mount_height_m=0.35, pitch_deg=0.0),
    follow_camera=Camera(1280, 720, 90.0, 58.7, mount_height_m=0.35, pitch_deg=8.0),
    detector_noise=0.03, detector_noise_px=3.0, dropout=0.06, camera_jitter_deg=1.5,
)

PROFILES = {p.name: p for p in (COCO, GO2)}


def get_profile(embodiment: str | Profile, **overrides: float) -> Profile:
    """A profile by name, with optional field overrides (e.g. latency_s=0.2, v_noise=0)."""
    profile = embodiment if isinstance(embodiment, Profile) else PROFILES.get(embodiment)
    if profile is None:
        raise ValueError(f"embodiment {embodiment!r}: must be one of {sorted(PROFILES)}")
    return dataclasses.replace(profile, **overrides) if overrides else profile
