"""Config dataclasses: one per process, loadable from TOML, overridable on the command line.

Every field is declared with `option(default, "one-line doc")`; the doc becomes the flag's help.
A nested dataclass field is a TOML table and a flag prefix (`[net]` / `--net.connect`).
`parse(ActorConfig, argv)` reads `--config FILE.toml` first, then applies the other flags; any bad
value raises `ConfigError` naming the field.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import types
import typing
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal, TypeVar

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

T = TypeVar("T")


class ConfigError(ValueError):
    """A config value is unknown, of the wrong type or out of range; the message names the field."""


def option(default: Any, doc: str, **kwargs: Any) -> Any:
    """A config field with its one-line doc; a list or dataclass default is copied per instance."""
    meta = {"doc": doc}
    if isinstance(default, list | dict):
        return dataclasses.field(default_factory=lambda: type(default)(default), metadata=meta, **kwargs)
    if dataclasses.is_dataclass(default):
        return dataclasses.field(default_factory=lambda: dataclasses.replace(default), metadata=meta, **kwargs)
    return dataclasses.field(default=default, metadata=meta, **kwargs)


@dataclasses.dataclass
class NetConfig:
    """How a process joins the Zenoh network (every process config extends it)."""

    mode: Literal["peer", "client", "router"] = option("peer", "Zenoh mode of this process")
    connect: list[str] = option([], "endpoints to connect to, e.g. tcp/192.168.1.10:7447")
    listen: list[str] = option([], "endpoints to listen on (empty: peer/router listen on tcp/127.0.0.1:0)")
    multicast_scouting: bool = option(False, "discover peers by UDP multicast (off: explicit endpoints)")
    lease_ms: int = option(1000, "transport lease; a frozen peer's liveliness vanishes after about this")
    zenoh_config: str = option("", "a Zenoh JSON5 config file applied before the fields above (TLS, ACL)")

    def validate(self) -> None:
        if self.lease_ms < 100:
            raise ConfigError(f"lease_ms: must be >= 100, got {self.lease_ms}")
        if self.mode == "client" and not self.connect:
            raise ConfigError("connect: a client needs at least one endpoint to connect to")


def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _is_optional(tp: Any) -> tuple[bool, Any]:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return True, args[0]
    return False, tp


def coerce(name: str, tp: Any, value: Any) -> Any:
    """Checks (and for CLI strings, converts) `value` against the annotated type `tp`."""
    optional, tp = _is_optional(tp)
    if value is None and optional:
        return None
    origin = typing.get_origin(tp)
    if origin is Literal:
        choices = typing.get_args(tp)
        if value not in choices:
            raise ConfigError(f"{name}: must be one of {', '.join(map(repr, choices))}, got {value!r}")
        return value
    if origin is list:
        (item,) = typing.get_args(tp)
        if isinstance(value, str):
            value = [v for v in value.split(",") if v]
        if not isinstance(value, list):
            raise ConfigError(f"{name}: expected a list, got {value!r}")
        return [coerce(f"{name}[{i}]", item, v) for i, v in enumerate(value)]
    return _coerce_scalar(name, tp, value)


def _coerce_scalar(name: str, tp: Any, value: Any) -> Any:
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{name}: expected true or false, got {value!r}")
    if tp in (int, float):
        if isinstance(value, str):
            try:
                value = tp(value)
            except ValueError:
                raise ConfigError(f"{name}: expected {tp.__name__}, got {value!r}") from None
        if isinstance(value, bool) or not isinstance(value, int | float) or (tp is int and value != int(value)):
            raise ConfigError(f"{name}: expected {tp.__name__}, got {value!r}")
        return tp(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{name}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{name}: unsupported config type {tp!r}")


def from_dict(cls: type[T], data: dict[str, Any], prefix: str = "") -> T:
    """Builds `cls` from a (TOML) mapping, rejecting unknown keys and wrong types."""
    hints = _field_types(cls)
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{prefix}{unknown[0]}: unknown option (known: {', '.join(sorted(names))})")
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        tp = hints[key]
        if dataclasses.is_dataclass(tp):
            if not isinstance(value, dict):
                raise ConfigError(f"{prefix}{key}: expected a table")
            kwargs[key] = from_dict(tp, value, f"{prefix}{key}.")
        else:
            kwargs[key] = coerce(prefix + key, tp, value)
    cfg = cls(**kwargs)
    validate(cfg)
    return cfg


def validate(cfg: Any) -> None:
    """Runs `validate()` of the config and of its nested sections."""
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            validate(value)
    if hasattr(cfg, "validate"):
        cfg.validate()


def to_dict(cfg: Any) -> dict[str, Any]:
    """The config as a TOML-ready mapping (written into every run folder)."""
    return dataclasses.asdict(cfg)


def to_toml(cfg: Any) -> str:
    """A small TOML writer for configs (flat fields first, then one table per nested section)."""
    return _toml_table(to_dict(cfg), "")


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(value)


def _toml_table(data: dict[str, Any], prefix: str) -> str:
    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items() if v is not None and not isinstance(v, dict)]
    text = "\n".join(lines) + ("\n" if lines else "")
    for key, value in data.items():
        if isinstance(value, dict):
            text += f"\n[{prefix}{key}]\n" + _toml_table(value, f"{prefix}{key}.")
    return text


def _flag_help(f: dataclasses.Field, cfg: Any) -> str:
    return f"{f.metadata.get('doc', '')} (default: {getattr(cfg, f.name)!r})"


def _add_flags(parser: argparse.ArgumentParser, cls: type, defaults: Any, prefix: str = "") -> None:
    hints = _field_types(cls)
    for f in dataclasses.fields(cls):
        tp, dest = hints[f.name], prefix + f.name
        if dataclasses.is_dataclass(tp):
            _add_flags(parser, tp, getattr(defaults, f.name), dest + ".")
            continue
        flag = "--" + dest.replace("_", "-")
        kind = _is_optional(tp)[1]
        if kind is bool:
            parser.add_argument(flag, dest=dest, action=argparse.BooleanOptionalAction, default=None,
                                help=_flag_help(f, defaults))
        else:
            parser.add_argument(flag, dest=dest, default=None, metavar=f.name.upper(),
                                help=_flag_help(f, defaults))


def _set_path(data: dict[str, Any], dotted: str, value: Any) -> None:
    *tables, leaf = dotted.split(".")
    for table in tables:
        data = data.setdefault(table, {})
    data[leaf] = value


def parse(cls: type[T], argv: Sequence[str] | None = None, prog: str | None = None) -> T:
    """`--config FILE.toml` then `--field value` flags → a validated `cls`; `--help` lists every field."""
    parser = argparse.ArgumentParser(prog=prog, description=(cls.__doc__ or "").strip().splitlines()[0])
    parser.add_argument("--config", type=Path, default=None, help="TOML file with this process's options")
    _add_flags(parser, cls, cls())
    args = parser.parse_args(sys.argv[1:] if argv is None else list(argv))
    data: dict[str, Any] = {}
    if args.config is not None:
        try:
            data = tomllib.loads(args.config.read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"--config {args.config}: {exc}") from None
    for dest, value in vars(args).items():
        if dest != "config" and value is not None:
            _set_path(data, dest, value)
    return from_dict(cls, data)


def parse_or_exit(cls: type[T], argv: Sequence[str] | None = None, prog: str | None = None) -> T:
    """`parse`, printing a ConfigError as one clear line and exiting 2 (for entry points)."""
    try:
        return parse(cls, argv, prog)
    except ConfigError as exc:
        print(f"{prog or 'pvp4real'}: config error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


# ---------------------------------------------------------------------------------------------------
# One dataclass per process. Parts read their own; the fields are the contract of design.md §9.


@dataclasses.dataclass
class CameraConfig:
    """A camera on the robot (`[camera]`): where frames come from for drivers without their own images."""

    kind: Literal["none", "opencv", "realsense"] = option("none", "none, opencv (VideoCapture) or realsense (D435i)")
    device: str = option("0", "opencv: device index or path/URL; realsense: serial number (empty: the first one)")
    width: int = option(1280, "capture width (the paper: 1280x720 at 30 fps)")
    height: int = option(720, "capture height")
    fps: int = option(30, "capture rate")
    detector: str = option("hog+face", "follow task: person detector (hog, face, hog+face) making the box")
    detect_width: int = option(640, "follow task: frames are resized to this width before detection")

    def validate(self) -> None:
        if self.width < 16 or self.height < 16 or self.fps < 1:
            raise ConfigError(f"camera: width/height >= 16 and fps >= 1, got {self.width}x{self.height}@{self.fps}")
        if self.detect_width < 64:
            raise ConfigError(f"camera.detect_width: must be >= 64, got {self.detect_width}")


TWIST_HASH = "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"


@dataclasses.dataclass
class Ros2Config:
    """ROS 2 over Zenoh (`[ros2]`), no ROS install: zenoh-bridge-ros2dds or rmw_zenoh on the robot."""

    flavor: Literal["bridge", "rmw_zenoh"] = option("bridge", "bridge: zenoh-bridge-ros2dds keys; rmw_zenoh: its keys")
    namespace: str = option("", "ROS namespace of the robot's topics, e.g. robot1 (empty: none)")
    domain_id: int = option(0, "rmw_zenoh only: ROS_DOMAIN_ID, the first chunk of every key")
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
    max_linear_mps: float = option(0.5, "linear velocity at throttle 1")
    max_angular_rps: float = option(1.0, "angular velocity at steer 1")

    def validate(self) -> None:
        if self.domain_id < 0 or self.max_linear_mps <= 0 or self.max_angular_rps <= 0:
            raise ConfigError("ros2: domain_id >= 0 and positive max_linear_mps/max_angular_rps required")
        if not self.cmd_vel.strip("/") or not self.image.strip("/"):
            raise ConfigError("ros2: cmd_vel and image topics must be set")


@dataclasses.dataclass
class Go2Config:
    """Unitree Go2 through unitree-sdk2 (`[go2]`)."""

    interface: str = option("eth0", "network interface wired to the Go2 (DDS runs over it)")
    domain_id: int = option(0, "DDS domain of the Go2")
    camera: Literal["go2", "config"] = option("go2", "go2: the dog's front camera (VideoClient); config: [camera]")
    max_linear_mps: float = option(0.8, "linear velocity at throttle 1 (sport mode Move)")
    max_angular_rps: float = option(1.2, "angular velocity at steer 1")

    def validate(self) -> None:
        if self.max_linear_mps <= 0 or self.max_angular_rps <= 0:
            raise ConfigError("go2: max_linear_mps and max_angular_rps must be > 0")


@dataclasses.dataclass
class FakeConfig:
    """The fake robot (`[fake]`): what its base does by itself."""

    command_timeout_s: float = option(0.5, "the base stops by itself after this long without a command (0: never, "
                                           "keeps the last one)")

    def validate(self) -> None:
        if self.command_timeout_s < 0:
            raise ConfigError(f"fake.command_timeout_s: must be >= 0, got {self.command_timeout_s}")


@dataclasses.dataclass
class ActorConfig(NetConfig):
    """pvp4real actor: drives the robot at 5 Hz with the newest policy and streams every step."""

    robot: str = option("robot0", "robot id: the key subtree pvp4real/robot/<id>/...")
    policy: str = option("default", "policy name whose weights this robot follows")
    driver: str = option("fake", "robot driver: fake, ros2, go2, ...")
    task: Literal["nav", "follow"] = option("follow", "task: nav (RGB-D camera) or follow (person box)")
    embodiment: Literal["coco", "go2"] = option("coco", "fake robot's embodiment profile")
    rate_hz: float = option(5.0, "control rate")
    speedup: float = option(1.0, "fake robot only: run the clock this many times faster than real time")
    takeover_deadline_s: float = option(0.3, "a Takeover older than this (actor's clock) no longer counts")
    seed: int = option(0, "seed of the fake world and of the random initial policy")
    max_steps: int = option(0, "stop after this many ticks (0: run until interrupted)")
    spool_dir: str = option("", "where Steps wait while no learner listens (empty: a temp folder)")
    spool_max_mb: int = option(512, "bound of the on-disk spool; the oldest Steps go first past it")
    jpeg_quality: int = option(90, "JPEG quality of the RGB frame in each Step")
    record: str = option("", "MCAP file recording what this process sends and receives (empty: none)")
    stats_file: str = option("", "write counters and timings as JSON here at exit (tests, benchmarks)")
    wait_learner_s: float = option(0.0, "before the first tick, wait up to this long for a learner (0: don't)")
    realtime_priority: int = option(0, "SCHED_FIFO priority of the control loop and the guard process (0: normal; "
                                       "Linux, needs CAP_SYS_NICE)")
    unattended: bool = option(False, "let the policy drive with no teleop alive (default: no motion without a "
                                     "person; logs a warning)")
    fake: FakeConfig = option(FakeConfig(), "fake robot's base: its own command timeout")
    camera: CameraConfig = option(CameraConfig(), "camera of real-robot drivers")
    ros2: Ros2Config = option(Ros2Config(), "ros2 driver: topics, namespace, type hashes")
    go2: Go2Config = option(Go2Config(), "go2 driver: network interface and limits")

    def validate(self) -> None:
        super().validate()
        if not 0.5 <= self.rate_hz <= 100:
            raise ConfigError(f"rate_hz: must be in [0.5, 100], got {self.rate_hz}")
        if self.speedup < 1:
            raise ConfigError(f"speedup: must be >= 1, got {self.speedup}")
        if not 0.01 <= self.takeover_deadline_s <= 5:
            raise ConfigError(f"takeover_deadline_s: must be in [0.01, 5], got {self.takeover_deadline_s}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ConfigError(f"jpeg_quality: must be in [1, 100], got {self.jpeg_quality}")


@dataclasses.dataclass
class LearnerConfig(NetConfig):
    """pvp4real learner: trains PVP4Real continuously from the robots' Steps and publishes weights."""

    policy: str = option("default", "policy name: weights go to pvp4real/policy/<name>/weights")
    task: Literal["nav", "follow"] = option("follow", "task the robots run (fixes the observation space)")
    variant: Literal["pvp4real", "pvp", "bc"] = option("pvp4real", "learning method")
    device: str = option("auto", "torch device: auto, cpu, cuda")
    batch_size: int = option(1024, "minibatch size N (half from each buffer)")
    learning_rate: float = option(1e-4, "Adam learning rate of policy and critic")
    gamma: float = option(0.99, "discount of the reward-free TD target")
    tau: float = option(0.05, "Polyak coefficient of the target networks")
    proxy_value: float = option(1.0, "B: proxy value of human (+B) and intervened novice (-B) actions")
    bc_weight: float = option(1.0, "lambda_BC: weight of behaviour cloning on intervened samples")
    utd: float = option(1.0, "updates per received transition (at least one per step)")
    publish_every_updates: int = option(10, "publish weights after this many updates ...")
    publish_every_s: float = option(1.0, "... or after this many seconds, whichever first")
    checkpoint_every_steps: int = option(500, "write an atomic checkpoint every this many transitions")
    buffer_size: int = option(100_000, "capacity of each replay buffer")
    run_dir: str = option("", "run folder (empty: runs/<time>-<task>)")
    resume: bool = option(False, "rebuild from the run folder's last checkpoint and MCAP record")
    seed: int = option(0, "seed of networks and sampling")

    def validate(self) -> None:
        super().validate()
        if self.batch_size < 2:
            raise ConfigError(f"batch_size: must be >= 2, got {self.batch_size}")
        if self.utd < 1:
            raise ConfigError(f"utd: at least one update per received step, got {self.utd}")
        if not 0 < self.tau <= 1:
            raise ConfigError(f"tau: must be in (0, 1], got {self.tau}")
        if not 0 <= self.gamma < 1:
            raise ConfigError(f"gamma: must be in [0, 1), got {self.gamma}")


