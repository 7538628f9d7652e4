"""The command side of each driver, built inside the guard process from a `CommandSpec`.

A driver is split in two: its sensor side (`RobotDriver.read`, in the actor) and its command side here,
which the guard builds from `driver.command_spec()` and alone drives. Light imports only (no OpenCV, no
torch): `fake` writes the motor register in shared memory, `ros2` publishes `geometry_msgs/Twist` in CDR
over Zenoh, `go2` calls the sport client of Unitree's SDK (imported when built).

What each base does by itself when commands stop: the fake base stops after
`[fake] command_timeout_s` (0.5 s) without a command; a Go2 in sport mode stops a `Move` by its own
timeout (the SDK's Move is a velocity held for about 1 s unless re-sent: check your firmware); a ROS 2
base depends on its base driver (many have a cmd_vel timeout, e.g. 0.5 s; some keep the last Twist).
The guard re-sends the current command every 0.1 s, so none of these fires while it runs.
"""

from __future__ import annotations

import struct
import threading
import time
import uuid
from dataclasses import dataclass
from typing import Any

from pvp4real.actor.config import Go2Config, Ros2Config
from pvp4real.common.config import NetConfig

DDS_TYPES = {
    "Twist": "geometry_msgs::msg::dds_::Twist_",
    "Image": "sensor_msgs::msg::dds_::Image_",
    "CompressedImage": "sensor_msgs::msg::dds_::CompressedImage_",
}
GID_SIZE = 16
CDR_LE = b"\x00\x01\x00\x00"  # CDR encapsulation header: little-endian plain CDR


@dataclass(frozen=True)
class CommandSpec:
    """Everything the guard needs to build a driver's command side (picklable: it crosses a spawn)."""

    kind: str  # fake | ros2 | go2
    linear_fwd: float  # m/s at throttle +1
    linear_rev: float  # m/s at throttle -1 (as a positive number)
    angular: float  # rad/s at steer +1
    register: str = ""  # fake: the motor register's file
    ros2: Ros2Config | None = None
    go2: Go2Config | None = None


class Commander:
    """Velocity out; `stop()` is zero velocity (the safe state)."""

    def __init__(self, spec: CommandSpec) -> None:
        self.spec = spec

    def velocity(self, action: tuple[float, float]) -> tuple[float, float]:
        throttle, steer = (min(1.0, max(-1.0, float(a))) for a in action)
        linear = throttle * (self.spec.linear_fwd if throttle >= 0 else self.spec.linear_rev)
        return linear, steer * self.spec.angular

    def send_velocity(self, linear_mps: float, angular_rps: float) -> None:
        raise NotImplementedError

    def stop(self) -> None:
        self.send_velocity(0.0, 0.0)

    def close(self) -> None:
        self.stop()


class FakeCommander(Commander):
    """Writes the fake robot's motor register (the simulator reads it when it steps)."""

    def __init__(self, spec: CommandSpec) -> None:
        super().__init__(spec)
        from pvp4real.actor.motor import MotorRegister

        self.register = MotorRegister.attach(spec.register)

    def send_velocity(self, linear_mps: float, angular_rps: float) -> None:
        self.register.write(float(linear_mps), float(angular_rps))

    def close(self) -> None:
        self.stop()
        self.register.close()


# --- ROS 2 ------------------------------------------------------------------------------------------------------

def ros_name(namespace: str, topic: str) -> str:
    """The fully qualified ROS name without its leading slash: `robot1` + `cmd_vel` → `robot1/cmd_vel`."""
    if topic.startswith("/"):
        return topic.strip("/")
    return "/".join(part for part in (namespace.strip("/"), topic.strip("/")) if part)


def topic_key(cfg: Ros2Config, topic: str, type_name: str, type_hash: str) -> str:
    """The Zenoh key expression of a ROS 2 topic for the configured flavour."""
    name = ros_name(cfg.namespace, topic)
    if cfg.flavor == "bridge":
        return name
    return f"{cfg.domain_id}/{name}/{DDS_TYPES[type_name]}/{type_hash}"


