"""`go2` driver: Unitree Go2 through Unitree's Python SDK 2 (`unitree_sdk2py`, PyPI `unitree-sdk2`: the `go2` extra).

Velocity is the sport-mode `Move(vx, 0, vyaw)` (the dog walks with its own gait controller); `stop()` sends
`StopMove()` (stand still, balanced) and `close()` also lays it down in damping (`Damp()`), the SDK's safe
state. Frames come from the dog's front camera (`VideoClient`, JPEG) or from the `[camera]` section.
The SDK talks DDS over the wired interface named by `--go2.interface`.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import cv2
import numpy as np

from pvp4real.actor.commanders import CommandSpec
from pvp4real.actor.config import ActorConfig, CameraConfig
from pvp4real.actor.driver import DriverUnavailableError, Frame, RobotDriver, VelocityLimits, register_driver
from pvp4real.actor.drivers.cameras import Camera, FrameMaker, FrameWorker, make_camera

EXTRA_HINT = "pip install -e '.[go2]' in the clone (Unitree's SDK: unitree-sdk2, which needs cyclonedds 0.10.2)"


def _import_sdk() -> tuple[Any, Any, Any]:
    try:
        from unitree_sdk2py.core.channel import ChannelFactoryInitialize
        from unitree_sdk2py.go2.sport.sport_client import SportClient
        from unitree_sdk2py.go2.video.video_client import VideoClient
    except ImportError as exc:
        missing = exc.name or str(exc)
        raise DriverUnavailableError(f"go2: the 'go2' extra is not installed ({missing}): {EXTRA_HINT}") from None
    return ChannelFactoryInitialize, SportClient, VideoClient


class Go2Camera(Camera):
    """The Go2's front camera through the SDK's VideoClient (one JPEG per call)."""

    def __init__(self, video_client_cls: Any) -> None:
        super().__init__()
        self._cls = video_client_cls
        self._client: Any = None

    def open(self) -> None:
        self._client = self._cls()
        self._client.SetTimeout(3.0)
        self._client.Init()

    def grab(self) -> tuple[np.ndarray, None] | None:
        code, data = self._client.GetImageSample()
        if code != 0 or not data:
            time.sleep(0.05)
            return None
        bgr = cv2.imdecode(np.frombuffer(bytes(data), np.uint8), cv2.IMREAD_COLOR)
        return (cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), None) if bgr is not None else None

    def release(self) -> None:
        self._client = None


@register_driver("go2")
class Go2Driver(RobotDriver):
    name = "go2"
    STAND_DOWN_S = 2.0

    def __init__(self, cfg: ActorConfig, session: Any = None) -> None:
        self.cfg = cfg
        self.limits = VelocityLimits(cfg.go2.max_linear_mps, cfg.go2.max_angular_rps)
        self._sport: Any = None
        self._camera: Camera | None = None
        self._worker: FrameWorker | None = None
        self._lock = threading.Lock()  # the SDK's RPC client is not documented as thread-safe

    def connect(self) -> None:
        channel_init, sport_cls, video_cls = _import_sdk()
        maker = FrameMaker(self.cfg.task, self.cfg.camera.detector, self.cfg.camera.detect_width)
        try:
            channel_init(self.cfg.go2.domain_id, self.cfg.go2.interface)
            self._sport = sport_cls()
            self._sport.SetTimeout(5.0)
            self._sport.Init()
        except Exception as exc:  # the SDK raises plain Exceptions: name the interface, no traceback
            raise DriverUnavailableError(f"go2: cannot reach the robot on interface {self.cfg.go2.interface!r}: "
                                         f"{exc} (is the Ethernet cable in and the interface up?)") from None
        self._camera = self._make_camera(video_cls)
        if self._camera is not None:
            self._camera.start()
            self._worker = FrameWorker(maker, self._camera.latest)

    def _make_camera(self, video_cls: Any) -> Camera | None:
        if self.cfg.go2.camera == "go2":
            return Go2Camera(video_cls)
        return make_camera(self.cfg.camera if self.cfg.camera.kind != "none" else CameraConfig(kind="none"))

    def read(self) -> Frame:
        if self._worker is None:
            return FrameMaker(self.cfg.task).blank()
        return self._worker.latest()

    def command_spec(self) -> CommandSpec:
        """The guard drives the sport client of its own (this one stops, stands down and damps at close)."""
        return CommandSpec("go2", self.limits.linear_mps, self.limits.linear_mps, self.limits.angular_rps,
                           go2=self.cfg.go2)

    def send_velocity(self, linear_mps: float, angular_rps: float) -> None:
        if self._sport is None:
            return
        with self._lock:
            if linear_mps == 0.0 and angular_rps == 0.0:
                self._sport.StopMove()
            else:
                self._sport.Move(float(linear_mps), 0.0, float(angular_rps))

    def close(self) -> None:
        if self._sport is not None:
            self.stop()
            with self._lock:  # lie down first, then damp: damping a standing dog drops it
                self._sport.StandDown()
                time.sleep(self.STAND_DOWN_S)
                self._sport.Damp()
            self._sport = None
        if self._worker is not None:
            self._worker.stop()
            self._worker = None
        if self._camera is not None:
            self._camera.stop()
            self._camera = None
