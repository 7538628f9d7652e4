"""Real cameras and the step from a camera image to the task's frame, done on the robot.

`FrameMaker(task)` turns a full-size RGB image (and depth aligned to it, metres) into the frame of
docs/contracts.md: nav → `rgb` 84x84 + `depth` 84x84; follow → `box` from the person tracker run on the image
resized to 640 wide. `OpenCvCamera` (VideoCapture) and `RealSenseCamera` (D435i through `pyrealsense2`, the
`realsense` extra, depth aligned to colour, 1280x720 at 30 fps as in the paper) grab images on their own thread
so `read()` never waits for the sensor.
"""

from __future__ import annotations

import threading
import time
from abc import ABC, abstractmethod
from typing import Any

import cv2
import numpy as np

from pvp4real.actor.config import CameraConfig
from pvp4real.actor.driver import DriverUnavailableError, Frame
from pvp4real.actor.perception import DetectorUnavailableError, PersonTracker, make_detector
from pvp4real.common.obs import DEPTH_MAX_M, IMAGE_SIZE


def resize_rgb(rgb: np.ndarray, size: int = IMAGE_SIZE) -> np.ndarray:
    return cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA)


def resize_depth(depth: np.ndarray, size: int = IMAGE_SIZE) -> np.ndarray:
    """Nearest-neighbour (averaging would invent depths on edges); unknown (0, NaN, inf) becomes 0, clipped."""
    small = cv2.resize(np.asarray(depth, np.float32), (size, size), interpolation=cv2.INTER_NEAREST)
    small = np.nan_to_num(small, nan=0.0, posinf=0.0, neginf=0.0)
    return np.clip(small, 0.0, DEPTH_MAX_M).astype(np.float32)


class FrameMaker:
    """Camera images → the task's frame (nav: 84x84 RGB-D; follow: the tracked person's box)."""

    def __init__(self, task: str, detector: str = "hog+face", detect_width: int = 640) -> None:
        self.task = task
        self.detect_width = detect_width
        self.tracker: PersonTracker | None = None
        if task == "follow":
            try:
                self.tracker = PersonTracker(make_detector(detector))
            except DetectorUnavailableError as exc:
                raise DriverUnavailableError(f"follow task: {exc}") from None

    def blank(self) -> Frame:
        """What read() gives before the first image: nothing seen (box invalid, black image, unknown depth)."""
        if self.task == "follow":
            return {"box": np.zeros(5, np.float32)}
        return {"rgb": np.zeros((IMAGE_SIZE, IMAGE_SIZE, 3), np.uint8),
                "depth": np.zeros((IMAGE_SIZE, IMAGE_SIZE), np.float32)}

    def make(self, rgb: np.ndarray, depth: np.ndarray | None = None) -> Frame:
        if self.tracker is not None:
            h, w = rgb.shape[:2]
            if w != self.detect_width:
                size = (self.detect_width, round(h * self.detect_width / w))
                rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
            return {"box": self.tracker.update(rgb)}
        if depth is None:
            depth = np.zeros(rgb.shape[:2], np.float32)
        return {"rgb": resize_rgb(rgb), "depth": resize_depth(depth)}


