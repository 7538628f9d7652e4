"""The wire protocol (docs/contracts.md): typed messages, msgpack codec, strict validation.

Every message is one msgpack map with a type tag `k`, the protocol version `v`, the sender's
`robot` id, its monotonic stamp `t` and its per-sender counter `seq`. numpy arrays travel as
`{dtype, shape, data}` with raw little-endian bytes; a Step's RGB frame travels as JPEG and its
depth frame as 16-bit PNG (millimetres, rounded to `images.DEPTH_QUANTUM_M`), both through OpenCV
(`common.images`, imported only when a Step is encoded or decoded: this module loads neither cv2 nor torch).

`decode(data, Type)` raises only `DecodeError`, with a readable reason, for anything that is not a
valid message of that type: size over the type's limit, not msgpack, unknown version, missing,
unknown or mistyped fields, wrong shapes or dtypes, non-finite numbers. Nothing is unpickled.

`v` is the version of the message type's schema: 1 for every type, and 2 for a Weights message that carries
the int8 form (`WEIGHTS_FORMS`: "q8", each big matrix as int8 rows with a float32 scale per row, 4x
smaller); a Weights message all float32 is written as v1, what older readers and the `policy.weights`
files take, and read as either.

Parsing is bounded by the schema, checked before allocation (docs/contracts.md, "Wire limits"): the
payload by its type's MAX_BYTES. A type of at most SMALL_BYTES (Takeover, Status) is unpacked in one call
with the schema's container limits: it cannot hold more objects than bytes. A larger one is read field
by field, each value with an object budget and a nesting depth derived from its field's type (a scalar
is one object, an array map 7 plus its rank, ...), strings and binaries by their length header, so no
payload makes the unpacker build more objects than the schema allows, whatever its size. A Weights
message is further bounded, before its arrays are read, by the parameter count its spec implies
(`common.netspec`).
"""

from __future__ import annotations

import dataclasses
import functools
import io
import math
import zlib
from collections.abc import Callable
from typing import Any, ClassVar, TypeVar

import msgpack
import numpy as np

from pvp4real.common import netspec
from pvp4real.common.errors import DecodeError

PROTOCOL_VERSION = 1
MAX_JPEG_BYTES = 1 << 20  # one compressed RGB frame (512x512 of noise at quality 100: 0.52 MB)
MAX_PNG_BYTES = 3 << 18  # one compressed depth frame (512x512 of noise: 0.53 MB)
MAX_STRING = 256  # bytes of UTF-8 of any string, map keys included
MAX_SPEC_NODES = 512  # msgpack objects of a Weights spec, keys included (the RGB-D spec has 48)
MAX_SPEC_DEPTH = 4  # nesting of a spec (spec -> cnn -> channels is 2)
MAX_PARAM_DIMS = 6
# A Weights message past its spec: the names and array headers of its tensors, beside 4 bytes a parameter.
WEIGHTS_TENSOR_OVERHEAD = MAX_STRING + 64
WEIGHTS_FIELDS_OVERHEAD = 4096
# The q8 form: a tensor of at least 2 dimensions and Q8_MIN_VALUES values goes as int8 per output row
# (dimension 0: a Linear's output, a Conv2d's output channel) with scale = max|row| / 127, so each value is
# off by at most scale / 2; smaller tensors (biases, the action layer) stay float32: a few KB in all.
WEIGHTS_FORMS = ("float32", "q8")
Q8_MIN_VALUES = 1024
Q8_LEVELS = 127
Q8_VERSION = 2  # the Weights schema version that has the int8 form
Q8_MIN_ROW = 2  # values a row of a received int8 tensor holds at least: then it is no larger than its float32 form
KEYFRAME_VERSION = 3  # the Weights schema version that names the keyframe whose scales its int8 codes use
SMALL_BYTES = 4096  # types whose limit is at most this are unpacked in one call (Takeover, Status)
READ_SIZE = 1 << 16  # bytes the decoder's unpacker reads at a time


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
    VERSIONS: ClassVar[tuple[int, ...]] = (PROTOCOL_VERSION,)  # the schema versions this side reads

    robot: str = ""
    t: float = 0.0
    seq: int = 0


@dataclasses.dataclass
class Step(Message):
    """One actor tick: the newest frame and what was done there (actor → learner)."""

    MAX_BYTES: ClassVar[int] = 1 << 21  # both frames at their limits plus 256 KiB for the rest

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

    MAX_BYTES: ClassVar[int] = 1024  # every string at MAX_STRING bytes still fits (tests/test_protocol.py)

    engaged: bool = False
    a_h: np.ndarray = _array("float32", 2)
    device: str = ""
    estop: bool = False
    teleop: str = ""  # the sending teleop process's identity (unique per process start): who owns the robot
    sim_seq: int = -1  # the SimState seq this decision answers (simulated human); -1 from a person's device


