"""Hostile payloads at each key's size limit: what the decoder must refuse quickly (tests, `bench hostile`).

Each generator returns raw bytes that start like a real message of the type (its `k` and `v`) so that
the decoder gets past the header, then put the attack where a field is: a container bomb (millions of
empty arrays), deep nesting, a map of many keys, an absurd spec or shape, a delta's zlib stream that inflates
to 128 MiB, and, for Steps, image headers that lie (a JPEG TEM marker hiding a 16384x16384 frame, a PNG whose
IDAT inflates to a gigabyte).
"""

from __future__ import annotations

import dataclasses
import struct
import zlib
from collections.abc import Callable

import msgpack
import numpy as np

from pvp4real.common import netspec
from pvp4real.common import protocol as p


def _head(cls: type[p.Message], entries: int) -> bytes:
    """A map header of `entries` entries and the k/v entries of `cls`: the attack follows as the next key."""
    return (b"\xdf" + entries.to_bytes(4, "big") + msgpack.packb("k") + msgpack.packb(cls.__name__)
            + msgpack.packb("v") + msgpack.packb(p.PROTOCOL_VERSION))


def _fill(prefix: bytes, limit: int, unit: bytes, header: Callable[[int], bytes]) -> bytes:
    """`prefix`, then a container header for N units, then N units: exactly `limit` bytes (or just under)."""
    n = (limit - len(prefix) - 5) // len(unit)
    return prefix + header(n) + unit * n


def _array32(n: int) -> bytes:
    return b"\xdd" + n.to_bytes(4, "big")


def _map32(n: int) -> bytes:
    return b"\xdf" + n.to_bytes(4, "big")


def _first_field(cls: type[p.Message]) -> str:
    return dataclasses.fields(cls)[0].name


def container_bomb(cls: type[p.Message], field: str | None = None) -> bytes:
    """A field holding one array of as many empty arrays as the key's limit leaves room for."""
    prefix = _head(cls, 3) + msgpack.packb(field or _first_field(cls))
    return _fill(prefix, cls.MAX_BYTES, b"\x90", _array32)


def deep_nesting(cls: type[p.Message], field: str | None = None) -> bytes:
    """A field holding arrays nested as deep as the key's limit leaves room for."""
    prefix = _head(cls, 3) + msgpack.packb(field or _first_field(cls))
    depth = cls.MAX_BYTES - len(prefix) - 1
    return prefix + b"\x91" * depth + b"\x90"


def many_keys(cls: type[p.Message], field: str | None = None) -> bytes:
    """A field holding one map of as many one-letter keys (to nil) as the key's limit leaves room for."""
    prefix = _head(cls, 3) + msgpack.packb(field or _first_field(cls))
    return _fill(prefix, cls.MAX_BYTES, b"\xa1a\xc0", _map32)


def huge_spec_weights() -> bytes:
    """A Weights message whose spec declares a 134 M-parameter network (8 hidden layers of 4096)."""
    spec = {"version": netspec.SPEC_VERSION, "kind": "mlp", "obs_shape": [1024], "obs_dtype": "float32",
            "act_dim": 2, "hidden": [4096] * 8, "activation": "relu", "squash": "tanh"}
    return _weights(spec, {"mu.0.weight": np.zeros((4, 4), np.float32)})


def absurd_shape_weights() -> bytes:
    """A valid spec, and an array that declares 2^62 elements."""
    spec = _box_spec()
    arr = {"dtype": "float32", "shape": [2**31, 2**31], "data": b"\0" * 16}
    return msgpack.packb({"k": "Weights", "v": p.PROTOCOL_VERSION, "robot": "x", "t": 0.0, "seq": 0,
                          "policy": "p", "version": 1, "spec": spec, "spec_hash": "", "params": {"mu.0.weight": arr}})


def absurd_int8_weights() -> bytes:
    """A valid spec, and an int8 tensor that declares 2^62 values (256 GiB once decoded to float32)."""
    spec = _box_spec()
    arr = {"dtype": "int8", "shape": [2**31, 2**31], "data": b"\0" * 16, "scale": b"\0" * 16}
    return msgpack.packb({"k": "Weights", "v": p.Q8_VERSION, "robot": "x", "t": 0.0, "seq": 0, "policy": "p",
                          "version": 1, "spec": spec, "spec_hash": "", "params": {"mu.0.weight": arr}})