class Camera(ABC):
    """A camera grabbing on its own thread; `latest()` returns the newest (rgb, depth or None, stamp)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._latest: tuple[np.ndarray, np.ndarray | None, float] | None = None
        self._running = False
        self._thread: threading.Thread | None = None
        self.error = ""

    @abstractmethod
    def open(self) -> None:
        """Opens the device; DriverUnavailableError naming the device or extra if it can't."""

    @abstractmethod
    def grab(self) -> tuple[np.ndarray, np.ndarray | None] | None:
        """One (rgb, depth) from the device, blocking up to a frame period; None on a failed grab."""

    @abstractmethod
    def release(self) -> None:
        """Releases the device."""

    def start(self) -> None:
        self.open()
        self._running = True
        self._thread = threading.Thread(target=self._run, name=type(self).__name__, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while self._running:
            try:
                got = self.grab()
            except Exception as exc:  # a driver error must not kill the thread silently: keep it for status
                self.error = f"{type(self).__name__}: {exc}"
                time.sleep(0.1)
                continue
            if got is not None:
                with self._lock:
                    self._latest = (got[0], got[1], time.monotonic())

    def latest(self) -> tuple[np.ndarray, np.ndarray | None, float] | None:
        with self._lock:
            return self._latest

    def wait_first(self, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while self.latest() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        return self.latest() is not None

    def stop(self) -> None:
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.release()


class OpenCvCamera(Camera):
    """A webcam or video stream through cv2.VideoCapture (RGB only)."""

    def __init__(self, cfg: CameraConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self._cap: Any = None

    def open(self) -> None:
        source: int | str = int(self.cfg.device) if self.cfg.device.isdigit() else self.cfg.device
        cap = cv2.VideoCapture(source)
        if not cap.isOpened():
            raise DriverUnavailableError(f"camera: OpenCV cannot open video device {self.cfg.device!r} "
                                         "(is it plugged in? check `ls /dev/video*` or --camera.device)")
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.cfg.width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.cfg.height)
        cap.set(cv2.CAP_PROP_FPS, self.cfg.fps)
        self._cap = cap

    def grab(self) -> tuple[np.ndarray, None] | None:
        ok, bgr = self._cap.read()
        if not ok:
            time.sleep(1.0 / self.cfg.fps)
            return None
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), None

    def release(self) -> None:
        if self._cap is not None:
            self._cap.release()


def _import_realsense() -> Any:
    try:
        import pyrealsense2 as rs  # optional extra: pip install -e '.[realsense]'
    except ImportError:
        raise DriverUnavailableError(
            "camera realsense: the 'realsense' extra is not installed (pip install -e '.[realsense]' in the clone)"
        ) from None
    return rs


class RealSenseCamera(Camera):
    """Intel RealSense D435i: colour and depth at the configured size, depth aligned to colour, in metres."""

    def __init__(self, cfg: CameraConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self._pipeline: Any = None
        self._align: Any = None
        self._depth_scale = 0.001

    def open(self) -> None:
        rs = _import_realsense()
        if not rs.context().query_devices():
            raise DriverUnavailableError(
                "camera realsense: no RealSense device connected (check the USB 3 cable and `rs-enumerate-devices`)")
        config = rs.config()
        if self.cfg.device and not self.cfg.device.isdigit():
            config.enable_device(self.cfg.device)  # a serial number
        config.enable_stream(rs.stream.color, self.cfg.width, self.cfg.height, rs.format.rgb8, self.cfg.fps)
        config.enable_stream(rs.stream.depth, self.cfg.width, self.cfg.height, rs.format.z16, self.cfg.fps)
        self._pipeline = rs.pipeline()
        try:
            profile = self._pipeline.start(config)
        except RuntimeError as exc:
            raise DriverUnavailableError(f"camera realsense: cannot start {self.cfg.width}x{self.cfg.height}"
                                         f"@{self.cfg.fps}: {exc}") from None
        self._depth_scale = profile.get_device().first_depth_sensor().get_depth_scale()
        self._align = rs.align(rs.stream.color)

    def grab(self) -> tuple[np.ndarray, np.ndarray] | None:
        frames = self._align.process(self._pipeline.wait_for_frames(1000))
        color, depth = frames.get_color_frame(), frames.get_depth_frame()
        if not color or not depth:
            return None
        metres = np.asanyarray(depth.get_data()).astype(np.float32) * self._depth_scale
        return np.asanyarray(color.get_data()).copy(), metres

    def release(self) -> None:
        if self._pipeline is not None:
            self._pipeline.stop()


def make_camera(cfg: CameraConfig) -> Camera | None:
    """The camera named by `cfg.kind` (None for "none"); not opened yet."""
    return {"none": lambda: None, "opencv": lambda: OpenCvCamera(cfg), "realsense": lambda: RealSenseCamera(cfg)}[
        cfg.kind
    ]()


Source = Any  # a callable () -> (rgb, depth | None, stamp) | None giving the newest image


class FrameWorker:
    """Makes frames from the newest image on its own thread, so read() returns at once and a slow detector
    delays only the box (never the control loop); an image already used is not processed twice.

    An image older than `stale_after_s` (camera or link gone) gives the blank frame, not the last one: the
    policy must not keep steering by a picture of the past (the person's box becomes invalid)."""

    def __init__(self, maker: FrameMaker, source: Source, period_s: float = 0.01, stale_after_s: float = 1.0) -> None:
        self.maker = maker
        self.source = source
        self.period_s = period_s
        self.stale_after_s = stale_after_s
        self.error = ""
        self.frames = 0
        self.stale_reads = 0
        self._frame: Frame | None = None
        self._stamp: float | None = None
        self._lock = threading.Lock()
        self._running = True
        self._thread = threading.Thread(target=self._run, name="frame-worker", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while self._running:
            try:
                newest = self.source()
                if newest is None or newest[2] == self._stamp:
                    time.sleep(self.period_s)
                    continue
                frame = self.maker.make(newest[0], newest[1])
            except Exception as exc:  # a bad image must not kill the worker; keep the reason for status/tests
                self.error = f"{type(exc).__name__}: {exc}"
                time.sleep(self.period_s)
                continue
            with self._lock:
                self._frame, self._stamp = frame, newest[2]
                self.frames += 1

    def latest(self) -> Frame:
        with self._lock:
            frame, stamp = self._frame, self._stamp
        if frame is None:
            return self.maker.blank()
        if time.monotonic() - stamp > self.stale_after_s:
            self.stale_reads += 1
            return self.maker.blank()
        return frame

    def has_frame(self) -> bool:
        with self._lock:
            return self._frame is not None

    def wait_first(self, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while not self.has_frame() and time.monotonic() < deadline:
            time.sleep(0.01)
        return self.has_frame()

    def stop(self) -> None:
        self._running = False
        self._thread.join(timeout=2.0)
