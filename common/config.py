"""Config dataclasses: one per process, loadable from TOML, overridable on the command line.

A field is `option(default, "one-line doc", **constraints)`: the doc becomes the flag's help, the constraints
(pydantic's `ge`, `gt`, `le`, `lt`, `max_length`) its range, the annotation its type (`Literal[...]`: choices;
bools are strict: TOML `true`, never the string "True"). A nested dataclass field is a TOML table and a flag
prefix (`[net]` / `--net.connect`). `parse(ActorConfig, argv)` reads `--config FILE.toml`, then the flags;
pydantic checks each value against its field, then each section's `rules()` checks what spans fields. A bad
value raises `ConfigError` naming the flag typed, or the TOML key and its file.
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import functools
import re
import sys
import typing
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal, TypeVar

if typing.TYPE_CHECKING:
    import pydantic

T = TypeVar("T")


class UserError(Exception):
    """A failure the user caused and can fix (a bad flag, a missing file, a model of another task).

    Its message is one line naming the thing and the fix; `pvp4real` prints it and exits 2, no traceback."""


class ConfigError(UserError, ValueError):
    """A config value is unknown, of the wrong type or out of range; the message names the field."""


def option(default: Any, doc: str, **constraints: Any) -> Any:
    """A config field with its one-line doc and pydantic constraints (`ge=0`, `le=100`, ...); a list or
    dataclass default is copied per instance."""
    meta = {"doc": doc, "constraints": constraints}
    if isinstance(default, list | dict):
        return dataclasses.field(default_factory=lambda: type(default)(default), metadata=meta)
    if dataclasses.is_dataclass(default):
        return dataclasses.field(default_factory=lambda: dataclasses.replace(default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


class Section:
    """Base of a config dataclass: `validate()` checks every field's type and range, then the `rules()`."""

    def rules(self) -> None:
        """The checks that span fields (a client needs an endpoint); none unless a section says so."""

    def validate(self) -> None:
        validate(self)


# Bytes a link may hold in its socket and in flight (Linux counts 2x so_sndbuf); they queue at the bottleneck of
# a WiFi hop in front of every other connection's packets (docs/contracts.md, "Link send buffer").
LINK_BUFFER_KIB = 8


@dataclasses.dataclass
class NetConfig(Section):
    """How a process joins the Zenoh network (every process config extends it)."""

    mode: Literal["peer", "client", "router"] = option("peer", "Zenoh mode of this process")
    connect: list[str] = option([], "endpoints to connect to, e.g. tcp/192.168.1.10:7447")
    listen: list[str] = option([], "endpoints to listen on (empty: peer/router listen on tcp/127.0.0.1:0)")
    multicast_scouting: bool = option(False, "discover peers by UDP multicast (off: explicit endpoints)")
    lease_ms: int = option(1000, "transport lease; a frozen peer's liveliness vanishes after about this", ge=100)
    link_buffer_kib: int = option(
        LINK_BUFFER_KIB, "TCP/TLS send buffer of each link in KiB (Zenoh's so_sndbuf, doubled by the kernel; 0: the "
        "system's autotuning): a Takeover waits behind at most about twice this of a Weights stream sharing the "
        "link's bottleneck (16 KiB: 6.6 ms at 20 Mbit/s); a zenoh_config file's own so_sndbuf wins", ge=0)
    zenoh_config: str = option("", "a Zenoh JSON5 config file applied before the fields above (TLS, ACL)")
    insecure: bool = option(False, "allow a non-loopback endpoint without TLS + mTLS + user/password (warns "
                                   "every minute; anyone on that network can read, drive and train)")

    def rules(self) -> None:
        if self.mode == "client" and not self.connect:
            raise ConfigError("connect: a client needs at least one endpoint to connect to (--connect tcp/HOST:7447)")
        for name in ("connect", "listen"):
            for i, endpoint in enumerate(getattr(self, name)):
                check_endpoint(f"{name}[{i}]", endpoint)

    def check_reachable_peer(self, who: str) -> None:
        """Refuses a peer that dials another machine but listens on loopback only: across machines a peer meets
        only those it dials itself, and neither a peer nor a router between routes one peer to another, so the
        robot and the teleop would never see each other. A client is routed by whatever it connects to."""
        if self.mode != "peer" or self.zenoh_config:
            return
        remote = [e for e in self.connect if not endpoint_is_loopback(e)]
        if remote and all(endpoint_is_loopback(e) for e in self.listen):
            raise ConfigError(f"mode: this {who} is a peer that connects to {remote[0]} but listens on loopback only: "
                              "across machines nothing routes the teleop and the actor to each other; add --mode "
                              "client (or --listen on an address the others reach)")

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


def endpoint_is_loopback(endpoint: str) -> bool:
    """True for an endpoint only this machine can reach: 127.0.0.0/8, ::1, localhost, a Unix socket."""
    proto, _, rest = str(endpoint).partition("/")
    if proto.startswith("unixsock") or proto == "unixpipe":
        return True
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    host = address.rsplit(":", 1)[0] if ":" in address else address
    return is_loopback(host.strip("[]").lower())