def oversized_int8_weights() -> bytes:
    """A valid small spec (73 k parameters) and an int8 tensor of 4 values a parameter: within the bytes the
    spec allows (4 a parameter), four times the float32 it may decode to."""
    big = np.ones((1140, 256), np.float32)
    return p.encode(p.Weights(robot="x", policy="p", version=1, spec=_box_spec(), spec_hash="",
                              params={"mu.0.weight": big}), weights_form="q8")


def oversized_weights() -> bytes:
    """A valid small spec (73 k parameters) followed by 16 MiB of arrays: more than that spec can hold."""
    big = np.zeros(4 << 20, np.float32)
    return _weights(_box_spec(), {"mu.0.weight": big})


def params_bomb_weights() -> bytes:
    """The largest spec the limits allow, then a params map of as many tiny entries as its bound leaves room for."""
    spec = {"version": netspec.SPEC_VERSION, "kind": "mlp", "obs_shape": [1024], "obs_dtype": "float32",
            "act_dim": 2, "hidden": [2048, 2048], "activation": "relu", "squash": "tanh"}
    assert netspec.check_spec(spec)
    limit = 4 * netspec.param_count(spec)
    prefix = (_head(p.Weights, 4) + msgpack.packb("spec") + msgpack.packb(spec) + msgpack.packb("params"))
    return _fill(prefix, limit, b"\xa1a\x90", _map32)


def _delta(params: dict[str, dict]) -> bytes:
    """A WeightsDelta of the box spec (73 k parameters) whose tensors are the given wire maps."""
    return msgpack.packb({"k": "WeightsDelta", "v": p.PROTOCOL_VERSION, "robot": "x", "t": 0.0, "seq": 0,
                          "policy": "p", "version": 2, "base": 1, "keyframe": 1, "spec": _box_spec(),
                          "spec_hash": "", "params": params}, use_bin_type=True)


def delta_zlib_bomb() -> bytes:
    """A delta whose 256x256 tensor's zlib stream (0.13 MB, within the spec's bytes) inflates to 128 MiB."""
    inflater = zlib.compressobj(9)
    chunk = b"\0" * (1 << 20)
    stream = b"".join(inflater.compress(chunk) for _ in range(128)) + inflater.flush()
    return _delta({"mu.2.weight": {"dtype": "int8", "shape": [256, 256], "zdata": stream}})


def delta_wrong_shape() -> bytes:
    """A delta whose tensor says 256x256 and whose differences inflate to 256x25 (another layer's)."""
    stream = zlib.compress(b"\0" * (256 * 25))
    return _delta({"mu.2.weight": {"dtype": "int8", "shape": [256, 256], "zdata": stream}})


def delta_absurd_shape() -> bytes:
    """A delta tensor that declares 2^62 differences (16 EiB once decoded to float32), with a tiny stream."""
    return _delta({"mu.2.weight": {"dtype": "int8", "shape": [2**31, 2**31], "zdata": zlib.compress(b"\0" * 16)}})


def _box_spec() -> dict:
    return {"version": netspec.SPEC_VERSION, "kind": "mlp", "obs_shape": [25], "obs_dtype": "float32",
            "act_dim": 2, "hidden": [256, 256], "activation": "relu", "squash": "tanh"}


def _weights(spec: dict, params: dict[str, np.ndarray]) -> bytes:
    msg = p.Weights(robot="x", policy="p", version=1, spec=spec, spec_hash="", params=params)
    return p.encode(msg)


# ---------------------------------------------------------------------------------------------------
# Images


def _jpeg(side: int = 8) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", np.full((side, side, 3), 128, np.uint8))
    assert ok
    return buf.tobytes()


def jpeg_segments(data: bytes) -> list[bytes]:
    """A JPEG's marker segments up to and including SOS, then the rest (entropy data and EOI) as one piece."""
    out, pos = [data[:2]], 2
    while True:
        marker = data[pos + 1]
        length = int.from_bytes(data[pos + 2 : pos + 4], "big")
        out.append(data[pos : pos + 2 + length])
        pos += 2 + length
        if marker == 0xDA:
            out.append(data[pos:])
            return out


