"""Fuzzing the decoder: whatever arrives, it returns a valid message or raises DecodeError.

Each message type gets >= 2,000 examples: random bytes, and valid messages with fields removed,
retyped, resized, NaN/inf injected, huge lengths, truncated or bit-flipped, or with a field replaced by a
container bomb, deep nesting or a map of many keys. Allocation is measured with tracemalloc and must
stay proportional to the input, never to what the input claims. The hostile payloads at each key's
limit (common/hostile.py: up to 33 MB) are refused with a peak allocation under 4 MB.
"""

from __future__ import annotations

import math
import tracemalloc

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pvp4real.common import hostile
from pvp4real.common import protocol as p
from tests.messages import examples

EXAMPLES_PER_TYPE = 2000
DELTA_PARAMS = 73_000  # the follow policy's parameters (netspec.param_count): what a delta of it inflates to
FUZZ = settings(max_examples=EXAMPLES_PER_TYPE, deadline=None, suppress_health_check=list(HealthCheck),
                derandomize=True, database=None)

junk_values = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1), st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=300), st.binary(max_size=64), st.lists(st.integers(-(2**63), 2**63 - 1), max_size=5),
    st.dictionaries(st.text(max_size=5), st.integers(-(2**63), 2**63 - 1), max_size=3),
    st.just({"dtype": "float32", "shape": [2**40], "data": b"\0" * 8}),
    st.just({"dtype": "float32", "shape": [-1, 2], "data": b""}),
    st.just({"dtype": "object", "shape": [2], "data": b"\0" * 16}),
)


def _mutate_array(arr: dict, draw: st.DrawFn) -> dict:
    arr = dict(arr)
    what = draw(st.sampled_from(["shape", "data", "dtype", "nan", "drop", *(["scale"] if "scale" in arr else [])]))
    if what == "scale":  # the int8 form's scales: another length, or a NaN, infinite or negative one
        n = len(arr["scale"]) // 4
        bad = np.frombuffer(arr["scale"], "<f4").copy()
        bad[draw(st.integers(0, n - 1))] = draw(st.sampled_from([np.nan, np.inf, -1.0, 3e38]))
        arr["scale"] = draw(st.sampled_from([bad.tobytes(), bad.tobytes()[:-4], b""]))
    elif what == "shape":
        arr["shape"] = draw(st.lists(st.integers(-3, 2**40), max_size=4))
    elif what == "data":
        key = "zdata" if "zdata" in arr else "data"  # a delta's zlib stream: junk, or another stream's bytes
        arr[key] = draw(st.binary(max_size=2 * len(arr[key]) + 8))
    elif what == "dtype":
        arr["dtype"] = draw(st.sampled_from(["float64", "int8", "<f4", "", "uint8", "float16"]))
    elif what == "nan" and arr["dtype"] in ("float32", "float64") and arr["data"] \
            and len(arr["data"]) % np.dtype(arr["dtype"]).itemsize == 0:
        bad = np.frombuffer(arr["data"], arr["dtype"]).copy()
        bad[draw(st.integers(0, bad.size - 1))] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
        arr["data"] = bad.tobytes()
    else:
        arr.pop(draw(st.sampled_from(sorted(arr))))
    return arr


@st.composite
def mutated(draw: st.DrawFn, name: str) -> bytes:
    """A valid message with one or more fields removed, retyped, resized or poisoned, then re-packed."""
    obj = msgpack.unpackb(BASES[name], raw=False)
    for _ in range(draw(st.integers(1, 3))):
        key = draw(st.sampled_from(sorted(obj)))
        how = draw(st.sampled_from(["remove", "retype", "array", "nan", "long"]))
        if how == "remove":
            obj.pop(key)
        elif how == "array" and isinstance(obj[key], dict) and "dtype" in obj[key]:
            obj[key] = _mutate_array(obj[key], draw)
        elif how == "array" and key == "params" and isinstance(obj[key], dict) and obj[key] \
                and all(isinstance(v, dict) and "dtype" in v for v in obj[key].values()):
            name = draw(st.sampled_from(sorted(obj[key])))
            obj[key] = {**obj[key], name: _mutate_array(obj[key][name], draw)}
        elif how == "nan":
            obj[key] = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
        elif how == "long":
            obj[key] = draw(st.sampled_from(["x" * 5000, b"\xff" * 5000, list(range(2000))]))
        else:
            obj[key] = draw(junk_values)
    return msgpack.packb(obj, use_bin_type=True)


@st.composite
def damaged(draw: st.DrawFn, name: str) -> bytes:
    """Valid bytes truncated, bit-flipped or given a huge length header."""
    data = bytearray(BASES[name])
    how = draw(st.sampled_from(["truncate", "flip", "huge_bin", "prefix"]))
    if how == "truncate":
        return bytes(data[: draw(st.integers(0, len(data) - 1))])
    if how == "flip":
        for _ in range(draw(st.integers(1, 8))):
            data[draw(st.integers(0, len(data) - 1))] ^= 1 << draw(st.integers(0, 7))
        return bytes(data)
    if how == "huge_bin":
        return b"\xc6\xff\xff\xff\xf0" + bytes(data[:64])  # bin32 claiming ~4 GB
    return draw(st.binary(min_size=1, max_size=8)) + bytes(data)