def is_loopback(host: str) -> bool:
    """True for localhost and loopback addresses (127.0.0.0/8, ::1)."""
    import ipaddress

    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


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


# ---------------------------------------------------------------------------------------------------
# Values: pydantic checks them against a model mirroring each dataclass. The dataclasses stay plain, so
# building one in code costs nothing and importing a config does not import pydantic (the safety path).


@functools.cache
def _model(cls: type) -> type[pydantic.BaseModel]:
    """The pydantic model of dataclass `cls`: each field's type and constraints, unknown keys refused."""
    import pydantic

    hints = typing.get_type_hints(cls)
    fields: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        fields[f.name] = (_model(tp) if dataclasses.is_dataclass(tp) else _strict_scalar(tp),
                          pydantic.Field(**f.metadata.get("constraints", {})))
    with warnings.catch_warnings():
        # a field may be named like a BaseModel method (`json`: `--json FILE`); the model is only validated and
        # dumped, never used as an object, so the shadowing is harmless
        warnings.filterwarnings("ignore", message="Field name .* shadows an attribute", category=UserWarning)
        return pydantic.create_model(cls.__name__, __config__=pydantic.ConfigDict(extra="forbid"), **fields)


def _strict_scalar(tp: Any) -> Any:
    """A bool is only true or false; a number is never a bool (TOML `rate_hz = true` is an error, not 1.0).
    A number may still be text: flags arrive as text."""
    import pydantic

    if tp is bool:
        return pydantic.StrictBool
    if tp in (int, float):
        return typing.Annotated[tp, pydantic.BeforeValidator(functools.partial(_not_bool, tp))]
    return tp


def _not_bool(tp: type, value: Any) -> Any:
    if isinstance(value, bool):
        from pydantic_core import PydanticCustomError

        raise PydanticCustomError(f"{tp.__name__}_type", "a number, not true or false")
    return value


