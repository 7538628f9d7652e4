"""ROS 2 without ROS: what the ros2 driver puts on Zenoh is what a ROS 2 node expects, and what a ROS 2 camera
sends becomes the actor's frame. Real Zenoh sessions; the bytes are checked with decoders written here from the
specs (OMG CDR, zenoh-ext serialisation), not with the driver's own encoder."""

from __future__ import annotations

import dataclasses
import queue
import struct
import time

import cv2
import numpy as np
import pytest
import zenoh
from zenoh.ext import Int64, z_deserialize

from pvp4real.actor.config import ActorConfig, Ros2Config
from pvp4real.actor.driver import make_driver
from pvp4real.actor.drivers import cdr
from pvp4real.actor.drivers.ros2 import Ros2Driver, topic_key
from pvp4real.common.obs import encode_frame

TWIST_HASH = "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"


def decode_twist_by_hand(payload: bytes) -> tuple[float, ...]:
    """Twist in CDR: encapsulation 00 01 00 00 (CDR little-endian, options 0), then six float64 at offset 0."""
    assert payload[:4] == b"\x00\x01\x00\x00", payload[:4].hex()
    assert len(payload) == 4 + 6 * 8
    return struct.unpack("<6d", payload[4:])


def ros_string(text: str, offset: int) -> tuple[bytes, int]:
    """CDR string at `offset` (after the header): 4-aligned uint32 length incl. NUL, bytes, NUL."""
    pad = b"\0" * (-offset % 4)
    raw = text.encode() + b"\0"
    return pad + struct.pack("<I", len(raw)) + raw, offset + len(pad) + 4 + len(raw)


def ros_image_bytes(rgb: np.ndarray, encoding: str, frame_id: str = "camera") -> bytes:
    """sensor_msgs/Image serialised by hand the way a ROS 2 publisher does (bgr8/16UC1 ...), row padding included."""
    height, width = rgb.shape[:2]
    row = rgb.reshape(height, -1).view(np.uint8) if rgb.dtype != np.uint8 else rgb.reshape(height, -1)
    step = row.shape[1] + 4  # padded rows: the driver must honour `step`
    data = np.zeros((height, step), np.uint8)
    data[:, : row.shape[1]] = row
    body = struct.pack("<iI", 1700000000, 5)
    s, off = ros_string(frame_id, len(body))
    body += s
    body += b"\0" * (-off % 4) + struct.pack("<II", height, width)
    off += (-off % 4) + 8
    s, off = ros_string(encoding, off)
    body += s + struct.pack("<B", 0)
    off += 1
    body += b"\0" * (-off % 4) + struct.pack("<II", step, data.size) + data.tobytes()
    return b"\x00\x01\x00\x00" + body


def ros_compressed_bytes(jpeg: bytes, fmt: str = "jpeg") -> bytes:
    body = struct.pack("<iI", 1700000000, 5)
    s, off = ros_string("camera", len(body))
    body += s
    s, off = ros_string(fmt, off)
    body += s + b"\0" * (-off % 4) + struct.pack("<I", len(jpeg)) + jpeg
    return b"\x00\x01\x00\x00" + body


def cfg_for(hub: str, task: str = "nav", **ros2: object) -> ActorConfig:
    fields = {"connect": [hub], "first_frame_timeout_s": 0.0, **ros2}
    return ActorConfig(driver="ros2", task=task, ros2=dataclasses.replace(Ros2Config(), **fields))


def receive(session: zenoh.Session, key: str) -> queue.Queue:
    q: queue.Queue = queue.Queue()
    session.declare_subscriber(key, lambda s: q.put((str(s.key_expr), s.payload.to_bytes(),
                                                     s.attachment.to_bytes() if s.attachment else None)))
    return q


def send_until_received(driver: Ros2Driver, q: queue.Queue, linear: float, angular: float) -> tuple:
    """Publishes until the subscriber's declaration has reached the driver (bounded), returns the first sample."""
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        driver.send_velocity(linear, angular)
        try:
            return q.get(timeout=0.1)
        except queue.Empty:
            continue
    raise AssertionError("no Twist arrived within 5 s")