SDL_BUTTONS = ("a", "b", "x", "y", "back", "guide", "start", "leftstick", "rightstick", "leftshoulder",
               "rightshoulder", "dpup", "dpdown", "dpleft", "dpright")
SDL_AXES = ("leftx", "lefty", "rightx", "righty", "lefttrigger", "righttrigger")


@dataclasses.dataclass
class GamepadConfig:
    """[gamepad]: buttons and axes by SDL GameController name (Xbox, PlayStation, 8BitDo alike) and stick shaping.

    The shaping (deadzone, expo, scales, inversion, silent_s) also applies to the `joystick` device."""

    deadman: str = option("rightshoulder", "hold this button to take over (SDL name: a, b, x, y, leftshoulder, ...)")
    estop: str = option("b", "press to latch the e-stop: the robot stops and stays stopped until cleared")
    clear: str = option("start", "press to clear a latched e-stop")
    linear_axis: str = option("lefty", "axis driving linear velocity (leftx, lefty, rightx, righty, ...trigger)")
    angular_axis: str = option("rightx", "axis driving angular velocity")
    invert_linear: bool = option(True, "sticks read negative when pushed up: invert so up drives forward")
    invert_angular: bool = option(True, "sticks read positive to the right: invert so right turns clockwise")
    deadzone: float = option(0.1, "stick travel (0-1) read as zero; the rest is rescaled to start from 0")
    expo: float = option(0.3, "expo curve: 0 linear, 1 cubic (finer control near the centre)")
    linear_scale: float = option(1.0, "full stick gives this normalised linear action")
    angular_scale: float = option(1.0, "full stick gives this normalised angular action")
    silent_s: float = option(0.0, "a device silent this long counts as released (0: off; a pad held still is silent)")
    index: int = option(0, "which controller, when several are plugged in")

    def validate(self) -> None:
        for name in ("deadman", "estop", "clear"):
            if getattr(self, name) not in SDL_BUTTONS:
                raise ConfigError(f"gamepad.{name}: {getattr(self, name)!r} is not an SDL button "
                                  f"({', '.join(SDL_BUTTONS)})")
        for name in ("linear_axis", "angular_axis"):
            if getattr(self, name) not in SDL_AXES:
                raise ConfigError(f"gamepad.{name}: {getattr(self, name)!r} is not an SDL axis ({', '.join(SDL_AXES)})")
        if not 0 <= self.deadzone < 0.95:
            raise ConfigError(f"gamepad.deadzone: must be in [0, 0.95), got {self.deadzone}")
        if not 0 <= self.expo <= 1:
            raise ConfigError(f"gamepad.expo: must be in [0, 1], got {self.expo}")
        if not (0 < self.linear_scale <= 1 and 0 < self.angular_scale <= 1):
            raise ConfigError("gamepad.linear_scale/angular_scale: must be in (0, 1]")
        if self.silent_s < 0:
            raise ConfigError(f"gamepad.silent_s: must be >= 0, got {self.silent_s}")


