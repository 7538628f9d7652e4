"""`ros2` driver: any robot running ROS 2, with no ROS on the actor's side, over Zenoh.

Velocity goes out as `geometry_msgs/Twist` in CDR; camera frames come in as `sensor_msgs/CompressedImage`
or `sensor_msgs/Image` (colour, and depth aligned to it). Two ways to reach ROS 2 (`--ros2.flavor`):

- `bridge`: zenoh-bridge-ros2dds on the robot maps ROS topic `/ns/cmd_vel` to Zenoh key `ns/cmd_vel`, raw CDR.
- `rmw_zenoh`: ROS 2 nodes using rmw_zenoh_cpp publish on `<domain>/<ns>/<topic>/<dds type>/RIHS01_<hash>` and
  drop samples without their 33-byte attachment: int64 sequence number, int64 source timestamp (ns), then the
  16-byte publisher gid with its length byte (zenoh-ext serialisation, little-endian).

A topic written with a leading `/` is absolute (the namespace is not prepended), as in ROS.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import zenoh

from pvp4real.actor.commanders import CmdVelPublisher, CommandSpec, topic_key
from pvp4real.actor.config import ActorConfig, Ros2Config
from pvp4real.actor.driver import DriverUnavailableError, Frame, RobotDriver, VelocityLimits, register_driver
from pvp4real.actor.drivers import cdr
from pvp4real.actor.drivers.cameras import FrameMaker, FrameWorker
from pvp4real.common.config import NetConfig
from pvp4real.common.transport import open_session

# --- images: ROS messages → numpy --------------------------------------------------------------------------

COLOUR_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8UC1": 1, "8UC3": 3}
TO_RGB = {"bgr8": cv2.COLOR_BGR2RGB, "rgba8": cv2.COLOR_RGBA2RGB, "bgra8": cv2.COLOR_BGRA2RGB,
          "mono8": cv2.COLOR_GRAY2RGB, "8UC1": cv2.COLOR_GRAY2RGB}
DEPTH_TYPES = {"16UC1": np.uint16, "mono16": np.uint16, "32FC1": np.float32}


def _rows(img: cdr.Image, dtype: Any, channels: int) -> np.ndarray:
    """The pixel array, honouring `step` (rows may be padded) and the byte order."""
    itemsize = np.dtype(dtype).itemsize
    if img.step < img.width * channels * itemsize or len(img.data) < img.step * img.height:
        raise cdr.CdrError(f"image {img.width}x{img.height} {img.encoding}: step {img.step}, {len(img.data)} bytes")
    flat = np.frombuffer(img.data, np.uint8, img.step * img.height).reshape(img.height, img.step)
    pixels = flat[:, : img.width * channels * itemsize].copy().view(np.dtype(dtype).newbyteorder(
        ">" if img.is_bigendian else "<"))
    return pixels.reshape(img.height, img.width, channels) if channels > 1 else pixels.reshape(img.height, img.width)


def image_to_rgb(img: cdr.Image) -> np.ndarray:
    if img.encoding not in COLOUR_CHANNELS:
        raise cdr.CdrError(f"colour image encoding {img.encoding!r} not supported ({', '.join(COLOUR_CHANNELS)})")
    pixels = _rows(img, np.uint8, COLOUR_CHANNELS[img.encoding])
    return cv2.cvtColor(pixels, TO_RGB[img.encoding]) if img.encoding in TO_RGB else pixels


def image_to_depth(img: cdr.Image) -> np.ndarray:
    """Depth in metres (16UC1 is millimetres, 32FC1 metres: REP 118)."""
    if img.encoding not in DEPTH_TYPES:
        raise cdr.CdrError(f"depth image encoding {img.encoding!r} not supported ({', '.join(DEPTH_TYPES)})")
    pixels = _rows(img, DEPTH_TYPES[img.encoding], 1).astype(np.float32)
    return pixels * 0.001 if DEPTH_TYPES[img.encoding] is np.uint16 else pixels


def compressed_to_rgb(img: cdr.CompressedImage) -> np.ndarray:
    bgr = cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise cdr.CdrError(f"compressed image ({img.format!r}) does not decode")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def compressed_to_depth(img: cdr.CompressedImage) -> np.ndarray:
    """PNG-16 depth in millimetres; image_transport's compressedDepth puts a 12-byte header before the PNG."""
    data = bytes(img.data[12:]) if "compressedDepth" in img.format else bytes(img.data)
    depth = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if depth is None or depth.dtype != np.uint16 or depth.ndim != 2:
        raise cdr.CdrError(f"compressed depth ({img.format!r}) is not a 16-bit single-channel PNG")
    return depth.astype(np.float32) * 0.001


def decode_colour(kind: str, payload: bytes) -> np.ndarray:
    if kind == "CompressedImage":
        return compressed_to_rgb(cdr.decode_compressed_image(payload))
    return image_to_rgb(cdr.decode_image(payload))


def decode_depth(kind: str, payload: bytes) -> np.ndarray:
    if kind == "CompressedImage":
        return compressed_to_depth(cdr.decode_compressed_image(payload))
    return image_to_depth(cdr.decode_image(payload))


