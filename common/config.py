"""Config dataclasses: one per process, loadable from TOML, overridable on the command line.

Every field is declared with `option(default, "one-line doc")`; the doc becomes the flag's help.
A nested dataclass field is a TOML table and a flag prefix (`[net]` / `--net.connect`).
`parse(ActorConfig, argv)` reads `--config FILE.toml` first, then applies the other flags; any bad
value raises `ConfigError` naming the field.
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import json
import re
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


class UserError(Exception):
    """A failure the user caused and can fix (a bad flag, a missing file, a model of another task).

    Its message is one line naming the thing and the fix; `pvp4real` prints it and exits 2, no traceback."""


class ConfigError(UserError, ValueError):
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
    insecure: bool = option(False, "allow a non-loopback endpoint without TLS + mTLS + user/password (warns "
                                   "every minute; anyone on that network can read, drive and train)")

    def validate(self) -> None:
        if self.lease_ms < 100:
            raise ConfigError(f"lease_ms: must be >= 100, got {self.lease_ms}")
        if self.mode == "client" and not self.connect:
            raise ConfigError("connect: a client needs at least one endpoint to connect to (--connect tcp/HOST:7447)")
        for name in ("connect", "listen"):
            for i, endpoint in enumerate(getattr(self, name)):
                check_endpoint(f"{name}[{i}]", endpoint)

    def check_environment(self) -> None:
        """What `validate` cannot see from the text alone: the files named exist (checked before a start)."""
        if not self.zenoh_config:
            return
        if not Path(self.zenoh_config).is_file():
            raise ConfigError(f"zenoh_config: no such file {self.zenoh_config} (make it with deploy/fleet.py, see "
                              "docs/real-robot.md, or pass --zenoh-config FILE)")
        import zenoh

        try:
            zenoh.Config.from_file(self.zenoh_config)
        except zenoh.ZError as exc:
            why = re.sub(r"\s+at\s+\S+?\.rs:\d+\.?", "", " ".join(str(exc).split()))[:200]
            raise ConfigError(f"zenoh_config: {self.zenoh_config} is not a valid Zenoh JSON5 config: {why}") from None


ENDPOINT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "serial", "vsock")
_HOST_PORT = ("tcp", "udp", "tls", "quic", "ws")


def check_endpoint(name: str, endpoint: str) -> None:
    """A Zenoh endpoint `PROTO/ADDRESS` (tcp/udp/tls/quic/ws: `HOST:PORT`), else a ConfigError with an example."""
    proto, _, address = endpoint.partition("/")
    example = "e.g. tcp/192.168.1.10:7447 or tls/laptop.local:7447"
    if proto not in ENDPOINT_PROTOCOLS or not address:
        raise ConfigError(f"{name}: {endpoint!r} is not a Zenoh endpoint PROTO/ADDRESS ({example}; PROTO one of "
                          f"{', '.join(ENDPOINT_PROTOCOLS)})")
    if proto in _HOST_PORT:
        host, _, port = re.split(r"[?#]", address, maxsplit=1)[0].rpartition(":")
        if not host or not port.isdigit() or int(port) > 65535:
            raise ConfigError(f"{name}: {endpoint!r} needs HOST:PORT with a port in 0-65535 ({example})")


def check_id(name: str, value: str) -> None:
    """A robot or policy id is one Zenoh key chunk: no '/', wildcards or spaces."""
    if not value or any(c in "/*$?#@" or c.isspace() for c in value):
        raise ConfigError(f"{name}: {value!r} must be one non-empty word without spaces, '/', '*', '$', '?', '#' "
                          "or '@', e.g. coco1")


def is_loopback(host: str) -> bool:
    """True for localhost and loopback addresses (127.0.0.0/8, ::1)."""
    import ipaddress

    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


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


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: `prog: unknown option --robto (did you mean --robot?); see prog --help`."""

    def error(self, message: str) -> typing.NoReturn:
        hint = self._hint(message) if "unrecognized" in message else ""
        self.exit(2, f"{self.prog}: {message}{hint}; see {self.prog} --help\n")

    def _hint(self, message: str) -> str:
        words = [w for w in message.replace(",", " ").split() if w.startswith("--")]
        known = [s for a in self._actions for s in a.option_strings]
        close = [m for w in words for m in difflib.get_close_matches(w.split("=")[0], known, n=1)]
        return f" (did you mean {close[0]}?)" if close else ""