@dataclasses.dataclass
class JoystickConfig:
    """[joystick]: the Linux /dev/input/js* fallback, by button and axis number (Xbox layout by default)."""

    path: str = option("/dev/input/js0", "joystick device file (a FIFO of js_event records works too)")
    deadman: int = option(5, "deadman button number (5: right bumper on Xbox and PlayStation pads)")
    estop: int = option(1, "e-stop button number (1: B / circle)")
    clear: int = option(7, "clear button number (7: Xbox start; PlayStation options is 9)")
    linear_axis: int = option(1, "axis number of linear velocity (1: left stick Y)")
    angular_axis: int = option(3, "axis number of angular velocity (3: right stick X)")

    def validate(self) -> None:
        for name in ("deadman", "estop", "clear", "linear_axis", "angular_axis"):
            if not 0 <= getattr(self, name) < 256:
                raise ConfigError(f"joystick.{name}: must be in [0, 255], got {getattr(self, name)}")


@dataclasses.dataclass
class KeyboardConfig:
    """[keyboard]: a terminal; hold w/a/s/d (or arrows) to drive, space latches the e-stop, c clears it."""

    linear: float = option(0.5, "normalised linear action while w/s is held")
    angular: float = option(0.5, "normalised angular action while a/d is held")
    first_repeat_s: float = option(0.7, "a key counts as held this long after its press (the terminal's repeat delay)")
    release_s: float = option(0.15, "... and this long after each repeat: no repeat within it is a release")

    def validate(self) -> None:
        if not (0 < self.linear <= 1 and 0 < self.angular <= 1):
            raise ConfigError("keyboard.linear/angular: must be in (0, 1]")
        if not 0 < self.release_s <= self.first_repeat_s:
            raise ConfigError("keyboard.release_s: must be > 0 and <= first_repeat_s")