# --- the driver ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Ros2Keys:
    cmd_vel: str
    image: str
    depth: str | None

    @classmethod
    def from_config(cls, cfg: Ros2Config) -> Ros2Keys:
        depth = topic_key(cfg, cfg.depth, cfg.depth_type, cfg.depth_hash) if cfg.depth else None
        return cls(topic_key(cfg, cfg.cmd_vel, "Twist", cfg.twist_hash),
                   topic_key(cfg, cfg.image, cfg.image_type, cfg.image_hash), depth)


class _Newest:
    """The newest raw sample of one key: the Zenoh callback only stores bytes (decoding happens elsewhere)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.payload: bytes | None = None
        self.stamp = 0.0
        self.count = 0

    def __call__(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        with self._lock:
            self.payload, self.stamp = payload, time.monotonic()
            self.count += 1

    def get(self) -> tuple[bytes | None, float]:
        with self._lock:
            return self.payload, self.stamp


@register_driver("ros2")
class Ros2Driver(RobotDriver):
    """Twist out, images in, over the robot's zenoh-bridge-ros2dds or rmw_zenoh router."""

    name = "ros2"

    def __init__(self, cfg: ActorConfig, session: zenoh.Session | None = None) -> None:
        self.cfg = cfg
        self.ros = cfg.ros2
        self.keys = Ros2Keys.from_config(cfg.ros2)
        self.limits = VelocityLimits(cfg.ros2.max_linear_mps, cfg.ros2.max_angular_rps)
        self._given = session
        self._own: zenoh.Session | None = None
        self._publisher: CmdVelPublisher | None = None
        self._subscribers: list[Any] = []
        self._colour, self._depth = _Newest(), _Newest()
        self._worker: FrameWorker | None = None

    def connect(self) -> None:
        maker = FrameMaker(self.cfg.task, self.cfg.camera.detector, self.cfg.camera.detect_width)
        session = self._session()
        self._publisher = CmdVelPublisher(session, self.keys.cmd_vel, self.ros.flavor)
        self._subscribers.append(session.declare_subscriber(self.keys.image, self._colour))
        if self.keys.depth and self.cfg.task == "nav":
            self._subscribers.append(session.declare_subscriber(self.keys.depth, self._depth))
        self._worker = FrameWorker(maker, self._newest_images)
        timeout = self.ros.first_frame_timeout_s
        if timeout > 0 and not self._worker.wait_first(timeout):
            reason = self._worker.error or f"no image on Zenoh key {self.keys.image!r}"
            self.close()
            raise DriverUnavailableError(
                f"ros2: {reason} within {timeout:g} s: is the camera node publishing {self.ros.image!r} and the "
                f"{'zenoh-bridge-ros2dds' if self.ros.flavor == 'bridge' else 'rmw_zenoh router'} reachable? "
                "(--ros2.image, --ros2.namespace, --ros2.flavor, --ros2.connect)")

    def _session(self) -> zenoh.Session:
        if not self.ros.connect:
            if self._given is None:
                raise DriverUnavailableError("ros2: no Zenoh session: set --ros2.connect to the robot's "
                                             "zenoh-bridge-ros2dds or rmw_zenohd endpoint, e.g. tcp/127.0.0.1:7447")
            return self._given
        try:
            self._own = open_session(NetConfig(mode="client", connect=list(self.ros.connect)))
        except Exception as exc:  # zenoh raises its own ZError: say which endpoint failed, no traceback
            raise DriverUnavailableError(f"ros2: cannot reach {', '.join(self.ros.connect)}: {exc}") from None
        return self._own

    def _newest_images(self) -> tuple[np.ndarray, np.ndarray | None, float] | None:
        colour, stamp = self._colour.get()
        if colour is None:
            return None
        depth_bytes, _ = self._depth.get()
        rgb = decode_colour(self.ros.image_type, colour)
        depth = decode_depth(self.ros.depth_type, depth_bytes) if depth_bytes is not None else None
        if depth is not None and depth.shape != rgb.shape[:2]:
            depth = cv2.resize(depth, (rgb.shape[1], rgb.shape[0]), interpolation=cv2.INTER_NEAREST)
        return rgb, depth, stamp

    def read(self) -> Frame:
        return self._worker.latest() if self._worker is not None else FrameMaker(self.cfg.task).blank()

    def command_spec(self) -> CommandSpec:
        """The guard drives cmd_vel with its own publisher (this one only stops the robot at close)."""
        return CommandSpec("ros2", self.limits.linear_mps, self.limits.linear_mps, self.limits.angular_rps,
                           ros2=self.ros)

    def send_velocity(self, linear_mps: float, angular_rps: float) -> None:
        if self._publisher is None:
            return
        twist = cdr.Twist(linear=(float(linear_mps), 0.0, 0.0), angular=(0.0, 0.0, float(angular_rps)))
        self._publisher.put(cdr.encode_twist(twist))

    def close(self) -> None:
        if self._publisher is not None:
            self.stop()
            self._publisher.undeclare()
            self._publisher = None
        for sub in self._subscribers:
            sub.undeclare()
        self._subscribers.clear()
        if self._worker is not None:
            self._worker.stop()
            self._worker = None
        if self._own is not None:
            self._own.close()
            self._own = None