def tem_jpeg(height: int = 16384, width: int = 16384) -> bytes:
    """The issue's bypass: SOI, TEM (a marker without a length), two bytes an old parser read as TEM's length
    (which skip the real frame header, 16384x16384, to an 8x8 decoy hidden in a comment), then a real image."""
    segments = jpeg_segments(_jpeg())
    sof = next(s for s in segments if s[1] == 0xC0)
    real = sof[:5] + struct.pack(">HH", height, width) + sof[9:]
    decoy = sof
    comment = b"\xff\xfe" + (2 + len(decoy)).to_bytes(2, "big") + decoy
    rest = b"".join(s for s in segments[1:] if s[1] != 0xC0)
    skip = 2 + len(real) + 4  # old parser: pos(TEM) + 2 + length lands on the decoy inside the comment
    return segments[0] + b"\xff\x01" + skip.to_bytes(2, "big") + real + comment + rest


def png_chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(body, zlib.crc32(kind)))


def png16(height: int, width: int, idat: bytes | None = None, extra: list[bytes] = ()) -> bytes:
    """A 16-bit greyscale PNG with the given IHDR size; `idat` (compressed) defaults to a zero image of it."""
    if idat is None:
        idat = zlib.compress(b"\0" * (height * (1 + 2 * width)))
    ihdr = struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + png_chunk(b"IHDR", ihdr) + b"".join(extra) + png_chunk(b"IDAT", idat)
            + png_chunk(b"IEND", b""))


def png_inflate_bomb() -> bytes:
    """An 84x84 depth PNG whose IDAT stream inflates to 512 MiB (a zlib bomb of 0.5 MB, within the PNG limit)."""
    inflater = zlib.compressobj(9)
    chunk = b"\0" * (1 << 20)
    stream = b"".join(inflater.compress(chunk) for _ in range(512)) + inflater.flush()
    return png16(84, 84, idat=stream)


def step_with_images(rgb: bytes, depth: bytes) -> bytes:
    """A valid Step's bytes with its compressed frames replaced."""
    msg = p.Step(robot="x", episode="e", a_n=np.zeros(2, np.float32))
    obj = msgpack.unpackb(p.encode(msg), raw=False)
    obj["rgb"], obj["depth"] = rgb, depth
    return msgpack.packb(obj, use_bin_type=True)


def payloads() -> dict[str, tuple[type[p.Message], bytes]]:
    """Every hostile payload: name -> (the type its key carries, bytes)."""
    out: dict[str, tuple[type[p.Message], bytes]] = {}
    for cls in (p.Takeover, p.Status, p.Step, p.SimState, p.Weights):
        name = cls.__name__
        out[f"{name} container bomb"] = cls, container_bomb(cls)
        out[f"{name} deep nesting"] = cls, deep_nesting(cls)
        out[f"{name} many keys"] = cls, many_keys(cls)
    out["Weights spec bomb"] = p.Weights, container_bomb(p.Weights, "spec")
    out["Weights huge spec"] = p.Weights, huge_spec_weights()
    out["Weights absurd shape"] = p.Weights, absurd_shape_weights()
    out["Weights oversized params"] = p.Weights, oversized_weights()
    out["Weights params bomb"] = p.Weights, params_bomb_weights()
    out["Weights int8 absurd shape"] = p.Weights, absurd_int8_weights()
    out["Weights int8 oversized"] = p.Weights, oversized_int8_weights()
    out["WeightsDelta zlib bomb"] = p.WeightsDelta, delta_zlib_bomb()
    out["WeightsDelta wrong shape"] = p.WeightsDelta, delta_wrong_shape()
    out["WeightsDelta absurd shape"] = p.WeightsDelta, delta_absurd_shape()
    out["WeightsDelta container bomb"] = p.WeightsDelta, container_bomb(p.WeightsDelta, "params")
    good_png = png16(84, 84)
    out["Step JPEG TEM 16384x16384"] = p.Step, step_with_images(tem_jpeg(), good_png)
    out["Step PNG 60000x60000"] = p.Step, step_with_images(_jpeg(84), png16(60000, 60000, idat=b""))
    out["Step PNG inflate bomb"] = p.Step, step_with_images(_jpeg(84), png_inflate_bomb())
    return out