WEIGHTS_COUNTER_BITS = 24  # Weights.version = epoch · 2^24 + counter (learner/publication.py)


def weights_label(version: int) -> str:
    """A weights version as a person reads it: its counter within the learner's epoch and the epoch's last four
    digits ("v412 e4692"), in every log line, status line and picture; the whole number stays in the files
    programs read (stats.json, results.json, the records)."""
    if version < 0:
        return "none"
    epoch, counter = version >> WEIGHTS_COUNTER_BITS, version & ((1 << WEIGHTS_COUNTER_BITS) - 1)
    return f"v{counter} e{epoch % 10_000:04d}"


@dataclasses.dataclass
class Weights(Message):
    """A versioned policy network: architecture spec, its hash, named float32 arrays (learner → actor); on the
    wire each array is float32 or, in the q8 form, int8 rows and their scales (decoded to float32)."""

    # the largest spec netspec.DEFAULT_LIMITS allows; each message is then bounded by its own spec's parameters
    MAX_BYTES: ClassVar[int] = 4 * netspec.DEFAULT_LIMITS.max_params + (1 << 20)
    VERSIONS: ClassVar[tuple[int, ...]] = (PROTOCOL_VERSION, Q8_VERSION)

    VERSIONS: ClassVar[tuple[int, ...]] = (PROTOCOL_VERSION, Q8_VERSION, KEYFRAME_VERSION)

    policy: str = ""
    version: int = 0
    spec: dict = dataclasses.field(default_factory=dict)
    spec_hash: str = ""
    params: dict = dataclasses.field(default_factory=dict)
    # the version whose per-row scales the int8 codes use (v3; -1: not part of a delta chain)
    keyframe: int = dataclasses.field(default=-1, metadata={"since": KEYFRAME_VERSION})
    # not on the wire: each int8 tensor's (codes, scales) as received or as the encoder should send them
    codes: dict | None = dataclasses.field(default=None, compare=False, repr=False, metadata={"wire": False})


@dataclasses.dataclass
class WeightsDelta(Message):
    """The next Weights version as int8 code differences against a version the robot holds (learner → actor):
    each int8 tensor of the base as its codes' differences, zlib-compressed; the other tensors in float32.
    Decoded, `params` holds int8 arrays (differences) and float32 arrays (tensors in full)."""

    MAX_BYTES: ClassVar[int] = Weights.MAX_BYTES

    policy: str = ""
    version: int = 0
    base: int = 0  # the version whose codes the differences apply to
    keyframe: int = 0  # the version whose scales the base's codes (and these) use
    spec: dict = dataclasses.field(default_factory=dict)
    spec_hash: str = ""
    params: dict = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class Status(Message):
    """What the robot is doing, 1-5 Hz (actor → all)."""

    MAX_BYTES: ClassVar[int] = 4096  # every string at MAX_STRING bytes still fits, with room for new fields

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
    policy_source: str = ""  # what drives: "" (random initial), "learner", or the saved policy's file (--weights)
    policy_hash: str = ""  # sha256 (16 hex) of the encoded Weights in use: a policy.weights file's own bytes
    frozen: bool = False  # the saved policy stays whatever the network offers (--frozen)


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
    moved_m: float = 1e3  # distance the robot moved over the last second (1e3: not a second of history yet)
    ttc_s: float = 1e3  # time to contact if the robot kept a_n (1e3: none within the horizon)


@dataclasses.dataclass
class Trained(Message):
    """A paced learner's mark for one robot (learner → actor): every transition built from that robot's Steps
    numbered <= `seq` is in the buffers and has had its updates, and weights `version` reflect them all."""

    MAX_BYTES: ClassVar[int] = 1024

    version: int = -1  # the weights version that reflects those updates
    updates: int = 0  # the learner's update count when the mark was made


@dataclasses.dataclass
class Scene(Message):
    """An evaluation session asks the fake robot to start one trial's world: a sub-task's scenario and seed
    (session → fake robot). `request` names the trial in the SceneEnd that answers it."""

    MAX_BYTES: ClassVar[int] = 1024

    request: str = ""
    subtask: str = ""
    trial: int = 0
    world_seed: int = 0  # the seed the sub-task's world is made with (that of its first trial)
    episode_seed: int = 0  # the seed of this trial's episode