BOMB_UNITS = {"bomb": (b"\x90", b"\xdd"), "nest": (b"\x91", b""), "keys": (b"\xa1a\xc0", b"\xdf")}


@st.composite
def bombed(draw: st.DrawFn, name: str) -> bytes:
    """A valid message with one field (at its place in the map) replaced by a container bomb, deep nesting
    or a map of many keys, of up to min(the type's limit, 256 KB)."""
    obj = msgpack.unpackb(BASES[name], raw=False)
    key = draw(st.sampled_from(sorted(obj)))
    what = draw(st.sampled_from(sorted(BOMB_UNITS)))
    unit, header = BOMB_UNITS[what]
    size = draw(st.integers(1, min(TYPES[name].MAX_BYTES, 1 << 18) // len(unit)))
    bomb = (unit * size + b"\x90") if what == "nest" else header + size.to_bytes(4, "big") + unit * size
    before, after = {k: v for k, v in obj.items() if k < key}, {k: v for k, v in obj.items() if k > key}
    head = b"\xdf" + len(obj).to_bytes(4, "big")
    pack = lambda d: b"".join(msgpack.packb(k) + msgpack.packb(v, use_bin_type=True) for k, v in d.items())  # noqa: E731
    return head + pack(before) + msgpack.packb(key) + bomb + pack(after)


def _delta_example() -> bytes:
    """A follow policy's second version as a delta against its keyframe (common/weights_delta.py)."""
    from pvp4real.bench import weights_wire
    from pvp4real.common.weights_delta import DeltaEncoder

    encoder, msg = DeltaEncoder(), weights_wire.spread_policy("follow")
    encoder.encode(msg)
    return encoder.encode(weights_wire.drifted(msg, np.random.default_rng(0), 2))[0]


def payloads(name: str) -> st.SearchStrategy[bytes]:
    return st.one_of(st.binary(max_size=512), mutated(name), damaged(name), bombed(name))


def decode_within_budget(data: bytes, cls: type[p.Message]) -> None:
    tracemalloc.start()
    try:
        try:
            msg = p.decode(data, cls)
        except p.DecodeError as exc:
            assert str(exc)
            msg = None
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    # proportional to what arrived: raw bytes, their unpacked copy, decoded arrays/images; a delta's zlib
    # streams also inflate, to at most its spec's parameters (the follow policy's: 1 B each, counted at 4)
    inflated = 4 * DELTA_PARAMS if cls is p.WeightsDelta else 0
    assert peak <= 4 * len(data) + 200_000 + inflated, (peak, len(data))
    assert peak <= cls.MAX_BYTES + 200_000
    if msg is not None:
        assert isinstance(msg, cls)
        assert p.decode(p.encode(msg), cls) is not None  # what is accepted is valid again


BASES = {name: p.encode(msg, weights_form="q8" if name == "WeightsQ8" else "float32")
         for name, msg in examples().items()}
BASES["WeightsDelta"] = _delta_example()
TYPES = {"Step": p.Step, "StepBox": p.Step, "Takeover": p.Takeover, "Weights": p.Weights, "WeightsQ8": p.Weights,
         "WeightsDelta": p.WeightsDelta, "Status": p.Status, "SimState": p.SimState}


@pytest.mark.slow
@pytest.mark.parametrize("name", ["Step", "Takeover", "Weights", "WeightsQ8", "WeightsDelta", "Status", "SimState"])
def test_decoder_raises_only_decode_error(name: str) -> None:
    cls = TYPES[name]
    runs = []

    @FUZZ
    @given(payloads(name))
    def run(data: bytes) -> None:
        runs.append(len(data))
        decode_within_budget(data, cls)

    run()
    assert len(runs) >= EXAMPLES_PER_TYPE, f"only {len(runs)} examples ran"


@pytest.mark.slow
def test_box_step_fuzz() -> None:
    @settings(max_examples=500, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
    @given(payloads("StepBox"))
    def run(data: bytes) -> None:
        decode_within_budget(data, p.Step)

    run()


HOSTILE = hostile.payloads()  # built once (a few seconds: the inflate bomb), at import


@pytest.mark.parametrize("name", sorted(HOSTILE))
def test_hostile_payloads_at_each_keys_limit_are_refused_without_building_them(name: str) -> None:
    cls, data = HOSTILE[name]
    assert len(data) <= cls.MAX_BYTES
    tracemalloc.start()
    try:
        with pytest.raises(p.DecodeError):
            p.decode(data, cls)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    # proportional to what arrived, and never 4 MB: the 33 MB Weights bombs are not even copied whole
    # (an unbounded unpack of them built tens of millions of objects: gigabytes, seconds)
    assert peak <= min(4 * len(data) + 200_000, 4 << 20), (name, peak, len(data))
