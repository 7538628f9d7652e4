"""Codec: every message round-trips; images within a stated error; the Step fits its byte budget."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import zlib

import msgpack
import numpy as np
import pytest

from pvp4real.bench.codec import rgbd_steps
from pvp4real.common import images
from pvp4real.common import protocol as p
from tests.messages import corridor_frame, examples

JPEG_MEAN_ABS_ERROR = 4.0  # grey levels, at quality 90, on the fake world's frames
DEPTH_MAX_ERROR_M = images.DEPTH_QUANTUM_M / 2 + 1e-6  # PNG-16 is lossless; depth is rounded to the quantum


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


LIGHT = """
import sys
import numpy as np
from pvp4real.common.protocol import decode, encode, Status, Takeover
for msg in (Takeover(engaged=True, a_h=np.zeros(2, np.float32), teleop="t"), Status(mode="human")):
    assert decode(encode(msg), type(msg)).seq == 0
print("HEAVY", sorted(m for m in sys.modules if m.split(".")[0] in ("cv2", "torch")))
"""


@pytest.mark.slow
def test_decoding_takeovers_loads_neither_opencv_nor_torch() -> None:
    """The guard process decodes Takeovers: it must stay light (the image codec is imported by Steps only)."""
    out = subprocess.run([sys.executable, "-c", LIGHT], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "HEAVY []", out.stdout + out.stderr


@pytest.mark.parametrize("cls", [p.Takeover, p.Status])
def test_the_largest_valid_small_message_fits_its_limit(cls: type[p.Message]) -> None:
    """Every string at MAX_STRING bytes of 4-byte characters, every number at its widest encoding."""
    big = "\U0001f600" * (p.MAX_STRING // 4)
    values = {"str": big, "int": -(2**63), "float": 1e300, "bool": True}
    fields = {f.name: values[f.type] for f in dataclasses.fields(cls) if f.type in values}
    if cls is p.Status:
        fields["mode"] = "stopped"
    msg = cls(**fields, **({"a_h": np.array([1.0, -1.0], np.float32)} if cls is p.Takeover else {}))
    data = p.encode(msg)
    assert len(data) <= cls.MAX_BYTES, (len(data), cls.MAX_BYTES)
    assert p.decode(data, cls).robot == big


def test_weights_params_before_their_spec_are_refused() -> None:
    obj = msgpack.unpackb(p.encode(examples()["Weights"]))
    reordered = {k: obj[k] for k in obj if k != "spec"} | {"spec": obj["spec"]}
    with pytest.raises(p.DecodeError, match="params: must follow spec"):
        p.decode(msgpack.packb(reordered), p.Weights)


def test_weights_bigger_than_their_spec_implies_are_refused_before_reading_arrays() -> None:
    msg = examples()["Weights"]
    msg.params["mu.0.weight"] = np.zeros((8, 25 * 400), np.float32)  # 320 KB for a spec of 226 parameters
    with pytest.raises(p.DecodeError, match=r"params: \d+ bytes for a spec of 226 parameters in 4 arrays"):
        p.decode(p.encode(msg), p.Weights)


def test_weights_with_a_spec_over_the_limits_are_refused_at_decode() -> None:
    msg = examples()["Weights"]
    msg.spec = {**msg.spec, "hidden": [4096, 4096, 4096]}
    with pytest.raises(p.DecodeError, match=r"spec: policy spec: \d+ parameters exceed"):
        p.decode(p.encode(msg), p.Weights)


def test_duplicate_keys_and_trailing_bytes_are_refused() -> None:
    data = p.encode(examples()["StepBox"])
    with pytest.raises(p.DecodeError, match="bytes after the message"):
        p.decode(data + b"\xc0", p.Step)
    obj = msgpack.unpackb(data)
    body = b"".join(msgpack.packb(k) + msgpack.packb(v) for k, v in obj.items())
    dup = b"\xdf" + (len(obj) + 1).to_bytes(4, "big") + body + msgpack.packb("robot") + msgpack.packb("x")
    with pytest.raises(p.DecodeError, match="robot: duplicate field"):
        p.decode(dup, p.Step)


def test_weights_label_is_the_counter_and_the_epochs_last_digits() -> None:
    from pvp4real.common.protocol import WEIGHTS_COUNTER_BITS, weights_label

    assert weights_label((1_797_654_692 << WEIGHTS_COUNTER_BITS) + 412) == "v412 e4692"
    assert weights_label(7) == "v7 e0000" and weights_label(-1) == "none"