@dataclasses.dataclass
class SceneEnd(Message):
    """How the fake world ended a Scene's episode, by its own rules (fake robot → session)."""

    MAX_BYTES: ClassVar[int] = 1024

    request: str = ""
    subtask: str = ""
    outcome: str = ""  # the world's end reason: success, collision, lost, timeout, ...
    score: float = 0.0  # the sub-task's score of the episode (nav static/dynamic: the share of hazards passed)
    steps: int = 0  # control periods the episode lasted
    episode: str = ""  # the actor's episode id
    hazards: int = 0  # nav: the hazards of the corridor (the trials of static and dynamic are one per hazard met)
    passed: int = 0  # nav: of them, those passed before the episode ended (the first ones, in the order met)


MESSAGE_TYPES: dict[str, type[Message]] = {
    c.__name__: c for c in (Step, Takeover, Weights, WeightsDelta, Status, SimState, Trained, Scene, SceneEnd)}
M = TypeVar("M", bound=Message)
MODES = ("agent", "human", "stopped")

# ---------------------------------------------------------------------------------------------------
# Encoding


def encode_array(a: np.ndarray) -> dict[str, Any]:
    a = np.ascontiguousarray(a)
    if a.dtype.byteorder == ">":
        a = a.astype(a.dtype.newbyteorder("<"))
    return {"dtype": a.dtype.name, "shape": list(a.shape), "data": a.tobytes()}


def quantize_rows(a: np.ndarray, levels: int = Q8_LEVELS) -> tuple[np.ndarray, np.ndarray]:
    """Per-row int8 of a float32 tensor: (q int8 of a's shape, scale float32 per row), a ≈ q · scale[row]
    within scale / 2, scale = max|row| / levels (0 for a row of zeros; levels <= 127: fewer leave headroom)."""
    rows = np.asarray(a, np.float32).reshape(a.shape[0], -1)
    scale = (np.abs(rows).max(axis=1) / np.float32(levels)).astype(np.float32)
    safe = np.where(scale > 0, scale, np.float32(1.0))
    q = np.rint(rows / safe[:, None]).clip(-Q8_LEVELS, Q8_LEVELS).astype(np.int8)
    return q.reshape(a.shape), scale


def quantizable(a: np.ndarray) -> bool:
    """Whether the q8 form sends `a` as int8 rows (else float32)."""
    return a.ndim >= 2 and a.size >= Q8_MIN_VALUES


def encode_q8(a: np.ndarray, codes: tuple[np.ndarray, np.ndarray] | None = None) -> dict[str, Any]:
    """An int8 tensor map of `a`, quantised here or given as (codes, scales)."""
    q, scale = quantize_rows(a) if codes is None else codes
    return {"dtype": "int8", "shape": list(q.shape), "data": np.ascontiguousarray(q, np.int8).tobytes(),
            "scale": np.asarray(scale, "<f4").tobytes()}


