"""Real-robot drivers and cameras without their hardware: each fails at start with one clear line naming the
missing extra or device, never a traceback; the OpenCV camera path runs for real on a video file."""

from __future__ import annotations

import dataclasses
import importlib.util
import subprocess
import sys
import time
from typing import ClassVar

import cv2
import numpy as np
import pytest

import pvp4real.actor.drivers  # noqa: F401 - registers the drivers
from pvp4real.actor.config import ActorConfig, CameraConfig, Ros2Config
from pvp4real.actor.driver import DRIVERS, DriverUnavailableError, make_driver
from pvp4real.actor.drivers.cameras import FrameMaker, FrameWorker, OpenCvCamera, RealSenseCamera, make_camera

HAS_UNITREE = importlib.util.find_spec("unitree_sdk2py") is not None
HAS_REALSENSE = importlib.util.find_spec("pyrealsense2") is not None


def test_real_drivers_are_registered() -> None:
    assert {"fake", "ros2", "go2"} <= set(DRIVERS)


@pytest.mark.skipif(HAS_UNITREE, reason="unitree-sdk2 is installed here")
def test_go2_without_its_extra_names_it() -> None:
    driver = make_driver(ActorConfig(driver="go2"))
    with pytest.raises(DriverUnavailableError, match=r"the 'go2' extra is not installed.*pip install -e '\.\[go2\]'"):
        driver.connect()


@pytest.mark.slow
@pytest.mark.skipif(HAS_UNITREE, reason="unitree-sdk2 is installed here")
def test_actor_command_prints_one_line_and_no_traceback() -> None:
    run = subprocess.run([sys.executable, "-m", "pvp4real.common.cli", "actor", "--driver", "go2", "--max-steps", "1"],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 2, run.stderr
    assert "Traceback" not in run.stderr and "go2' extra is not installed" in run.stderr
    assert len([line for line in run.stderr.splitlines() if "pvp4real actor:" in line]) == 1


@pytest.mark.slow
def test_unknown_driver_name_prints_one_line_and_no_traceback() -> None:
    run = subprocess.run([sys.executable, "-m", "pvp4real.common.cli", "actor", "--driver", "hovercraft",
                          "--max-steps", "1"], capture_output=True, text=True, timeout=120)
    assert run.returncode == 2, run.stderr
    assert "Traceback" not in run.stderr
    assert "--driver: must be one of 'fake', 'ros2', 'go2', got 'hovercraft'" in run.stderr


@pytest.mark.skipif(HAS_REALSENSE, reason="pyrealsense2 is installed here")
def test_realsense_without_its_extra_names_it() -> None:
    with pytest.raises(DriverUnavailableError, match=r"'realsense' extra is not installed.*-e '\.\[realsense\]'"):
        RealSenseCamera(CameraConfig(kind="realsense")).open()


def test_missing_video_device_is_named() -> None:
    with pytest.raises(DriverUnavailableError, match="cannot open video device '/dev/video-none'"):
        OpenCvCamera(CameraConfig(kind="opencv", device="/dev/video-none")).open()


def test_ros2_unreachable_bridge_is_named() -> None:
    cfg = ActorConfig(driver="ros2", ros2=dataclasses.replace(Ros2Config(), connect=["tcp/127.0.0.1:9"]))
    with pytest.raises(DriverUnavailableError, match=r"ros2: cannot reach tcp/127\.0\.0\.1:9"):
        make_driver(cfg).connect()


def test_ros2_without_any_session_says_what_to_set() -> None:
    with pytest.raises(DriverUnavailableError, match=r"--ros2\.connect"):
        make_driver(ActorConfig(driver="ros2")).connect()


def test_unknown_detector_is_a_driver_error() -> None:
    with pytest.raises(DriverUnavailableError, match="follow task: person detector 'nope': unknown"):
        FrameMaker("follow", detector="nope")


def test_opencv_camera_reads_a_video_file_into_nav_frames(tmp_path) -> None:
    path = str(tmp_path / "clip.avi")
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 30, (320, 180))
    assert writer.isOpened(), "this OpenCV build cannot write MJPG"
    for i in range(60):
        bgr = np.zeros((180, 320, 3), np.uint8)
        bgr[:, :, 2] = 200  # red in BGR
        cv2.putText(bgr, str(i), (10, 100), cv2.FONT_HERSHEY_SIMPLEX, 2, (255, 255, 255), 3)
        writer.write(bgr)
    writer.release()
    camera = make_camera(CameraConfig(kind="opencv", device=path, width=320, height=180))
    camera.start()
    worker = FrameWorker(FrameMaker("nav"), camera.latest)
    try:
        assert worker.wait_first(5.0), camera.error or worker.error
        frame = worker.latest()
    finally:
        worker.stop()
        camera.stop()
    assert frame["rgb"].shape == (84, 84, 3) and frame["depth"].shape == (84, 84)
    red, _, blue = (float(frame["rgb"][..., c].mean()) for c in range(3))
    assert red > 120 and red > 3 * blue  # BGR from OpenCV became RGB
    assert not frame["depth"].any()  # an RGB-only camera reports unknown depth (0)


