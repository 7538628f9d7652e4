"""The wire protocol (design §3): typed messages, msgpack codec, strict validation.

Every message is one msgpack map with a type tag `k`, the protocol version `v`, the sender's
`robot` id, its monotonic stamp `t` and its per-sender counter `seq`. numpy arrays travel as
`{dtype, shape, data}` with raw little-endian bytes; a Step's RGB frame travels as JPEG and its
depth frame as 16-bit PNG (millimetres, rounded to DEPTH_QUANTUM_M), both through OpenCV.

`decode(data, Type)` raises only `DecodeError`, with a readable reason, for anything that is not a
valid message of that type: size over the type's limit, not msgpack, unknown version, missing,
unknown or mistyped fields, wrong shapes or dtypes, non-finite numbers. Nothing is unpickled, and
no array is allocated before its declared size has been checked against the limit.
"""

from __future__ import annotations

import dataclasses
import math
import struct
from collections.abc import Callable
from typing import Any, ClassVar, TypeVar

import cv2
import msgpack
import numpy as np

PROTOCOL_VERSION = 1
DEPTH_SCALE_M = 0.001  # one PNG-16 unit of depth, in metres
# Depth is rounded to this before PNG encoding: 1 cm is still 4x finer than the observation's depth
# channel (255 levels over the camera's range), and it keeps the RGB-D Step under 12 KB.
DEPTH_QUANTUM_M = 0.01
MAX_IMAGE_SIDE = 512  # frames are resized on the robot; this bounds what a decoder allocates
MAX_STRING = 256
MAX_SPEC_NODES = 4096
MAX_PARAM_DIMS = 6


class DecodeError(ValueError):
    """A received payload is not a valid message; the message says why."""


@dataclasses.dataclass(frozen=True)
class Array:
    """Field spec of an ndarray: exact dtype, and shape with None for a free dimension."""

    dtype: str
    shape: tuple[int | None, ...]
    optional: bool = False


@dataclasses.dataclass(frozen=True)
class Image:
    """Field spec of a compressed image: `jpeg` (uint8 HxWx3, RGB) or `png16` (float32 HxW metres)."""

    codec: str
    optional: bool = True


def _array(dtype: str, *shape: int | None, optional: bool = False) -> Any:
    return dataclasses.field(default=None, metadata={"spec": Array(dtype, shape, optional)})


def _image(codec: str) -> Any:
    return dataclasses.field(default=None, metadata={"spec": Image(codec)})


@dataclasses.dataclass
class Message:
    """Header of every message."""

    MAX_BYTES: ClassVar[int] = 4096

    robot: str = ""
    t: float = 0.0
    seq: int = 0


@dataclasses.dataclass
class Step(Message):
    """One actor tick: the newest frame and what was done there (actor → learner)."""

    MAX_BYTES: ClassVar[int] = 1 << 21

    episode: str = ""
    index: int = 0
    a_n: np.ndarray = _array("float32", 2)
    a_h: np.ndarray | None = _array("float32", 2, optional=True)
    intervened: bool = False
    takeover_start: bool = False
    done: bool = False
    terminal_reason: str = ""
    weights_version: int = -1
    tick_ms: float = 0.0
    teleop: str = ""  # the teleop whose Takeover drove the period's end ("" unless intervened)
    takeover_seq: int = -1  # that Takeover's seq (-1 unless intervened): the learner checks it against its own copy
    rgb: np.ndarray | None = _image("jpeg")
    depth: np.ndarray | None = _image("png16")
    box: np.ndarray | None = _array("float32", 5, optional=True)


@dataclasses.dataclass
class Takeover(Message):
    """The person's intent, re-sent at >= 20 Hz while the teleop runs (teleop → actor)."""

    MAX_BYTES: ClassVar[int] = 1024

    engaged: bool = False
    a_h: np.ndarray = _array("float32", 2)
    device: str = ""
    estop: bool = False
    teleop: str = ""  # the sending teleop process's identity (unique per process start): who owns the robot