def dequantize(q: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """float32 values of int8 codes and their per-row scales (q · scale[row]), overflow unchecked."""
    out = q.astype(np.float32).reshape(q.shape[0], -1)
    with np.errstate(over="ignore"):  # the decoder refuses an overflow itself
        out *= scale[:, None]
    return out.reshape(q.shape)


def encode_params(params: dict[str, np.ndarray], form: str,
                  codes: dict[str, tuple[np.ndarray, np.ndarray]] | None = None) -> tuple[dict[str, Any], int]:
    """A Weights message's named arrays in `form` (WEIGHTS_FORMS), and the schema version that form needs;
    in q8, a tensor named in `codes` goes as those (codes, scales)."""
    if form not in WEIGHTS_FORMS:
        raise ValueError(f"weights form {form!r}: one of {WEIGHTS_FORMS}")
    codes = codes or {}
    out = {k: encode_q8(v, codes.get(k)) if form == "q8" and (k in codes or quantizable(v)) else encode_array(v)
           for k, v in params.items()}
    q8 = any("scale" in v for v in out.values())
    return out, Q8_VERSION if q8 else PROTOCOL_VERSION


def encode_zdelta(diff: np.ndarray, level: int = 6) -> dict[str, Any]:
    """An int8 code-difference tensor map: `{dtype: int8, shape, zdata}`, zdata the zlib stream of its bytes."""
    data = np.ascontiguousarray(diff, np.int8).tobytes()
    return {"dtype": "int8", "shape": list(diff.shape), "zdata": zlib.compress(data, level)}


def wire_fields(msg_or_cls: Any) -> list[dataclasses.Field]:
    """The fields a message type has on the wire (not those marked wire=False)."""
    return [f for f in dataclasses.fields(msg_or_cls) if f.metadata.get("wire", True)]


def _encode_value(spec: Any, value: Any, jpeg_quality: int) -> Any:
    if value is None:
        return None
    if isinstance(spec, Image):
        from pvp4real.common.images import encode_image  # OpenCV only where frames are

        return encode_image(spec.codec, value, jpeg_quality)
    if isinstance(spec, Array):
        return encode_array(np.asarray(value, dtype=spec.dtype))
    if isinstance(value, dict):  # WeightsDelta.params: int8 differences, float32 tensors
        return {k: (encode_zdelta(v) if v.dtype == np.int8 else encode_array(v)) if isinstance(v, np.ndarray) else v
                for k, v in value.items()}
    return value


def encode(msg: Message, jpeg_quality: int = 90, weights_form: str = "float32") -> bytes:
    """The message as msgpack bytes (images compressed; JPEG quality 1-100; a Weights message's arrays in
    `weights_form`, at the lowest schema version that holds them)."""
    out: dict[str, Any] = {"k": type(msg).__name__, "v": PROTOCOL_VERSION}
    for f in wire_fields(msg):
        if f.name == "params" and isinstance(msg, Weights):
            out["params"], out["v"] = encode_params(msg.params, weights_form, msg.codes)
            if out["v"] == Q8_VERSION and msg.keyframe >= 0:
                out["v"] = KEYFRAME_VERSION
        elif f.metadata.get("since", 0) > out["v"]:
            continue
        else:
            out[f.name] = _encode_value(f.metadata.get("spec"), getattr(msg, f.name), jpeg_quality)
    return msgpack.packb(out, use_bin_type=True)


# ---------------------------------------------------------------------------------------------------
# Decoding


def _check_str(name: str, value: Any, limit: int = MAX_STRING) -> str:
    if not isinstance(value, str):
        raise DecodeError(f"{name}: expected a string, got {type(value).__name__}")
    size = len(value) if value.isascii() else len(value.encode("utf-8", "surrogatepass"))
    if size > limit:
        raise DecodeError(f"{name}: string of {size} bytes exceeds {limit}")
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
    dims = _check_dims(name, value["shape"], shape)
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


def _check_dims(name: str, dims: Any, shape: tuple[int | None, ...]) -> list[int]:
    if not isinstance(dims, list) or len(dims) != len(shape):
        raise DecodeError(f"{name}: shape must have {len(shape)} dimensions, got {dims!r}")
    for i, (got, want) in enumerate(zip(dims, shape, strict=True)):
        if isinstance(got, bool) or not isinstance(got, int) or got < 0 or (want is not None and got != want):
            raise DecodeError(f"{name}: dimension {i} is {got!r}, expected {want if want is not None else '>= 0'}")
    return dims


def _check_tensor_dims(name: str, value: dict[str, Any], ndim: int, limit: int) -> list[int]:
    """The shape of an int8 tensor map (codes or differences): rank >= 2, rows of >= Q8_MIN_ROW values, and its
    float32 size within `limit` before anything is allocated."""
    if value["dtype"] != "int8":
        what = "with scales" if "scale" in value else "of code differences"
        raise DecodeError(f"{name}: dtype {value['dtype']!r}, a tensor {what} is 'int8'")
    dims = _check_dims(name, value["shape"], (None,) * ndim)
    if ndim < 2 or math.prod(dims[1:]) < Q8_MIN_ROW:
        raise DecodeError(f"{name}: an int8 tensor has 2 or more dimensions and rows of {Q8_MIN_ROW} or more values")
    if 4 * math.prod(dims) > limit:
        raise DecodeError(f"{name}: {4 * math.prod(dims)} bytes exceeds the limit of {limit}")
    return dims


def decode_q8(name: str, value: dict[str, Any], ndim: int, limit: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An int8 tensor map `{dtype: int8, shape, data, scale}` → (its float32 array q · scale[row], the codes q,
    the scales), checked: keys, rank >= 2 and rows of >= Q8_MIN_ROW values, the float32 size against `limit`
    before allocating, byte lengths, finite non-negative scales, a finite result."""
    if set(value) != {"dtype", "shape", "data", "scale"}:
        raise DecodeError(f"{name}: expected an int8 tensor map with keys dtype, shape, data, scale")
    dims = _check_tensor_dims(name, value, ndim, limit)
    count = math.prod(dims)
    data, scale = value["data"], value["scale"]
    if not isinstance(data, bytes) or len(data) != count:
        raise DecodeError(f"{name}: data must be {count} bytes for shape {dims} int8")
    if not isinstance(scale, bytes) or len(scale) != 4 * dims[0]:
        raise DecodeError(f"{name}: scale must be {4 * dims[0]} bytes (float32, one per row of {dims[0]})")
    scales = np.frombuffer(scale, "<f4").astype(np.float32)
    if not (np.isfinite(scales).all() and (scales >= 0).all()):
        raise DecodeError(f"{name}: scale holds NaN, infinity or a negative number")
    q = np.frombuffer(data, np.int8).reshape(dims)
    out = dequantize(q, scales)
    if not np.isfinite(out).all():
        raise DecodeError(f"{name}: int8 times scale overflows float32")
    return out, q, scales


def decode_zdelta(name: str, value: dict[str, Any], ndim: int, limit: int) -> np.ndarray:
    """A code-difference map `{dtype: int8, shape, zdata}` → its int8 array, checked like an int8 tensor; the
    zlib stream is inflated to at most the shape's byte count (a stream that inflates past it, a zlib bomb, is
    refused without building more), and must end exactly there."""
    if set(value) != {"dtype", "shape", "zdata"}:
        raise DecodeError(f"{name}: expected a code-difference map with keys dtype, shape, zdata")
    dims = _check_tensor_dims(name, value, ndim, limit)
    count, zdata = math.prod(dims), value["zdata"]
    if not isinstance(zdata, bytes):
        raise DecodeError(f"{name}: zdata must be bytes")
    inflater = zlib.decompressobj()
    try:
        raw = inflater.decompress(zdata, count)
    except zlib.error as exc:
        raise DecodeError(f"{name}: zdata is not a zlib stream ({exc})") from None
    if inflater.unconsumed_tail or (len(raw) == count and not inflater.eof and inflater.decompress(b"", 1)):
        raise DecodeError(f"{name}: zdata inflates past {count} bytes, the size of shape {dims} int8")
    if len(raw) != count or not inflater.eof or inflater.unused_data:
        raise DecodeError(f"{name}: zdata inflates to {len(raw)} bytes{'' if inflater.eof else ' (truncated)'}"
                          f"{' and data after its end' if inflater.unused_data else ''}, shape {dims} int8 "
                          f"needs {count}")
    return np.frombuffer(raw, np.int8).reshape(dims)


def _check_spec(name: str, value: Any) -> Any:
    """A JSON-like architecture spec (size and nesting already bounded by the reader): finite numbers, no bytes."""
    if isinstance(value, dict):
        return {_check_str(f"{name} key", k): _check_spec(f"{name}.{k}", v) for k, v in value.items()}
    if isinstance(value, list):
        return [_check_spec(f"{name}[{i}]", v) for i, v in enumerate(value)]
    if isinstance(value, float):
        return _check_float(name, value)
    if value is None or isinstance(value, bool | int):
        return value
    return _check_str(name, value)


def _decode_spec(value: Any) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise DecodeError("spec: expected a map")
    spec = _check_spec("spec", value)
    try:
        netspec.check_spec(spec)  # a valid architecture within the limits: its parameter count is known
    except ValueError as exc:
        raise DecodeError(f"spec: {exc}") from None
    return spec


def _tensor_rank(key: str, arr: Any) -> int:
    _check_str("params key", key)
    ndim = len(arr["shape"]) if isinstance(arr, dict) and isinstance(arr.get("shape"), list) else 0
    if not 1 <= ndim <= MAX_PARAM_DIMS:
        raise DecodeError(f"params[{key!r}]: expected an array of 1 to {MAX_PARAM_DIMS} dimensions")
    return ndim


def _decode_params(value: Any, limit: int) -> tuple[dict[str, np.ndarray], dict[str, tuple[Any, Any]] | None]:
    """The named float32 arrays, and the (codes, scales) of those that came in the int8 form (None: none did)."""
    if not isinstance(value, dict) or not value:
        raise DecodeError("params: expected a non-empty map of named arrays")
    params, codes = {}, {}
    for key, arr in value.items():
        ndim = _tensor_rank(key, arr)
        if "scale" in arr:
            params[key], *pair = decode_q8(f"params[{key!r}]", arr, ndim, limit)
            codes[key] = tuple(pair)
        else:
            params[key] = decode_array(f"params[{key!r}]", arr, "float32", (None,) * ndim, limit)
        limit -= params[key].nbytes
    return params, codes or None


def _decode_delta_params(value: Any, limit: int) -> dict[str, np.ndarray]:
    """A delta's tensors: int8 differences (zdata) and float32 arrays, each counted at its float32 size."""
    if not isinstance(value, dict) or not value:
        raise DecodeError("params: expected a non-empty map of named arrays")
    params = {}
    for key, arr in value.items():
        ndim = _tensor_rank(key, arr)
        if "zdata" in arr:
            params[key] = decode_zdelta(f"params[{key!r}]", arr, ndim, limit)
        else:
            params[key] = decode_array(f"params[{key!r}]", arr, "float32", (None,) * ndim, limit)
        limit -= 4 * params[key].size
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
            from pvp4real.common.images import decode_image  # OpenCV only where frames are

            return decode_image(f.name, spec.codec, value)
        return decode_array(f.name, value, spec.dtype, spec.shape, cls.MAX_BYTES)
    if f.name == "spec":
        return _decode_spec(value)
    return _SCALARS[f.type](f.name, value)


# ---------------------------------------------------------------------------------------------------
# The bounded reader

_MAP_TAGS = frozenset([*range(0x80, 0x90), 0xDE, 0xDF])
_ARRAY_TAGS = frozenset([*range(0x90, 0xA0), 0xDC, 0xDD])
_EXT_TAGS = frozenset([0xC7, 0xC8, 0xC9, *range(0xD4, 0xD9)])
_LENGTH_BYTES = {0xD9: ("string", 1), 0xDA: ("string", 2), 0xDB: ("string", 4),
                 0xC4: ("binary", 1), 0xC5: ("binary", 2), 0xC6: ("binary", 4)}


@dataclasses.dataclass(frozen=True)
class Bound:
    """What one field's value may be on the wire: msgpack objects in all (keys included), nesting, binary bytes."""

    objects: int
    depth: int
    binary: int


def field_bound(cls: type[Message], f: dataclasses.Field, tensors: int = 0) -> Bound:
    """A field's bound, from its type in the schema (`tensors`: the named arrays a Weights spec implies)."""
    spec = f.metadata.get("spec")
    if isinstance(spec, Image):
        return Bound(1, 0, MAX_JPEG_BYTES if spec.codec == "jpeg" else MAX_PNG_BYTES)
    if isinstance(spec, Array):  # {dtype: str, shape: [d0, ...], data: bin}
        return Bound(7 + len(spec.shape), 2, cls.MAX_BYTES)
    if f.name == "spec":
        return Bound(MAX_SPEC_NODES, MAX_SPEC_DEPTH, 0)
    if f.name == "params":  # {name: array map} with one entry per tensor of the spec; an int8 one has scale too
        return Bound(1 + tensors * (1 + 9 + MAX_PARAM_DIMS), 3, cls.MAX_BYTES)
    return Bound(1, 0, 0)


class _Reader:
    """One msgpack payload read object by object: each container's length is checked against the budget
    left before any of its entries is built, each string and binary's length before it is copied."""

    def __init__(self, data: bytes, max_bin: int) -> None:
        self.data = data
        # Read from a file over the bytes (no copy), 64 KiB at a time: a payload refused after its first
        # objects is never copied whole. The unpacker's own limits are a second guard behind the budgets.
        self._u = msgpack.Unpacker(io.BytesIO(data), read_size=READ_SIZE, raw=False, use_list=True,
                                   max_buffer_size=max(len(data), READ_SIZE), max_str_len=MAX_STRING,
                                   max_bin_len=max_bin, max_array_len=MAX_SPEC_NODES, max_map_len=MAX_SPEC_NODES,
                                   max_ext_len=0)

    def tell(self) -> int:
        return self._u.tell()

    def map_header(self, name: str, most: int) -> int:
        if self._tag(name) not in _MAP_TAGS:
            raise DecodeError(f"{name}: expected a map")
        n = self._call(name, self._u.read_map_header)
        if n > most:
            raise DecodeError(f"{name}: map of {n} entries, at most {most} expected")
        return n

    def key(self, name: str) -> str:
        tag = self._tag(name)
        if not (0xA0 <= tag <= 0xBF or tag in (0xD9, 0xDA, 0xDB)):
            raise DecodeError(f"{name}: map keys must be strings")
        return self._scalar(name, tag, 0)

    def value(self, name: str, bound: Bound) -> Any:
        """One value of at most `bound.objects` objects nested at most `bound.depth` deep."""
        return self._read(name, [bound.objects], bound.depth, bound.binary)

    def end(self) -> None:
        if self.tell() != len(self.data):
            raise DecodeError(f"payload: {len(self.data) - self.tell()} bytes after the message")

    def _read(self, name: str, left: list[int], depth: int, max_bin: int) -> Any:
        left[0] -= 1
        if left[0] < 0:
            raise DecodeError(f"{name}: more msgpack objects than its schema allows")
        tag = self._tag(name)
        if tag not in _MAP_TAGS and tag not in _ARRAY_TAGS:
            return self._scalar(name, tag, max_bin)
        if depth <= 0:
            raise DecodeError(f"{name}: nested deeper than its schema allows")
        is_map = tag in _MAP_TAGS
        n = self._call(name, self._u.read_map_header if is_map else self._u.read_array_header)
        if n * (2 if is_map else 1) > left[0]:
            raise DecodeError(f"{name}: a container of {n} entries exceeds what its schema allows")
        if not is_map:
            return [self._read(f"{name}[{i}]", left, depth - 1, max_bin) for i in range(n)]
        out: dict[str, Any] = {}
        for _ in range(n):
            left[0] -= 1
            key = self.key(name)
            if key in out:
                raise DecodeError(f"{name}: duplicate key {key!r}")
            out[key] = self._read(f"{name}.{key}", left, depth - 1, max_bin)
        return out

    def _scalar(self, name: str, tag: int, max_bin: int) -> Any:
        if tag in _EXT_TAGS:
            raise DecodeError(f"{name}: msgpack extension types are not part of the protocol")
        kind, n = ("string", tag & 0x1F) if 0xA0 <= tag <= 0xBF else self._length(tag)
        if kind == "string" and n > MAX_STRING:
            raise DecodeError(f"{name}: string of {n} bytes exceeds {MAX_STRING}")
        if kind == "binary" and n > max_bin:
            raise DecodeError(f"{name}: binary of {n} bytes exceeds {max_bin}")
        return self._call(name, self._u.unpack)

    def _length(self, tag: int) -> tuple[str, int]:
        kind, width = _LENGTH_BYTES.get(tag, ("", 0))
        pos = self.tell() + 1
        return kind, int.from_bytes(self.data[pos : pos + width], "big")

    def _tag(self, name: str) -> int:
        pos = self.tell()
        if pos >= len(self.data):
            raise DecodeError(f"{name}: payload truncated")
        return self.data[pos]

    def _call(self, name: str, read: Callable[[], Any]) -> Any:
        try:
            return read()
        except Exception as exc:  # msgpack raises a handful of types for malformed input
            raise DecodeError(f"{name}: not msgpack ({type(exc).__name__}: {exc})") from None


def _payload(data: Any, limit: int) -> bytes:
    if not isinstance(data, bytes | bytearray | memoryview):
        raise DecodeError(f"payload: expected bytes, got {type(data).__name__}")
    if len(data) > limit:
        raise DecodeError(f"payload: {len(data)} bytes exceeds the limit of {limit}")
    return bytes(data)


def _check_header(cls: type[Message], key: str, value: Any) -> None:
    if key == "v" and (isinstance(value, bool) or value not in cls.VERSIONS):
        versions = " and ".join(map(str, cls.VERSIONS))
        raise DecodeError(f"v: unknown protocol version {value!r} of {cls.__name__} (this side reads {versions})")
    if key == "k" and value != cls.__name__:
        raise DecodeError(f"k: expected a {cls.__name__} message, got {value!r}")


def _params_bound(cls: type[Message], f: dataclasses.Field, obj: dict[str, Any], reader: _Reader) -> Bound:
    """Before any array of a Weights message is read: its spec must have come, and the bytes left must fit
    the parameters that spec implies (4 bytes each) plus the tensors' names and headers."""
    if "spec" not in obj:
        raise DecodeError("params: must follow spec (the spec bounds them)")
    params, tensors = netspec.param_count(obj["spec"]), netspec.tensor_count(obj["spec"])
    most = 4 * params + tensors * WEIGHTS_TENSOR_OVERHEAD + WEIGHTS_FIELDS_OVERHEAD
    left = len(reader.data) - reader.tell()
    if left > most:
        raise DecodeError(f"params: {left} bytes for a spec of {params} parameters in {tensors} arrays "
                          f"(at most {most})")
    return dataclasses.replace(field_bound(cls, f, tensors), binary=4 * params)


def _read_fields(cls: type[Message], reader: _Reader) -> dict[str, Any]:
    fields = {f.name: f for f in wire_fields(cls)}
    # More entries than fields: a key repeats or is unknown, and that ends the read at once (so the
    # first entries, "k" among them, still say when it is another type of message).
    n = reader.map_header("payload", MAX_SPEC_NODES)
    obj: dict[str, Any] = {}
    header: dict[str, Any] = {}
    for _ in range(n):
        key = reader.key("payload")
        if key in obj or key in header:
            raise DecodeError(f"{key}: duplicate field")
        if key in ("k", "v"):
            header[key] = reader.value(key, Bound(1, 0, 0))
            _check_header(cls, key, header[key])
            continue
        f = fields.get(key)
        if f is None:
            raise DecodeError(f"{key}: unknown field of {cls.__name__}")
        if key == "params":
            bound = _params_bound(cls, f, obj, reader)
            value = reader.value(key, bound)
            if cls is Weights:
                obj[key], obj["codes"] = _decode_params(value, bound.binary)
            else:
                obj[key] = _decode_delta_params(value, bound.binary)
        else:
            obj[key] = _decode_field(cls, f, reader.value(key, field_bound(cls, f)))
    reader.end()
    for key in ("v", "k"):
        _check_header(cls, key, header.get(key))
    _check_versioned(cls, obj, header["v"])
    missing = [name for name in fields if name not in obj and fields[name].metadata.get("since", 0) <= header["v"]]
    if missing:
        raise DecodeError(f"{missing[0]}: missing field of {cls.__name__}")
    return obj


def _check_versioned(cls: type[Message], obj: dict[str, Any], version: int) -> None:
    """A field of a later schema version than the message's is refused; a Weights message of v1 is all
    float32 (the int8 form came with v2)."""
    for f in wire_fields(cls):
        if f.name in obj and f.metadata.get("since", 0) > version:
            raise DecodeError(f"{f.name}: a field of {cls.__name__} v{f.metadata['since']}, the message says "
                              f"v{version}")
    if obj.get("codes") and version < Q8_VERSION:
        raise DecodeError(f"params: int8 tensors need Weights v{Q8_VERSION}, the message says v{version}")


@functools.cache
def _small_limits(cls: type[Message]) -> dict[str, int]:
    """msgpack's container limits for `cls`, from the schema: the largest message map (so that another type's
    message is still told apart by its "k"), the highest array rank of `cls`."""
    fields = dataclasses.fields(cls)
    rank = max([len(f.metadata["spec"].shape) for f in fields if isinstance(f.metadata.get("spec"), Array)] + [0])
    entries = max(len(dataclasses.fields(t)) + 2 for t in MESSAGE_TYPES.values())
    return {"max_map_len": entries, "max_array_len": rank, "max_str_len": cls.MAX_BYTES,
            "max_bin_len": cls.MAX_BYTES, "max_ext_len": 0}


def _small_fields(cls: type[Message], data: bytes) -> dict[str, Any]:
    """A payload of at most SMALL_BYTES in one msgpack call: it cannot hold more objects than bytes, so the
    schema's container limits are bound enough, and this is 5x faster than reading it object by object."""
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True, **_small_limits(cls))
    except Exception as exc:  # msgpack raises a handful of types for malformed input
        raise DecodeError(f"payload: not a msgpack message ({type(exc).__name__}: {exc})") from None
    if not isinstance(obj, dict):
        raise DecodeError(f"payload: expected a map, got {type(obj).__name__}")
    _check_header(cls, "k", obj.get("k"))
    _check_header(cls, "v", obj.get("v"))
    fields = {f.name: f for f in wire_fields(cls)}
    unknown = sorted(set(obj) - set(fields) - {"k", "v"}, key=str)
    if unknown:
        raise DecodeError(f"{unknown[0]}: unknown field of {cls.__name__}")
    missing = [name for name in fields if name not in obj]
    if missing:
        raise DecodeError(f"{missing[0]}: missing field of {cls.__name__}")
    return {name: _decode_field(cls, f, obj[name]) for name, f in fields.items()}