def _metavar(tp: Any) -> str:
    """The flag's value in --help: its type, or its choices."""
    tp = _is_optional(tp)[1]
    if typing.get_origin(tp) is Literal:
        return "{" + ",".join(map(str, typing.get_args(tp))) + "}"
    if typing.get_origin(tp) is list:
        item = _metavar(typing.get_args(tp)[0])
        return f"{item}[,{item}]"
    return {int: "INT", float: "FLOAT", str: "TEXT"}.get(tp, "VALUE")


def _flag_help(f: dataclasses.Field, cfg: Any, tp: Any) -> str:
    default = getattr(cfg, f.name)
    shown = ",".join(map(str, default)) if isinstance(default, list) else default
    repeat = "; repeatable" if typing.get_origin(_is_optional(tp)[1]) is list else ""
    return f"{f.metadata.get('doc', '')} (default: {shown if shown != '' else 'empty'}{repeat})".replace("%", "%%")


def _group_title(cls: type, prefix: str, doc: str) -> str:
    if prefix:
        return f"[{prefix.rstrip('.')}] {doc}".rstrip()
    return f"{(cls.__doc__ or cls.__name__).strip().splitlines()[0].split(':')[0]} options"


def _add_flags(parser: argparse.ArgumentParser, cls: type, defaults: Any, prefix: str = "", doc: str = "") -> None:
    """One argument group per config section: the process's own fields, the network, each [table]."""
    hints = _field_types(cls)
    own = parser.add_argument_group(_group_title(cls, prefix, doc))
    net = parser.add_argument_group("network (Zenoh)") if not prefix and issubclass(cls, NetConfig) else own
    net_fields = {f.name for f in dataclasses.fields(NetConfig)}
    nested = []
    for f in dataclasses.fields(cls):
        tp, dest = hints[f.name], prefix + f.name
        if dataclasses.is_dataclass(tp):
            nested.append((f, tp, dest))
            continue
        group = net if not prefix and f.name in net_fields else own
        flag = "--" + dest.replace("_", "-")
        if _is_optional(tp)[1] is bool:
            group.add_argument(flag, dest=dest, action=argparse.BooleanOptionalAction, default=None,
                               help=_flag_help(f, defaults, tp))
        else:
            action = "append" if typing.get_origin(_is_optional(tp)[1]) is list else "store"
            metavar = "ENDPOINT[,ENDPOINT]" if f.name in ("connect", "listen") else _metavar(tp)
            group.add_argument(flag, dest=dest, default=None, action=action, metavar=metavar,
                               help=_flag_help(f, defaults, tp))
    for f, tp, dest in nested:
        _add_flags(parser, tp, getattr(defaults, f.name), dest + ".", f.metadata.get("doc", ""))


def _set_path(data: dict[str, Any], dotted: str, value: Any) -> None:
    *tables, leaf = dotted.split(".")
    for table in tables:
        data = data.setdefault(table, {})
    data[leaf] = value


def _cli_value(value: Any) -> Any:
    """A flag's value: a repeated list flag is one list, each occurrence also split at commas."""
    if isinstance(value, list):
        return [v for item in value for v in str(item).split(",") if v]
    return value


def _where(exc: ConfigError, flags: dict[str, str], config: Path | None) -> ConfigError:
    """The error naming what the user typed: the flag (`--max-steps`) or the TOML key and its file."""
    text = str(exc)
    key, sep, rest = text.partition(":")
    base = key.split("[")[0]
    if not sep or " " in key:
        return exc
    if base in flags:
        return ConfigError(f"{flags[base]}{key[len(base):]}:{rest}")
    if config is not None:
        return ConfigError(f"{config}: {key}:{rest}")
    return exc


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"--config {path}: no such file") from None
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"--config {path}: {exc}") from None