def test_bridge_twist_decodes_to_the_commanded_velocity(sessions, hub) -> None:
    ros_side = sessions(listen=[hub])
    q = receive(ros_side, "robot1/cmd_vel")
    driver = make_driver(cfg_for(hub, namespace="robot1"))
    driver.connect()
    try:
        key, payload, attachment = send_until_received(driver, q, 0.42, -0.73)
        assert key == "robot1/cmd_vel" and attachment is None
        assert decode_twist_by_hand(payload) == (0.42, 0.0, 0.0, 0.0, 0.0, -0.73)
        driver.stop()
        while True:  # the stop is the last Twist: all zero
            _, payload, _ = q.get(timeout=2.0)
            if decode_twist_by_hand(payload) == (0.0,) * 6:
                break
    finally:
        driver.close()


def test_rmw_zenoh_key_and_33_byte_attachment(sessions, hub) -> None:
    ros_side = sessions(listen=[hub])
    q = receive(ros_side, "7/**")
    driver = make_driver(cfg_for(hub, flavor="rmw_zenoh", domain_id=7, cmd_vel="cmd_vel", namespace="go2"))
    driver.connect()
    try:
        before = time.time_ns()
        key, payload, attachment = send_until_received(driver, q, 1.0, 0.5)
        key2, _, attachment2 = send_until_received(driver, q, 1.0, 0.5)
    finally:
        driver.close()
    assert key == f"7/go2/cmd_vel/geometry_msgs::msg::dds_::Twist_/{TWIST_HASH}" == key2
    assert decode_twist_by_hand(payload) == (1.0, 0.0, 0.0, 0.0, 0.0, 0.5)
    assert len(attachment) == 33
    seq, stamp, gid = z_deserialize(tuple[Int64, Int64, bytes], zenoh.ZBytes(attachment))  # rmw_zenoh's layout
    seq2, _, gid2 = z_deserialize(tuple[Int64, Int64, bytes], zenoh.ZBytes(attachment2))
    assert len(gid) == 16 and gid == gid2 and int(seq2) > int(seq) >= 1
    assert before - 10**9 <= int(stamp) <= time.time_ns()  # system clock, nanoseconds


def test_topic_keys_for_both_flavours() -> None:
    rmw = dataclasses.replace(Ros2Config(), flavor="rmw_zenoh", namespace="/bot/")
    assert topic_key(rmw, "camera/image", "Image", "*") == "0/bot/camera/image/sensor_msgs::msg::dds_::Image_/*"
    assert topic_key(rmw, "/absolute/cmd_vel", "Twist", "H") == "0/absolute/cmd_vel/geometry_msgs::msg::dds_::Twist_/H"
    assert topic_key(Ros2Config(), "/cmd_vel", "Twist", "H") == "cmd_vel"


def wait_frame(driver: Ros2Driver, publish, ready) -> dict:
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        publish()
        frame = driver.read()
        if ready(frame):
            return frame
        time.sleep(0.05)
    raise AssertionError(f"no frame within 5 s (worker error: {driver._worker.error!r})")


def test_raw_image_and_aligned_depth_become_the_nav_frame(sessions, hub) -> None:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    depth_mm = rng.integers(300, 12000, (120, 160), dtype=np.uint16)
    camera = sessions(listen=[hub])
    driver = make_driver(cfg_for(hub, image="camera/color/image_raw", image_type="Image"))
    driver.connect()
    colour_msg = ros_image_bytes(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), "bgr8")
    depth_msg = ros_image_bytes(depth_mm, "16UC1")
    try:
        frame = wait_frame(driver, lambda: (camera.put("camera/aligned_depth_to_color/image_raw", depth_msg),
                                            camera.put("camera/color/image_raw", colour_msg)),
                           lambda f: f["rgb"].any() and f["depth"].any())
    finally:
        driver.close()
    expected_rgb = cv2.resize(rgb, (84, 84), interpolation=cv2.INTER_AREA)
    expected_depth = np.clip(cv2.resize(depth_mm.astype(np.float32) / 1000, (84, 84),
                                        interpolation=cv2.INTER_NEAREST), 0, 10)
    np.testing.assert_array_equal(frame["rgb"], expected_rgb)  # RGB order restored from bgr8
    np.testing.assert_allclose(frame["depth"], expected_depth, atol=1e-6)
    obs_slice = encode_frame("nav", frame)  # and it is a valid observation slice
    assert obs_slice.shape == (84, 84, 4) and obs_slice.dtype == np.uint8