@dataclasses.dataclass
class Weights(Message):
    """A versioned policy network: architecture spec, its hash, named float32 arrays (learner → actor)."""

    MAX_BYTES: ClassVar[int] = 1 << 27

    policy: str = ""
    version: int = 0
    spec: dict = dataclasses.field(default_factory=dict)
    spec_hash: str = ""
    params: dict = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class Status(Message):
    """What the robot is doing, 1-5 Hz (actor → all)."""

    MAX_BYTES: ClassVar[int] = 4096

    mode: str = "agent"
    reason: str = ""
    weights_version: int = -1
    takeover_rate: float = 0.0
    tick_hz: float = 0.0
    tick_p99_ms: float = 0.0
    steps: int = 0
    episode: str = ""
    spooled: int = 0
    owner: str = ""  # the teleop in control ("" when none)
    warning: str = ""  # what a person must know (insecure link, ignored teleop, refused weights), "" when none
    weights_refused: int = 0  # Weights refused so far (older version, bad spec, bad arrays)


@dataclasses.dataclass
class SimState(Message):
    """The fake robot's privileged state, for the simulated human (fake robot → teleop)."""

    MAX_BYTES: ClassVar[int] = 1 << 18

    task: str = ""
    episode: str = ""
    index: int = 0
    pose: np.ndarray = _array("float64", 3)
    twist: np.ndarray = _array("float64", 2)
    a_n: np.ndarray = _array("float32", 2)
    expert_action: np.ndarray = _array("float32", 2)
    obstacles: np.ndarray = _array("float64", None, 3)
    people: np.ndarray = _array("float64", None, 4)


MESSAGE_TYPES: dict[str, type[Message]] = {c.__name__: c for c in (Step, Takeover, Weights, Status, SimState)}
M = TypeVar("M", bound=Message)
MODES = ("agent", "human", "stopped")

# ---------------------------------------------------------------------------------------------------
# Encoding


def encode_array(a: np.ndarray) -> dict[str, Any]:
    a = np.ascontiguousarray(a)
    if a.dtype.byteorder == ">":
        a = a.astype(a.dtype.newbyteorder("<"))
    return {"dtype": a.dtype.name, "shape": list(a.shape), "data": a.tobytes()}