def test_blank_frames_before_the_first_image() -> None:
    assert not FrameMaker("follow").blank()["box"].any()
    worker = FrameWorker(FrameMaker("nav"), lambda: None)
    try:
        time.sleep(0.05)
        assert not worker.has_frame() and not worker.latest()["rgb"].any()
    finally:
        worker.stop()


class RecordingSportClient:
    """Stands in for unitree_sdk2py's SportClient (the SDK needs a Go2 on the wire): records the calls."""

    calls: ClassVar[list[tuple]] = []

    def SetTimeout(self, t: float) -> None:  # noqa: N802 - the SDK's names
        pass

    def Init(self) -> None:  # noqa: N802
        self.calls.append(("Init",))

    def __getattr__(self, name: str):
        return lambda *args: self.calls.append((name, *args))


def install_fake_unitree_sdk(monkeypatch) -> list[tuple]:
    import types

    calls: ClassVar[list[tuple]] = []
    RecordingSportClient.calls = calls
    modules = {
        "unitree_sdk2py": types.ModuleType("unitree_sdk2py"),
        "unitree_sdk2py.core": types.ModuleType("unitree_sdk2py.core"),
        "unitree_sdk2py.core.channel": types.ModuleType("unitree_sdk2py.core.channel"),
        "unitree_sdk2py.go2": types.ModuleType("unitree_sdk2py.go2"),
        "unitree_sdk2py.go2.sport": types.ModuleType("unitree_sdk2py.go2.sport"),
        "unitree_sdk2py.go2.sport.sport_client": types.ModuleType("unitree_sdk2py.go2.sport.sport_client"),
        "unitree_sdk2py.go2.video": types.ModuleType("unitree_sdk2py.go2.video"),
        "unitree_sdk2py.go2.video.video_client": types.ModuleType("unitree_sdk2py.go2.video.video_client"),
    }
    channel = modules["unitree_sdk2py.core.channel"]
    channel.ChannelFactoryInitialize = lambda dom, nic: calls.append(("Channel", dom, nic))
    modules["unitree_sdk2py.go2.sport.sport_client"].SportClient = RecordingSportClient
    modules["unitree_sdk2py.go2.video.video_client"].VideoClient = object
    for name, module in modules.items():
        monkeypatch.setitem(sys.modules, name, module)
    return calls


def test_go2_maps_velocity_to_sport_mode_and_stops_then_damps(monkeypatch) -> None:
    from pvp4real.actor.drivers.go2 import Go2Driver

    calls = install_fake_unitree_sdk(monkeypatch)
    monkeypatch.setattr(Go2Driver, "STAND_DOWN_S", 0.0)
    cfg = ActorConfig(driver="go2", task="follow")
    cfg.go2.camera = "config"  # [camera] kind none: no frames, blank box
    driver = make_driver(cfg)
    driver.connect()
    driver.send_velocity(*driver.velocity(np.array([0.5, -1.0])))
    driver.stop()
    assert not driver.read()["box"].any()
    driver.close()
    assert calls == [("Channel", 0, "eth0"), ("Init",), ("Move", 0.4, 0.0, -1.2), ("StopMove",),
                     ("StopMove",), ("StandDown",), ("Damp",)]


def test_a_stale_image_gives_the_blank_frame() -> None:
    """The camera (or its link) stops: after stale_after_s the box turns invalid instead of repeating the past."""
    image = (np.full((90, 160, 3), 200, np.uint8), None, time.monotonic())
    worker = FrameWorker(FrameMaker("nav"), lambda: image, stale_after_s=0.3)
    try:
        assert worker.wait_first(2.0) and worker.latest()["rgb"].any()
        time.sleep(0.4)
        assert not worker.latest()["rgb"].any() and worker.stale_reads == 1
    finally:
        worker.stop()


def test_fake_base_obeys_the_motor_register_and_stops_by_its_own_timeout() -> None:
    """The guard's command side writes the register; the simulated base stops once the command is 0.5 s old."""
    from pvp4real.actor.commanders import make_commander

    driver = make_driver(ActorConfig(task="follow"))
    driver.connect()
    commander = make_commander(driver.command_spec())
    try:
        driver.read()
        assert driver.obeyed() == (0.0, 0.0) and driver.timeouts == 0  # nothing commanded yet
        commander.send_velocity(*commander.velocity((0.5, -0.5)))
        assert driver.obeyed() == pytest.approx((0.75, -0.6)) and driver.commands[-1][1:] == pytest.approx((0.75, -0.6))
        time.sleep(driver.cfg.fake.command_timeout_s + 0.1)
        assert driver.obeyed() == (0.0, 0.0) and driver.timeouts == 1  # too old: the base stopped by itself
    finally:
        commander.close()
        driver.close()


def test_the_guard_s_twist_is_the_cdr_module_s_twist() -> None:
    from pvp4real.actor.commanders import twist_cdr
    from pvp4real.actor.drivers import cdr

    assert twist_cdr(0.4, -1.2) == cdr.encode_twist(cdr.Twist(linear=(0.4, 0.0, 0.0), angular=(0.0, 0.0, -1.2)))
