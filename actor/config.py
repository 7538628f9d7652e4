"""The actor's config: `ActorConfig` with its driver sections `[fake]`, `[camera]`, `[ros2]`, `[go2]`.

The driver sections live here, not beside each driver: the drivers read `ActorConfig`, so a section beside its
driver would make each driver and this module import each other; and reading a config must not import a
driver's camera, ROS or SDK code.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

from pvp4real.common.config import ConfigError, NetConfig, Section, check_id, option


@dataclasses.dataclass
class CameraConfig(Section):
    """A camera on the robot (`[camera]`): where frames come from for drivers without their own images."""

    kind: Literal["none", "opencv", "realsense"] = option("none", "none, opencv (VideoCapture) or realsense (D435i)")
    device: str = option("0", "opencv: device index or path/URL; realsense: serial number (empty: the first one)")
    width: int = option(1280, "capture width (the paper: 1280x720 at 30 fps)", ge=16)
    height: int = option(720, "capture height", ge=16)
    fps: int = option(30, "capture rate", ge=1)
    detector: str = option("hog+face", "follow task: person detector (hog, face, hog+face) making the box")
    detect_width: int = option(640, "follow task: frames are resized to this width before detection", ge=64)


TWIST_HASH = "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"


@dataclasses.dataclass
class Ros2Config(Section):
    """ROS 2 over Zenoh (`[ros2]`), no ROS install: zenoh-bridge-ros2dds or rmw_zenoh on the robot."""

    flavor: Literal["bridge", "rmw_zenoh"] = option("bridge", "bridge: zenoh-bridge-ros2dds keys; rmw_zenoh: its keys")
    namespace: str = option("", "ROS namespace of the robot's topics, e.g. robot1 (empty: none)")
    domain_id: int = option(0, "rmw_zenoh only: ROS_DOMAIN_ID, the first chunk of every key", ge=0)
    cmd_vel: str = option("cmd_vel", "geometry_msgs/Twist topic the robot obeys")
    image: str = option("camera/color/image_raw/compressed", "colour image topic")
    image_type: Literal["CompressedImage", "Image"] = option("CompressedImage", "message type of the colour topic")
    depth: str = option("camera/aligned_depth_to_color/image_raw", "depth aligned to colour (empty: none)")
    depth_type: Literal["Image", "CompressedImage"] = option("Image", "message type of the depth topic")
    twist_hash: str = option(TWIST_HASH, "rmw_zenoh only: type hash of geometry_msgs/Twist (your distro's)")
    image_hash: str = option("*", "rmw_zenoh only: type hash of the colour topic (* accepts any)")
    depth_hash: str = option("*", "rmw_zenoh only: type hash of the depth topic (* accepts any)")
    connect: list[str] = option([], "endpoints of the robot's bridge/router (empty: use the actor's session)")
    first_frame_timeout_s: float = option(5.0, "connect() waits this long for the first image (0: don't wait)")
    max_linear_mps: float = option(0.5, "linear velocity at throttle 1", gt=0)
    max_angular_rps: float = option(1.0, "angular velocity at steer 1", gt=0)

    def rules(self) -> None:
        for name in ("cmd_vel", "image"):
            if not getattr(self, name).strip("/"):
                raise ConfigError(f"ros2.{name}: the topic must be set")


@dataclasses.dataclass
class Go2Config(Section):
    """Unitree Go2 through unitree-sdk2 (`[go2]`)."""

    interface: str = option("eth0", "network interface wired to the Go2 (DDS runs over it)")
    domain_id: int = option(0, "DDS domain of the Go2")
    camera: Literal["go2", "config"] = option("go2", "go2: the dog's front camera (VideoClient); config: [camera]")
    max_linear_mps: float = option(0.8, "linear velocity at throttle 1 (sport mode Move)", gt=0)
    max_angular_rps: float = option(1.2, "angular velocity at steer 1", gt=0)


@dataclasses.dataclass
class FakeConfig(Section):
    """The fake robot (`[fake]`): what its base does by itself."""

    command_timeout_s: float = option(0.5, "the base stops by itself after this long without a command (0: never, "
                                           "keeps the last one)", ge=0)


@dataclasses.dataclass
class ActorConfig(NetConfig):
    """pvp4real actor: drives the robot at 5 Hz with the newest policy and streams every step."""

    robot: str = option("robot0", "robot id: the key subtree pvp4real/robot/<id>/...")
    policy: str = option("default", "policy name whose weights this robot follows")
    driver: Literal["fake", "ros2", "go2"] = option("fake", "robot driver: fake (simulated), ros2 (over Zenoh), go2")
    task: Literal["nav", "follow"] = option("follow", "task: nav (RGB-D camera) or follow (person box)")
    embodiment: Literal["coco", "go2"] = option("coco", "fake robot's embodiment profile")
    rate_hz: float = option(5.0, "control rate", ge=0.5, le=100)
    speedup: float = option(1.0, "fake robot only: run the clock this many times faster than real time", ge=1)
    takeover_deadline_s: float = option(0.3, "a Takeover older than this (actor's clock) does not count",
                                        ge=0.01, le=5)
    seed: int = option(0, "seed of the fake world and of the random initial policy", ge=0)
    max_steps: int = option(0, "stop after this many ticks (0: run until interrupted)", ge=0)
    spool_dir: str = option("", "durable Step spool, kept until the learner acks "
                                "(empty: $XDG_STATE_HOME/pvp4real/spool/<robot>)")
    spool_max_mb: int = option(512, "spool bound: past it the oldest never-sent novice Steps go first, "
                                    "human ones last", ge=1)
    jpeg_quality: int = option(90, "JPEG quality of the RGB frame in each Step", ge=1, le=100)
    record: str = option("", "MCAP file recording what this process sends and receives (empty: none)")
    stats_file: str = option("", "write counters and timings as JSON here at exit (tests, benchmarks)")
    wait_learner_s: float = option(0.0, "before the first tick, wait up to this long for a learner (0: don't)", ge=0)
    realtime_priority: int = option(0, "SCHED_FIFO priority of the control loop and the guard process (0: normal; "
                                       "Linux, needs CAP_SYS_NICE)", ge=0, le=99)
    unattended: bool = option(False, "let the policy drive with no teleop alive (default: no motion without a "
                                     "person; logs a warning)")
    paced: bool = option(False, "fake robot only: the world waits for the learner (its Trained marks) and for the "
                                "simulated human before each tick, so a run does not depend on the machine's load")
    pace_lag: int = option(1, "Steps the robot may be ahead of the learner's training when paced (1: none untrained)",
                           ge=1)
    pace_timeout_s: float = option(120.0, "paced: end the run with an error after waiting this long for a Trained "
                                          "mark", ge=0.1)
    pace_human_s: float = option(2.0, "paced: wait at most this long (wall) for the simulated human's answer to "
                                      "the last SimState, then go on (counted: human_late)", ge=0)
    weights: str = option("", "start with this saved policy: a run folder, a checkpoint set's folder or a "
                              "policy.weights file (empty: random until a learner's weights arrive)")
    frozen: bool = option(False, "keep the --weights policy whatever weights the network offers (no learner needed)")
    fake: FakeConfig = option(FakeConfig(), "fake robot's base: its own command timeout")
    camera: CameraConfig = option(CameraConfig(), "camera of real-robot drivers")
    ros2: Ros2Config = option(Ros2Config(), "ros2 driver: topics, namespace, type hashes")
    go2: Go2Config = option(Go2Config(), "go2 driver: network interface and limits")

    def rules(self) -> None:
        super().rules()
        self.check_reachable_peer("actor")
        check_id("robot", self.robot)
        check_id("policy", self.policy)
        if self.paced and self.driver != "fake":
            raise ConfigError(f"paced: only the fake robot can wait for the learner, not --driver {self.driver}")
        if self.frozen and not self.weights:
            raise ConfigError("frozen: needs the policy to keep: add --weights RUN_FOLDER (or its policy.weights)")
        if self.frozen and self.paced:
            raise ConfigError("paced: waits for a learner's weights, which a --frozen actor never takes")
