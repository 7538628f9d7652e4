"""Codec: every message round-trips; images within a stated error; the Step fits its byte budget."""

from __future__ import annotations

import dataclasses
import zlib

import msgpack
import numpy as np
import pytest

from pvp4real.common import protocol as p
from pvp4real.common.bench_codec import rgbd_steps
from tests.messages import corridor_frame, examples

JPEG_MEAN_ABS_ERROR = 4.0  # grey levels, at quality 90, on the fake world's frames
DEPTH_MAX_ERROR_M = p.DEPTH_QUANTUM_M / 2 + 1e-6  # PNG-16 is lossless; depth is rounded to the quantum


def assert_same(a: p.Message, b: p.Message, skip: tuple[str, ...] = ()) -> None:
    assert type(a) is type(b)
    for f in dataclasses.fields(a):
        if f.name in skip:
            continue
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), f.name
        elif isinstance(x, dict) and f.name == "params":
            assert x.keys() == y.keys()
            for k in x:
                assert x[k].tobytes() == y[k].tobytes() and x[k].shape == y[k].shape
        else:
            assert x == y, f.name


@pytest.mark.parametrize("name", ["StepBox", "Takeover", "Weights", "Status", "SimState"])
def test_round_trip_is_exact(name: str) -> None:
    msg = examples()[name]
    assert_same(p.decode(p.encode(msg), type(msg)), msg)


def test_rgbd_step_round_trips_within_the_stated_error() -> None:
    rgb, depth = corridor_frame(3)
    msg = dataclasses.replace(examples()["Step"], rgb=rgb, depth=depth)
    back = p.decode(p.encode(msg, jpeg_quality=90), p.Step)
    assert_same(back, msg, skip=("rgb", "depth"))
    assert back.rgb.shape == (84, 84, 3) and back.rgb.dtype == np.uint8
    assert np.abs(back.rgb.astype(int) - rgb.astype(int)).mean() <= JPEG_MEAN_ABS_ERROR
    assert back.depth.dtype == np.float32
    assert np.abs(back.depth - depth).max() <= DEPTH_MAX_ERROR_M


def test_rgbd_step_is_within_12_kb_on_fake_world_frames() -> None:
    sizes = [len(step) for step in rgbd_steps(60, seed=1, jpeg_quality=90)]  # an expert-driven episode
    assert np.mean(sizes) <= 12_000, np.mean(sizes)
    assert max(sizes) <= 12_000, max(sizes)


def test_decoding_the_wrong_type_is_refused() -> None:
    with pytest.raises(p.DecodeError, match="expected a Takeover"):
        p.decode(p.encode(examples()["Status"]), p.Takeover)


def test_unknown_version_is_refused() -> None:
    obj = msgpack.unpackb(p.encode(examples()["Takeover"]))
    obj["v"] = 99
    with pytest.raises(p.DecodeError, match="unknown protocol version 99"):
        p.decode(msgpack.packb(obj), p.Takeover)


@pytest.mark.parametrize(
    ("field", "value", "reason"),
    [
        ("engaged", "yes", "engaged: expected true/false"),
        ("seq", 1.5, "seq: expected an integer"),
        ("t", float("nan"), "t: non-finite"),
        ("device", "x" * 300, "device: string of 300"),
        ("a_h", {"dtype": "float32", "shape": [3], "data": b"\0" * 12}, "a_h: dimension 0 is 3"),
        ("a_h", {"dtype": "float64", "shape": [2], "data": b"\0" * 16}, "a_h: dtype 'float64'"),
        ("a_h", {"dtype": "float32", "shape": [2], "data": np.array([2.0, 0], np.float32).tobytes()}, "outside"),
        ("a_h", {"dtype": "float32", "shape": [2], "data": np.array([np.nan, 0], np.float32).tobytes()}, "NaN"),
        ("extra", 1, "extra: unknown field"),
    ],
)
def test_bad_takeover_fields_give_a_readable_reason(field: str, value: object, reason: str) -> None:
    obj = msgpack.unpackb(p.encode(examples()["Takeover"]))
    obj[field] = value
    with pytest.raises(p.DecodeError, match=reason.replace("(", r"\(")):
        p.decode(msgpack.packb(obj), p.Takeover)


def test_missing_field_is_named() -> None:
    obj = msgpack.unpackb(p.encode(examples()["Status"]))
    del obj["mode"]
    with pytest.raises(p.DecodeError, match="mode: missing field"):
        p.decode(msgpack.packb(obj), p.Status)


def test_oversized_payload_is_refused_before_parsing() -> None:
    with pytest.raises(p.DecodeError, match="exceeds the limit"):
        p.decode(b"\x90" * (p.Takeover.MAX_BYTES + 1), p.Takeover)


def test_huge_declared_array_is_refused_without_allocating() -> None:
    obj = msgpack.unpackb(p.encode(examples()["Weights"]))
    obj["params"]["mu.0.weight"]["shape"] = [2**31, 2**31]
    with pytest.raises(p.DecodeError, match="exceeds the limit"):
        p.decode(msgpack.packb(obj), p.Weights)


def test_image_claiming_huge_dimensions_is_refused_before_decoding() -> None:
    obj = msgpack.unpackb(p.encode(examples()["Step"]))
    png = bytearray(obj["depth"])
    png[16:24] = (60000).to_bytes(4, "big") * 2
    png[29:33] = zlib.crc32(png[12:29]).to_bytes(4, "big")  # a well-formed chunk: only its size is wrong
    obj["depth"] = bytes(png)
    with pytest.raises(p.DecodeError, match="exceeds 512 per side"):
        p.decode(msgpack.packb(obj), p.Step)


def test_rgb_without_depth_is_refused() -> None:
    obj = msgpack.unpackb(p.encode(examples()["Step"]))
    obj["depth"] = None
    with pytest.raises(p.DecodeError, match="both frames"):
        p.decode(msgpack.packb(obj), p.Step)