def make_parser(cls: type, prog: str | None = None) -> argparse.ArgumentParser:
    """The parser of `cls`: `--config`, `--print-config`, then one group of flags per config section."""
    doc = (cls.__doc__ or "").strip().splitlines()[0]
    parser = _Parser(prog=prog, description=doc, usage="%(prog)s [--config FILE.toml] [options]",
                     formatter_class=argparse.RawDescriptionHelpFormatter,
                     epilog="A flag overrides the same key of --config; list flags repeat or take commas.")
    parser.add_argument("--config", type=Path, default=None, metavar="FILE.toml",
                        help="TOML file with this process's options (keys as the flags, [tables] as the prefixes)")
    parser.add_argument("--print-config", action="store_true", help="print the resolved config as TOML and exit")
    _add_flags(parser, cls, cls())
    return parser


def parse(cls: type[T], argv: Sequence[str] | None = None, prog: str | None = None, check: bool = False) -> T:
    """`--config FILE.toml` then `--field value` flags → a validated `cls`; `--help` lists every field.

    A ConfigError names the flag typed, or the TOML key and its file. `check=True` also runs the config's
    `check_environment()` (files it names exist, the device is there): what a process about to start needs."""
    parser = make_parser(cls, prog)
    args = parser.parse_args(sys.argv[1:] if argv is None else list(argv))
    data = _read_toml(args.config) if args.config is not None else {}
    flags = {}
    for dest, value in vars(args).items():
        if dest not in ("config", "print_config") and value is not None:
            _set_path(data, dest, _cli_value(value))
            flags[dest] = "--" + dest.replace("_", "-")
    try:
        cfg = from_dict(cls, data)
        if args.print_config:
            print(to_toml(cfg), end="")
            raise SystemExit(0)
        if check and hasattr(cfg, "check_environment"):
            cfg.check_environment()
    except ConfigError as exc:
        raise _where(exc, flags, args.config) from None
    return cfg


def parse_or_exit(cls: type[T], argv: Sequence[str] | None = None, prog: str | None = None) -> T:
    """`parse(check=True)`, printing a ConfigError as one clear line and exiting 2 (for entry points)."""
    try:
        return parse(cls, argv, prog, check=True)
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
    driver: Literal["fake", "ros2", "go2"] = option("fake", "robot driver: fake (simulated), ros2 (over Zenoh), go2")
    task: Literal["nav", "follow"] = option("follow", "task: nav (RGB-D camera) or follow (person box)")
    embodiment: Literal["coco", "go2"] = option("coco", "fake robot's embodiment profile")
    rate_hz: float = option(5.0, "control rate")
    speedup: float = option(1.0, "fake robot only: run the clock this many times faster than real time")
    takeover_deadline_s: float = option(0.3, "a Takeover older than this (actor's clock) no longer counts")
    seed: int = option(0, "seed of the fake world and of the random initial policy")
    max_steps: int = option(0, "stop after this many ticks (0: run until interrupted)")
    spool_dir: str = option("", "durable Step spool, kept until the learner acks "
                                    "(empty: $XDG_STATE_HOME/pvp4real/spool/<robot>)")
    spool_max_mb: int = option(512, "spool bound: past it the oldest never-sent novice Steps go first, "
                                        "human ones last")
    jpeg_quality: int = option(90, "JPEG quality of the RGB frame in each Step")
    record: str = option("", "MCAP file recording what this process sends and receives (empty: none)")
    stats_file: str = option("", "write counters and timings as JSON here at exit (tests, benchmarks)")
    wait_learner_s: float = option(0.0, "before the first tick, wait up to this long for a learner (0: don't)")
    realtime_priority: int = option(0, "SCHED_FIFO priority of the control loop and the guard process (0: normal; "
                                       "Linux, needs CAP_SYS_NICE)")
    unattended: bool = option(False, "let the policy drive with no teleop alive (default: no motion without a "
                                     "person; logs a warning)")
    paced: bool = option(False, "fake robot only: the world waits for the learner (its Trained marks) and for the "
                                "simulated human before each tick, so a run does not depend on the machine's load")
    pace_lag: int = option(1, "Steps the robot may be ahead of the learner's training when paced (1: none untrained)")
    pace_timeout_s: float = option(120.0, "paced: end the run with an error after waiting this long for a Trained "
                                          "mark")
    pace_human_s: float = option(2.0, "paced: wait at most this long (wall) for the simulated human's answer to "
                                      "the last SimState, then go on (counted: human_late)")
    weights: str = option("", "start with this saved policy: a run folder, a checkpoint set's folder or a "
                              "policy.weights file (empty: random until a learner's weights arrive)")
    frozen: bool = option(False, "keep the --weights policy whatever weights the network offers (no learner needed)")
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
        check_id("robot", self.robot)
        check_id("policy", self.policy)
        _at_least(self, max_steps=0, spool_max_mb=1, wait_learner_s=0, seed=0)
        if not 0 <= self.realtime_priority <= 99:
            raise ConfigError(f"realtime_priority: must be in [0, 99], got {self.realtime_priority}")
        if self.paced and self.driver != "fake":
            raise ConfigError(f"paced: only the fake robot can wait for the learner, not --driver {self.driver}")
        _at_least(self, pace_lag=1, pace_timeout_s=0.1, pace_human_s=0)
        if self.frozen and not self.weights:
            raise ConfigError("frozen: needs the policy to keep: add --weights RUN_FOLDER (or its policy.weights)")
        if self.frozen and self.paced:
            raise ConfigError("paced: waits for a learner's weights, which a --frozen actor never takes")