def message_kind(data: Any) -> str:
    """The type tag `k` of a payload whose first entry is it (as `encode` writes), else "": which type to decode
    a key's payload as, when a key carries more than one (weights: Weights and WeightsDelta)."""
    if not isinstance(data, bytes | bytearray | memoryview) or not data:
        return ""
    reader = _Reader(bytes(data[:READ_SIZE]), MAX_STRING)
    try:
        reader.map_header("payload", MAX_SPEC_NODES)
        if reader.key("payload") != "k":
            return ""
        kind = reader.value("k", Bound(1, 0, 0))
    except DecodeError:
        return ""
    return kind if isinstance(kind, str) else ""


def decode(data: Any, cls: type[M]) -> M:
    """Bytes → a validated message of type `cls`, or `DecodeError` saying why not."""
    data = _payload(data, cls.MAX_BYTES)
    small = cls.MAX_BYTES <= SMALL_BYTES
    msg = cls(**(_small_fields(cls, data) if small else _read_fields(cls, _Reader(data, cls.MAX_BYTES))))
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
    if isinstance(msg, Weights | WeightsDelta) and msg.version < 0:
        raise DecodeError("version: must be >= 0")
    if isinstance(msg, Weights) and msg.keyframe > msg.version:
        raise DecodeError(f"keyframe: {msg.keyframe} is after the version {msg.version}")
    if isinstance(msg, WeightsDelta) and not 0 <= msg.keyframe <= msg.base < msg.version:
        raise DecodeError(f"base/keyframe: a delta needs 0 <= keyframe <= base < version, got keyframe "
                          f"{msg.keyframe}, base {msg.base}, version {msg.version}")