def _encode_image(codec: str, img: np.ndarray, jpeg_quality: int) -> bytes:
    if codec == "jpeg":
        ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(img[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    else:
        quantum = DEPTH_QUANTUM_M / DEPTH_SCALE_M
        depth = np.clip(np.nan_to_num(img, nan=0.0) / DEPTH_SCALE_M, 0, 65535)
        mm = (np.round(depth / quantum) * quantum).clip(0, 65535).astype(np.uint16)
        ok, buf = cv2.imencode(".png", mm, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise ValueError(f"OpenCV could not encode a {codec} image of shape {img.shape}")
    return buf.tobytes()


def _encode_value(spec: Any, value: Any, jpeg_quality: int) -> Any:
    if value is None:
        return None
    if isinstance(spec, Image):
        return _encode_image(spec.codec, value, jpeg_quality)
    if isinstance(spec, Array):
        return encode_array(np.asarray(value, dtype=spec.dtype))
    if isinstance(value, dict):  # Weights.params
        return {k: encode_array(v) if isinstance(v, np.ndarray) else v for k, v in value.items()}
    return value


def encode(msg: Message, jpeg_quality: int = 90) -> bytes:
    """The message as msgpack bytes (images compressed; JPEG quality 1-100)."""
    out: dict[str, Any] = {"k": type(msg).__name__, "v": PROTOCOL_VERSION}
    for f in dataclasses.fields(msg):
        out[f.name] = _encode_value(f.metadata.get("spec"), getattr(msg, f.name), jpeg_quality)
    return msgpack.packb(out, use_bin_type=True)


# ---------------------------------------------------------------------------------------------------
# Decoding


def _check_str(name: str, value: Any, limit: int = MAX_STRING) -> str:
    if not isinstance(value, str):
        raise DecodeError(f"{name}: expected a string, got {type(value).__name__}")
    if len(value) > limit:
        raise DecodeError(f"{name}: string of {len(value)} characters exceeds {limit}")
    return value


def _check_int(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise DecodeError(f"{name}: expected an integer, got {type(value).__name__}")
    if not -(2**63) <= value < 2**63:
        raise DecodeError(f"{name}: integer out of range")
    return value


def _check_float(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise DecodeError(f"{name}: expected a number, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value):
        raise DecodeError(f"{name}: non-finite number {value}")
    return value


def _check_bool(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise DecodeError(f"{name}: expected true/false, got {type(value).__name__}")
    return value


def decode_array(name: str, value: Any, dtype: str, shape: tuple[int | None, ...], limit: int) -> np.ndarray:
    """An `{dtype, shape, data}` map → ndarray, checked against dtype, shape, size limit and finiteness."""
    if not isinstance(value, dict) or set(value) != {"dtype", "shape", "data"}:
        raise DecodeError(f"{name}: expected an array map with keys dtype, shape, data")
    if value["dtype"] != dtype:
        raise DecodeError(f"{name}: dtype {value['dtype']!r}, expected {dtype!r}")
    dims = value["shape"]
    if not isinstance(dims, list) or len(dims) != len(shape):
        raise DecodeError(f"{name}: shape must have {len(shape)} dimensions, got {dims!r}")
    for i, (got, want) in enumerate(zip(dims, shape, strict=True)):
        if isinstance(got, bool) or not isinstance(got, int) or got < 0 or (want is not None and got != want):
            raise DecodeError(f"{name}: dimension {i} is {got!r}, expected {want if want is not None else '>= 0'}")
    data = value["data"]
    itemsize = np.dtype(dtype).itemsize
    nbytes = math.prod(dims) * itemsize
    if nbytes > limit:
        raise DecodeError(f"{name}: {nbytes} bytes exceeds the limit of {limit}")
    if not isinstance(data, bytes) or len(data) != nbytes:
        raise DecodeError(f"{name}: data must be {nbytes} bytes for shape {dims} {dtype}")
    array = np.frombuffer(data, dtype=np.dtype(dtype).newbyteorder("<")).reshape(dims).astype(dtype)
    if array.dtype.kind == "f" and not np.isfinite(array).all():
        raise DecodeError(f"{name}: contains NaN or infinity")
    return array


def _image_size(codec: str, data: bytes) -> tuple[int, int]:
    """(height, width) read from the header, so an image is sized before it is decoded."""
    if codec == "png16":
        if len(data) < 26 or data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
            raise DecodeError("depth: not a PNG image")
        width, height, bits, colour = struct.unpack(">IIBB", data[16:26])
        if bits != 16 or colour != 0:
            raise DecodeError(f"depth: PNG must be 16-bit greyscale, got {bits}-bit colour type {colour}")
        return height, width
    return _jpeg_size(data)


def _jpeg_size(data: bytes) -> tuple[int, int]:
    if data[:2] != b"\xff\xd8":
        raise DecodeError("rgb: not a JPEG image")
    pos = 2
    while pos + 9 <= len(data):
        if data[pos] != 0xFF:
            raise DecodeError("rgb: corrupt JPEG marker stream")
        marker = data[pos + 1]
        length = struct.unpack(">H", data[pos + 2 : pos + 4])[0]
        if marker in (0xC0, 0xC1, 0xC2):
            height, width = struct.unpack(">HH", data[pos + 5 : pos + 9])
            return height, width
        pos += 2 + length
    raise DecodeError("rgb: JPEG without a frame header")


def _decode_image(name: str, codec: str, data: Any) -> np.ndarray:
    if not isinstance(data, bytes):
        raise DecodeError(f"{name}: expected compressed image bytes")
    height, width = _image_size(codec, data)
    if not (0 < height <= MAX_IMAGE_SIDE and 0 < width <= MAX_IMAGE_SIDE):
        raise DecodeError(f"{name}: image of {width}x{height} exceeds {MAX_IMAGE_SIDE} per side")
    flags = cv2.IMREAD_COLOR if codec == "jpeg" else cv2.IMREAD_UNCHANGED
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except cv2.error:
        img = None
    want = (np.uint8, 3) if codec == "jpeg" else (np.uint16, 2)
    if img is None or img.shape[:2] != (height, width) or (img.dtype, img.ndim) != want:
        raise DecodeError(f"{name}: corrupt {codec} image")
    if codec == "jpeg":
        return np.ascontiguousarray(img[..., ::-1])
    return img.astype(np.float32) * np.float32(DEPTH_SCALE_M)


def _check_spec(name: str, value: Any, budget: list[int], depth: int = 0) -> Any:
    """A JSON-like architecture spec: bounded nesting and size, finite numbers, string keys."""
    budget[0] -= 1
    if budget[0] < 0 or depth > 8:
        raise DecodeError(f"{name}: too large or too deeply nested")
    if isinstance(value, dict):
        return {_check_str(f"{name} key", k): _check_spec(f"{name}.{k}", v, budget, depth + 1)
                for k, v in value.items()}
    if isinstance(value, list):
        return [_check_spec(f"{name}[{i}]", v, budget, depth + 1) for i, v in enumerate(value)]
    if isinstance(value, float):
        return _check_float(name, value)
    if value is None or isinstance(value, bool | int):
        return value
    return _check_str(name, value)


def _decode_params(value: Any, limit: int) -> dict[str, np.ndarray]:
    if not isinstance(value, dict) or not value:
        raise DecodeError("params: expected a non-empty map of named arrays")
    params = {}
    for key, arr in value.items():
        _check_str("params key", key)
        ndim = len(arr["shape"]) if isinstance(arr, dict) and isinstance(arr.get("shape"), list) else 0
        if not 1 <= ndim <= MAX_PARAM_DIMS:
            raise DecodeError(f"params[{key!r}]: expected an array of 1 to {MAX_PARAM_DIMS} dimensions")
        shape = (None,) * ndim
        params[key] = decode_array(f"params[{key!r}]", arr, "float32", shape, limit)
    return params


_SCALARS: dict[Any, Callable[[str, Any], Any]] = {
    "str": _check_str,
    "int": _check_int,
    "float": _check_float,
    "bool": _check_bool,
}


def _decode_field(cls: type[Message], f: dataclasses.Field, value: Any) -> Any:
    spec = f.metadata.get("spec")
    if spec is not None:
        if value is None and spec.optional:
            return None
        if isinstance(spec, Image):
            return _decode_image(f.name, spec.codec, value)
        return decode_array(f.name, value, spec.dtype, spec.shape, cls.MAX_BYTES)
    if f.name == "spec":
        if not isinstance(value, dict):
            raise DecodeError("spec: expected a map")
        return _check_spec("spec", value, [MAX_SPEC_NODES])
    if f.name == "params":
        return _decode_params(value, cls.MAX_BYTES)
    return _SCALARS[f.type](f.name, value)


def _unpack(data: Any, limit: int) -> dict[str, Any]:
    if not isinstance(data, bytes | bytearray | memoryview):
        raise DecodeError(f"payload: expected bytes, got {type(data).__name__}")
    if len(data) > limit:
        raise DecodeError(f"payload: {len(data)} bytes exceeds the limit of {limit}")
    try:
        obj = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True, use_list=True)
    except Exception as exc:  # msgpack raises a handful of types for malformed input
        raise DecodeError(f"payload: not a msgpack message ({type(exc).__name__}: {exc})") from None
    if not isinstance(obj, dict):
        raise DecodeError(f"payload: expected a map, got {type(obj).__name__}")
    return obj


def decode(data: Any, cls: type[M]) -> M:
    """Bytes → a validated message of type `cls`, or `DecodeError` saying why not."""
    obj = _unpack(data, cls.MAX_BYTES)
    if obj.get("v") != PROTOCOL_VERSION:
        raise DecodeError(f"v: unknown protocol version {obj.get('v')!r} (this side speaks {PROTOCOL_VERSION})")
    if obj.get("k") != cls.__name__:
        raise DecodeError(f"k: expected a {cls.__name__} message, got {obj.get('k')!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(obj) - set(fields) - {"k", "v"}, key=str)
    if unknown:
        raise DecodeError(f"{unknown[0]}: unknown field of {cls.__name__}")
    missing = [name for name in fields if name not in obj]
    if missing:
        raise DecodeError(f"{missing[0]}: missing field of {cls.__name__}")
    msg = cls(**{name: _decode_field(cls, f, obj[name]) for name, f in fields.items()})
    _check_semantics(msg)
    return msg


def _check_semantics(msg: Message) -> None:
    if isinstance(msg, Takeover | Step):
        for name in ("a_n", "a_h"):
            a = getattr(msg, name, None)
            if a is not None and np.abs(a).max() > 1.0:
                raise DecodeError(f"{name}: action outside [-1, 1]")
    if isinstance(msg, Step) and (msg.rgb is None) != (msg.depth is None):
        raise DecodeError("rgb/depth: an RGB-D Step carries both frames")
    if isinstance(msg, Status) and msg.mode not in MODES:
        raise DecodeError(f"mode: {msg.mode!r} is not one of {MODES}")
    if isinstance(msg, Weights) and msg.version < 0:
        raise DecodeError("version: must be >= 0")