def _at_least(cfg: Any, **bounds: float) -> None:
    for name, low in bounds.items():
        if getattr(cfg, name) < low:
            raise ConfigError(f"{name}: must be >= {low}, got {getattr(cfg, name)}")


DEVICE_HELP = "auto, cpu, cuda, cuda:N or mps"


def check_device(name: str) -> None:
    """A torch device name pvp4real trains on (the text only; `device_available` asks torch)."""
    if name not in ("auto", "cpu") and not re.fullmatch(r"(cuda|mps)(:\d+)?", name):
        raise ConfigError(f"device: {name!r} is not a torch device pvp4real trains on ({DEVICE_HELP})")


def device_available(name: str) -> None:
    """Raises if the named accelerator is absent: a run must not fall back to the CPU unannounced."""
    if name in ("auto", "cpu"):
        return
    import torch

    kind, _, index = name.partition(":")
    if kind == "cuda" and (not torch.cuda.is_available() or int(index or 0) >= torch.cuda.device_count()):
        raise ConfigError(f"device: {name!r} but torch {torch.__version__} sees {torch.cuda.device_count()} CUDA "
                          "GPU(s) here: use --device cpu (or auto: the GPU when there is one)")
    if kind == "mps" and not torch.backends.mps.is_available():
        raise ConfigError(f"device: {name!r} but this machine has no MPS (Apple GPU): use --device cpu or auto")


def resolve_device(name: str) -> str:
    """The device a run actually uses (auto: cuda when torch sees a GPU, else cpu), for the start-up log."""
    if name != "auto":
        return name
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