def _merged(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """`base` with `override`'s keys on top, table by table."""
    out = dict(base)
    for key, value in override.items():
        nested = isinstance(value, dict) and isinstance(out.get(key), dict)
        out[key] = _merged(out[key], value) if nested else value
    return out


def _build(cls: type[T], values: dict[str, Any]) -> T:
    hints = typing.get_type_hints(cls)
    return cls(**{k: _build(hints[k], v) if dataclasses.is_dataclass(hints[k]) else v for k, v in values.items()})


def _checked(cls: type[T], data: dict[str, Any]) -> T:
    """`cls` from `data` over its defaults, every value checked and converted by pydantic."""
    import pydantic

    try:
        model = _model(cls).model_validate(_merged(to_dict(cls()), data))
    except pydantic.ValidationError as exc:
        raise _explain(cls, exc.errors()[0]) from None
    return _build(cls, model.model_dump())


def _field(cls: type, loc: tuple[Any, ...]) -> tuple[type, dataclasses.Field | None, Any]:
    """The dataclass, field and annotation a pydantic error location points at (list indexes skipped)."""
    names = [part for part in loc if isinstance(part, str)]
    for name in names[:-1]:
        cls = typing.get_type_hints(cls)[name]
    fields = {f.name: f for f in dataclasses.fields(cls)}
    return cls, fields.get(names[-1]), typing.get_type_hints(cls).get(names[-1])


_EXPECTED = {"bool_type": "expected true or false", "bool_parsing": "expected true or false",
             "int_type": "expected int", "int_parsing": "expected int", "int_from_float": "expected int",
             "float_type": "expected float", "float_parsing": "expected float", "string_type": "expected a string",
             "list_type": "expected a list", "model_type": "expected a table",
             "model_attributes_type": "expected a table"}
_RANGE = ("greater_than", "greater_than_equal", "less_than", "less_than_equal")


def _bounds(constraints: dict[str, Any]) -> str:
    """`in [0.5, 100]`, `>= 64`, ... from a field's constraints."""
    low = ("[", ">=", constraints["ge"]) if "ge" in constraints else ("(", ">", constraints.get("gt"))
    high = ("]", "<=", constraints["le"]) if "le" in constraints else (")", "<", constraints.get("lt"))
    if low[2] is not None and high[2] is not None:
        return f"in {low[0]}{low[2]}, {high[2]}{high[0]}"
    return " ".join(map(str, low[1:] if low[2] is not None else high[1:]))


def _explain(cls: type, error: Any) -> ConfigError:
    """A pydantic error as the one line a user reads: `rate_hz: must be in [0.5, 100], got 1000`."""
    loc, kind, value = error["loc"], error["type"], error.get("input")
    key = ".".join(str(p) for p in loc if isinstance(p, str)) + "".join(f"[{p}]" for p in loc if isinstance(p, int))
    section, field, hint = _field(cls, loc)
    if kind == "extra_forbidden":
        known = ", ".join(sorted(f.name for f in dataclasses.fields(section)))
        return ConfigError(f"{key}: unknown option (known: {known})")
    if kind in _RANGE and field is not None:
        return ConfigError(f"{key}: must be {_bounds(field.metadata.get('constraints', {}))}, got {value}")
    if kind == "literal_error":
        return ConfigError(f"{key}: must be one of {', '.join(map(repr, typing.get_args(hint)))}, got {value!r}")
    if kind in _EXPECTED:
        return ConfigError(f"{key}: {_EXPECTED[kind]}, got {value!r}")
    return ConfigError(f"{key}: {error['msg']}, got {value!r}")


def _run_rules(cfg: Any) -> None:
    """Each section's cross-field `rules()`, the nested sections first."""
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            _run_rules(value)
    hook = getattr(cfg, "rules", None) or (None if isinstance(cfg, Section) else getattr(cfg, "validate", None))
    if hook is not None:
        hook()


def from_dict(cls: type[T], data: dict[str, Any]) -> T:
    """`cls` from a (TOML) mapping over its defaults, rejecting unknown keys, wrong types and values."""
    cfg = _checked(cls, data)
    _run_rules(cfg)
    return cfg


def validate(cfg: Any) -> None:
    """Checks a config built in code as `parse` checks one read from flags and TOML."""
    _checked(type(cfg), to_dict(cfg))
    _run_rules(cfg)


def to_dict(cfg: Any) -> dict[str, Any]:
    """The config as a TOML-ready mapping (written into every run folder)."""
    return dataclasses.asdict(cfg)


def to_toml(cfg: Any) -> str:
    """The config as TOML, loadable again by `--config` (flat fields first, then one table per section)."""
    import tomli_w

    return tomli_w.dumps(_without_none(to_dict(cfg)))


def _without_none(data: dict[str, Any]) -> dict[str, Any]:
    """TOML has no null: an unset optional field is left out (its default applies on loading)."""
    return {k: _without_none(v) if isinstance(v, dict) else v for k, v in data.items() if v is not None}


# ---------------------------------------------------------------------------------------------------
# Flags: argparse, one group per config section, generated from the dataclass fields.


class ArgParser(argparse.ArgumentParser):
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
    if typing.get_origin(tp) is Literal:
        return "{" + ",".join(map(str, typing.get_args(tp))) + "}"
    if typing.get_origin(tp) is list:
        item = _metavar(typing.get_args(tp)[0])
        return f"{item}[,{item}]"
    return {int: "INT", float: "FLOAT", str: "TEXT"}.get(tp, "VALUE")


def _flag_help(f: dataclasses.Field, cfg: Any, tp: Any) -> str:
    default = getattr(cfg, f.name)
    shown = ",".join(map(str, default)) if isinstance(default, list) else default
    repeat = "; repeatable" if typing.get_origin(tp) is list else ""
    return f"{f.metadata.get('doc', '')} (default: {shown if shown != '' else 'empty'}{repeat})".replace("%", "%%")


def _group_title(cls: type, prefix: str, doc: str) -> str:
    if prefix:
        return f"[{prefix.rstrip('.')}] {doc}".rstrip()
    return f"{(cls.__doc__ or cls.__name__).strip().splitlines()[0].split(':')[0]} options"


def _add_flag(group: Any, f: dataclasses.Field, tp: Any, dest: str, defaults: Any) -> None:
    flag, text = "--" + dest.replace("_", "-"), _flag_help(f, defaults, tp)
    if tp is bool:
        group.add_argument(flag, dest=dest, action=argparse.BooleanOptionalAction, default=None, help=text)
        return
    action = "append" if typing.get_origin(tp) is list else "store"
    metavar = "ENDPOINT[,ENDPOINT]" if f.name in ("connect", "listen") else _metavar(tp)
    group.add_argument(flag, dest=dest, default=None, action=action, metavar=metavar, help=text)


def _add_flags(parser: argparse.ArgumentParser, cls: type, defaults: Any, prefix: str = "", doc: str = "") -> None:
    """One argument group per config section: the process's own fields, the network, each [table]."""
    hints = typing.get_type_hints(cls)
    own = parser.add_argument_group(_group_title(cls, prefix, doc))
    net = parser.add_argument_group("network (Zenoh)") if not prefix and issubclass(cls, NetConfig) else own
    net_fields = {f.name for f in dataclasses.fields(NetConfig)}
    nested = [f for f in dataclasses.fields(cls) if dataclasses.is_dataclass(hints[f.name])]
    for f in dataclasses.fields(cls):
        if f not in nested:
            _add_flag(net if not prefix and f.name in net_fields else own, f, hints[f.name], prefix + f.name, defaults)
    for f in nested:
        _add_flags(parser, hints[f.name], getattr(defaults, f.name), prefix + f.name + ".", f.metadata.get("doc", ""))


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
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover
        import tomli as tomllib

    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"--config {path}: no such file") from None
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"--config {path}: {exc}") from None


def make_parser(cls: type, prog: str | None = None) -> argparse.ArgumentParser:
    """The parser of `cls`: `--config`, `--print-config`, then one group of flags per config section."""
    doc = (cls.__doc__ or "").strip().splitlines()[0]
    parser = ArgParser(prog=prog, description=doc, usage="%(prog)s [--config FILE.toml] [options]",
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