def rmw_attachment(sequence_number: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """rmw_zenoh's per-sample attachment (33 bytes)."""
    if len(gid) != GID_SIZE:
        raise ValueError(f"gid must be {GID_SIZE} bytes, got {len(gid)}")
    return struct.pack("<qqB", sequence_number, source_timestamp_ns, GID_SIZE) + gid


def twist_cdr(linear_mps: float, angular_rps: float) -> bytes:
    """A geometry_msgs/Twist with only linear.x and angular.z set, as CDR (same bytes as cdr.encode_twist)."""
    return CDR_LE + struct.pack("<6d", float(linear_mps), 0.0, 0.0, 0.0, 0.0, float(angular_rps))


class CmdVelPublisher:
    """A ROS 2 cmd_vel publisher on Zenoh (real-time priority, dropped rather than queued), and its puts: with
    rmw_zenoh's attachment (sequence number, source time, this publisher's gid) when that is the flavor."""

    def __init__(self, session: Any, key: str, flavor: str) -> None:
        import zenoh

        self.flavor = flavor
        self._publisher = session.declare_publisher(key, priority=zenoh.Priority.REAL_TIME,
                                                    congestion_control=zenoh.CongestionControl.DROP, express=True)
        self._seq = 0
        self._gid = uuid.uuid4().bytes

    def put(self, payload: bytes) -> None:
        if self.flavor == "rmw_zenoh":
            self._seq += 1
            self._publisher.put(payload, attachment=rmw_attachment(self._seq, time.time_ns(), self._gid))
        else:
            self._publisher.put(payload)

    def undeclare(self) -> None:
        self._publisher.undeclare()


class Ros2Commander(Commander):
    """Twist on cmd_vel over Zenoh (the robot's own bridge/router if `[ros2] connect` is set, else `session`)."""

    def __init__(self, spec: CommandSpec, session: Any) -> None:
        super().__init__(spec)
        from pvp4real.common.transport import open_session

        self.ros = spec.ros2 or Ros2Config()
        self._own = open_session(NetConfig(mode="client", connect=list(self.ros.connect))) if self.ros.connect \
            else None
        key = topic_key(self.ros, self.ros.cmd_vel, "Twist", self.ros.twist_hash)
        self._publisher = CmdVelPublisher(self._own or session, key, self.ros.flavor)

    def send_velocity(self, linear_mps: float, angular_rps: float) -> None:
        self._publisher.put(twist_cdr(linear_mps, angular_rps))

    def close(self) -> None:
        self.stop()
        self._publisher.undeclare()
        if self._own is not None:
            self._own.close()


class Go2Commander(Commander):
    """Sport mode `Move(vx, 0, vyaw)`; zero is `StopMove()` (stand still, balanced)."""

    def __init__(self, spec: CommandSpec) -> None:
        super().__init__(spec)
        from unitree_sdk2py.core.channel import ChannelFactoryInitialize
        from unitree_sdk2py.go2.sport.sport_client import SportClient

        go2 = spec.go2 or Go2Config()
        ChannelFactoryInitialize(go2.domain_id, go2.interface)
        self._sport = SportClient()
        self._sport.SetTimeout(5.0)
        self._sport.Init()
        self._lock = threading.Lock()

    def send_velocity(self, linear_mps: float, angular_rps: float) -> None:
        with self._lock:
            if linear_mps == 0.0 and angular_rps == 0.0:
                self._sport.StopMove()
            else:
                self._sport.Move(float(linear_mps), 0.0, float(angular_rps))


def make_commander(spec: CommandSpec, session: Any = None) -> Commander:
    """The command side named by `spec.kind`."""
    if spec.kind == "fake":
        return FakeCommander(spec)
    if spec.kind == "ros2":
        return Ros2Commander(spec, session)
    if spec.kind == "go2":
        return Go2Commander(spec)
    raise ValueError(f"no command side for driver kind {spec.kind!r}")