@dataclasses.dataclass
class LearnerConfig(NetConfig):
    """pvp4real learner: trains PVP4Real continuously from the robots' Steps and publishes weights."""

    policy: str = option("default", "policy name: weights go to pvp4real/policy/<name>/weights")
    task: Literal["nav", "follow"] = option("follow", "task the robots run (fixes the observation space)")
    variant: Literal["pvp4real", "pvp", "bc"] = option("pvp4real", "learning method")
    device: str = option("auto", f"torch device: {DEVICE_HELP} (auto: cuda when there is a GPU)")
    batch_size: int = option(0, "minibatch size N, half from each buffer (0: by device: the paper's 1024; 64 for "
                             "nav on a CPU)")
    cnn: Literal["auto", "separate", "shared"] = option("auto", "nav's CNN: separate for actor and critic (the "
                                                        "paper's), shared (SB3's, faster), auto: separate")
    augment: bool = option(False, "nav: train on randomly shifted images (DrQ's random shift of s and s', 4 pixels; "
                           "off until measured: docs/benchmarks.md)")
    learning_rate: float = option(1e-4, "Adam learning rate of policy and critic")
    gamma: float = option(0.99, "discount of the reward-free TD target")
    tau: float = option(0.05, "Polyak coefficient of the target networks")
    proxy_value: float = option(1.0, "B: proxy value of human (+B) and intervened novice (-B) actions")
    bc_weight: float = option(2.0, "lambda_BC on the BC error averaged over action dimensions "
                              "(2 = the paper's 1 on the sum over 2-D actions: docs/benchmarks.md)")
    utd_max: float = option(16.0, "train continuously while updates < utd_max x transitions (16: continuous, "
                            "measured best on follow: docs/benchmarks.md); --paced: exactly this many")
    publish_every_updates: int = option(0, "also publish changed weights after this many updates (0: time only)")
    publish_every_s: float = option(0.2, "publish changed weights at most this often (seconds)")
    paced: bool = option(False, "lockstep with paced fake robots: train each transition's updates as it comes, "
                                "then publish weights and a Trained mark per robot at once")
    checkpoint_every_steps: int = option(500, "write an atomic checkpoint every this many transitions")
    buffer_size: int = option(100_000, "capacity of each replay buffer")
    run_dir: str = option("", "run folder (empty: runs/<time>-<task>)")
    resume: bool = option(False, "rebuild from the run folder's last checkpoint and MCAP record")
    seed: int = option(0, "seed of networks and sampling")
    view: bool = option(False, "serve a live Foxglove view of every robot over WebSocket (off: benchmarks)")
    view_host: str = option("127.0.0.1", "address the live view listens on (non-loopback needs --insecure)")
    view_port: int = option(8765, "TCP port of the live view (Foxglove's default 8765; 0: any free port)")

    def validate(self) -> None:
        super().validate()
        if self.view and not self.insecure and not is_loopback(self.view_host):
            raise ConfigError(f"view_host: {self.view_host} is not loopback; the live view has no TLS or "
                              "authentication, so exposing it needs --insecure")
        if not 0 <= self.view_port <= 65535:
            raise ConfigError(f"view_port: must be in [0, 65535], got {self.view_port}")
        if self.batch_size != 0 and self.batch_size < 2:
            raise ConfigError(f"batch_size: must be >= 2 (or 0: by device), got {self.batch_size}")
        if self.utd_max <= 0:
            raise ConfigError(f"utd_max: must be > 0, got {self.utd_max}")
        if self.publish_every_s <= 0:
            raise ConfigError(f"publish_every_s: must be > 0, got {self.publish_every_s}")
        if not 0 < self.tau <= 1:
            raise ConfigError(f"tau: must be in (0, 1], got {self.tau}")
        if not 0 <= self.gamma < 1:
            raise ConfigError(f"gamma: must be in [0, 1), got {self.gamma}")
        if self.learning_rate <= 0:
            raise ConfigError(f"learning_rate: must be > 0, got {self.learning_rate}")
        _at_least(self, publish_every_updates=0, checkpoint_every_steps=1,
                  buffer_size=self.batch_size, seed=0)
        check_id("policy", self.policy)
        check_device(self.device)
        if self.resume and not self.run_dir:
            raise ConfigError("resume: needs the run folder to resume: add --run-dir runs/<time>-<task>")

    def check_environment(self) -> None:
        super().check_environment()
        device_available(self.device)
        meta = Path(self.run_dir) / "checkpoint.json"
        if self.resume and meta.is_file():
            try:
                task = json.loads(meta.read_text()).get("task")
            except (OSError, ValueError):  # a damaged set: the learner quarantines it and resumes from the previous
                task = None
            if task not in (None, self.task):
                raise ConfigError(f"resume: {self.run_dir} is a run of task {task!r}, not {self.task!r}: add --task "
                                  f"{task}, or give a new --run-dir")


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
    device: Literal["gamepad", "joystick", "keyboard", "simulated"] = option(
        "keyboard", "input device (simulated: the paper's simulated human, for the fake robot)")
    rate_hz: float = option(20.0, "Takeover messages per second (>= 20 while running)")
    takeover_deadline_s: float = option(0.3, "a device reading older than this is never sent engaged (the "
                                        "actor's --takeover-deadline-s)")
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
        if self.takeover_deadline_s <= 0:
            raise ConfigError(f"takeover_deadline_s: must be > 0, got {self.takeover_deadline_s}")
        if self.teleop_id and (len(self.teleop_id) > 64 or any(c in self.teleop_id for c in "/*$?#@ ")):
            raise ConfigError(f"teleop_id: at most 64 characters, without '/', '*', '$', '?', '#', '@' or spaces, "
                              f"got {self.teleop_id!r}")
        if self.sigma_steer <= 0 or self.sigma_throttle <= 0:
            raise ConfigError("sigma_steer/sigma_throttle: must be > 0")
        check_id("robot", self.robot)