@dataclasses.dataclass
class TeleopConfig(NetConfig):
    """pvp4real teleop: turns an input device (or the simulated human) into Takeover messages."""

    robot: str = option("robot0", "robot id to take over")
    teleop_id: str = option("", "this teleop's identity in Takeovers and its liveliness token (empty: "
                                "<hostname>-<pid>-<4 hex>)")
    device: str = option("keyboard", "input device: gamepad, joystick, keyboard, simulated")
    rate_hz: float = option(20.0, "Takeover messages per second (>= 20 while running)")
    dry_run: bool = option(False, "print what would be sent instead of publishing it")
    sigma_steer: float = option(0.14, "simulated human: expert's std on steering (normalised)")
    sigma_throttle: float = option(0.46, "simulated human: expert's std on throttle (normalised)")
    epsilon: float = option(0.05, "simulated human: take over when the novice action's density < this")
    record: str = option("", "MCAP file recording what this process sends and receives (empty: none)")
    gamepad: GamepadConfig = option(GamepadConfig(), "gamepad mapping and stick shaping")
    joystick: JoystickConfig = option(JoystickConfig(), "Linux joystick device and its button/axis numbers")
    keyboard: KeyboardConfig = option(KeyboardConfig(), "terminal keyboard driving")

    def validate(self) -> None:
        super().validate()
        if self.rate_hz < 20:
            raise ConfigError(f"rate_hz: the actor's deadline needs >= 20 Hz, got {self.rate_hz}")
        if self.teleop_id and (len(self.teleop_id) > 64 or any(c in self.teleop_id for c in "/*$?#@ ")):
            raise ConfigError(f"teleop_id: at most 64 characters, without '/', '*', '$', '?', '#', '@' or spaces, "
                              f"got {self.teleop_id!r}")
        if self.sigma_steer <= 0 or self.sigma_throttle <= 0:
            raise ConfigError("sigma_steer/sigma_throttle: must be > 0")