def test_compressed_image_becomes_the_follow_box(sessions, hub) -> None:
    data = pytest.importorskip("skimage.data")
    photo = cv2.resize(data.astronaut(), None, fx=0.6, fy=0.6, interpolation=cv2.INTER_AREA)
    view = np.full((360, 640, 3), 128, np.uint8)
    view[:photo.shape[0], 120:120 + photo.shape[1]] = photo
    ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(view, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    camera = sessions(listen=[hub])
    driver = make_driver(cfg_for(hub, task="follow", image="cam/compressed", image_type="CompressedImage"))
    driver.connect()
    try:
        frame = wait_frame(driver, lambda: camera.put("cam/compressed", ros_compressed_bytes(jpeg.tobytes())),
                           lambda f: f["box"][4] == 1.0)
    finally:
        driver.close()
    cx, cy, _, h, _ = frame["box"]
    assert 120 / 640 < cx < (120 + 0.72 * photo.shape[1]) / 640 and 0.2 < cy < 0.9 and h > 0.3
    assert encode_frame("follow", frame)[4] == 1.0


def test_cdr_roundtrip_and_bounds() -> None:
    img = cdr.Image(cdr.Header(3, 4, "f"), 2, 3, "rgb8", 0, 9, bytes(range(18)))
    back = cdr.decode_image(cdr.encode_image(img))
    assert (back.height, back.width, back.encoding, back.step, bytes(back.data)) == (2, 3, "rgb8", 9, bytes(range(18)))
    with pytest.raises(cdr.CdrError):
        cdr.decode_image(cdr.encode_image(img)[:-5])
    with pytest.raises(cdr.CdrError):
        cdr.decode_twist(b"\x00\x01\x00\x00" + b"\0" * 10)


def test_no_image_within_the_timeout_is_a_clear_error(sessions, hub) -> None:
    sessions(listen=[hub])
    driver = make_driver(cfg_for(hub, first_frame_timeout_s=0.3))
    from pvp4real.actor.driver import DriverUnavailableError

    with pytest.raises(DriverUnavailableError, match="no image on Zenoh key 'camera/color/image_raw/compressed'"):
        driver.connect()


@pytest.mark.slow
def test_actor_drives_a_ros2_robot_end_to_end(sessions, hub) -> None:
    """`pvp4real actor --driver ros2` in its own process: camera frames in, one Twist per tick out, zero at exit."""
    import subprocess
    import sys
    import threading

    robot = sessions(listen=[hub])
    twists: list[tuple[float, ...]] = []
    robot.declare_subscriber("cmd_vel", lambda s: twists.append(decode_twist_by_hand(s.payload.to_bytes())))
    _, jpeg = cv2.imencode(".jpg", np.full((360, 640, 3), 128, np.uint8))
    frame = ros_compressed_bytes(jpeg.tobytes())
    done = threading.Event()

    def camera() -> None:
        while not done.wait(0.05):
            robot.put("camera/color/image_raw/compressed", frame)

    publisher = threading.Thread(target=camera, daemon=True)
    publisher.start()
    try:
        run = subprocess.run([sys.executable, "-m", "pvp4real.common.cli", "actor", "--driver", "ros2", "--task",
                              "follow", "--ros2.connect", hub, "--max-steps", "10", "--listen", "tcp/127.0.0.1:0",
                              "--unattended"],  # no teleop here: the policy drives alone
                             capture_output=True, text=True, timeout=120)
    finally:
        done.set()
        publisher.join()
    assert run.returncode == 0, run.stderr[-2000:]
    assert len(twists) >= 10
    assert all(t[1:5] == (0.0, 0.0, 0.0, 0.0) for t in twists)  # only linear.x and angular.z are ever set
    assert twists[-1] == (0.0,) * 6  # the robot is left stopped