@dataclasses.dataclass
class ControlsConfig:
    """[controls]: the evaluation session's buttons, beside the teleop's deadman, e-stop and clear."""

    gamepad_start: str = option("y", "gamepad: start the trial once the scene is set (SDL name)")
    gamepad_success: str = option("a", "gamepad: the trial succeeded")
    gamepad_failure: str = option("x", "gamepad: the trial failed")
    joystick_start: int = option(3, "joystick: start button number (3: Y / triangle)")
    joystick_success: int = option(0, "joystick: success button number (0: A / cross)")
    joystick_failure: int = option(2, "joystick: failure button number (2: X / square)")
    key_start: str = option("g", "keyboard: start key")
    key_success: str = option("y", "keyboard: success key")
    key_failure: str = option("n", "keyboard: failure key")

    def validate(self) -> None:
        pad = (self.gamepad_start, self.gamepad_success, self.gamepad_failure)
        for name, value in zip(("gamepad_start", "gamepad_success", "gamepad_failure"), pad, strict=True):
            if value not in SDL_BUTTONS:
                raise ConfigError(f"controls.{name}: {value!r} is not an SDL button ({', '.join(SDL_BUTTONS)})")
        keys = (self.key_start, self.key_success, self.key_failure)
        if any(len(k) != 1 or k in "wasdqec " for k in keys):
            raise ConfigError("controls.key_start/key_success/key_failure: one key each, not a drive key "
                              "(w a s d q e), space or c")
        joystick = (self.joystick_start, self.joystick_success, self.joystick_failure)
        for group in (pad, keys, joystick):
            if len(set(group)) != 3:
                raise ConfigError(f"controls: start, success and failure need three different controls, got {group}")


@dataclasses.dataclass
class EvalLiveConfig(TeleopConfig):
    """pvp4real eval --live: scored trials of the robot's frozen policy, the paper's protocol on a robot."""

    live: bool = option(False, "a live session on a robot (this config); without it, eval scores on the fake robot")
    device: Literal["gamepad", "joystick", "keyboard", "simulated"] = option(
        "gamepad", "the person's pad (takeovers and the trial buttons); unused with --score world")
    task: Literal["nav", "follow"] = option("follow", "the robot's task: which sub-tasks are run")
    embodiment: Literal["coco", "go2"] = option("coco", "the robot: which column of the paper's figures is shown")
    trials: int = option(20, "trials per sub-task (the paper: 20)")
    subtasks: list[str] = option([], "sub-tasks to run, in order (empty: all of the task's)")
    score: Literal["person", "world"] = option("person", "who scores each trial: the person's buttons, or (fake "
                                               "robot only) the fake world's own outcome")
    results_dir: str = option("", "folder of results.json and the session's MCAP records; an existing one is "
                                  "resumed (empty: evals/<robot>-<task>)")
    wait_actor_s: float = option(30.0, "give up when no Status of the robot arrives within this long")
    controls: ControlsConfig = option(ControlsConfig(), "the trial buttons: start, success, failure")

    def validate(self) -> None:
        super().validate()
        from pvp4real.common.sim.evaluate import SUBTASKS

        _at_least(self, trials=1, wait_actor_s=0.1)
        for name in self.subtasks:
            if name not in SUBTASKS[self.task]:
                raise ConfigError(f"subtasks: {name!r} is not a sub-task of {self.task} "
                                  f"({', '.join(SUBTASKS[self.task])})")
        if self.score == "person" and self.device == "simulated":
            raise ConfigError("device: a person scores with a gamepad, joystick or keyboard (or use --score world)")
        pad = {self.gamepad.deadman, self.gamepad.estop, self.gamepad.clear}
        js = {self.joystick.deadman, self.joystick.estop, self.joystick.clear}
        c = self.controls
        if pad & {c.gamepad_start, c.gamepad_success, c.gamepad_failure} or \
                js & {c.joystick_start, c.joystick_success, c.joystick_failure}:
            raise ConfigError("controls: a trial button is also the deadman, e-stop or clear button: pick another")
