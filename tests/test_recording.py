"""MCAP recording: one channel per key, payloads as sent, readable after a kill, Foxglove views of Steps."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from pvp4real.common.protocol import Step, decode, encode
from pvp4real.common.recording import Recorder, read_records, record_step_for_foxglove


def nav_step(i: int) -> Step:
    rng = np.random.default_rng(i)
    return Step(robot="r0", episode="e", index=i, a_n=np.array([0.1, -0.2], np.float32),
                rgb=rng.integers(0, 255, (84, 84, 3), dtype=np.uint8),
                depth=rng.uniform(0, 10, (84, 84)).astype(np.float32))


def test_messages_come_back_per_key_and_schema_in_order(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    payloads = [encode(nav_step(i)) for i in range(3)]
    with Recorder(path) as rec:
        for p in payloads:
            rec.write("pvp4real/robot/r0/step", "Step", p)
        rec.write("pvp4real/robot/r0/status", "Status", b"x")
    got = list(read_records([path]))
    assert [(r.key, r.schema) for r in got] == [("pvp4real/robot/r0/step", "Step")] * 3 + [
        ("pvp4real/robot/r0/status", "Status")]
    assert [r.data for r in read_records([path], schema="Step")] == payloads
    with open(path, "rb") as f:  # a finished file has the summary standard readers seek with
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count == 4


def test_a_killed_writer_leaves_every_message_before_the_kill_readable(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    rec = Recorder(path)  # never closed: as if the process were killed
    for i in range(5):
        rec.write("k", "Step", bytes([i]) * 100)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:-50])  # ... in the middle of the last record
    assert [r.data[0] for r in read_records([path])] == [0, 1, 2, 3, 4]
    assert [r.data[0] for r in read_records([cut])] == [0, 1, 2, 3]


def test_foxglove_views_of_a_step(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    step = nav_step(7)
    data = encode(step)
    with Recorder(path) as rec:
        rec.write("pvp4real/robot/r0/step", "Step", data)
        record_step_for_foxglove(rec, "pvp4real/robot/r0/step", data)
    by_key = {r.key: r for r in read_records([path])}
    scalars = json.loads(by_key["pvp4real/robot/r0/step/scalars"].data)
    assert scalars["index"] == 7 and np.allclose(scalars["a_n"], [0.1, -0.2]) and scalars["a_h"] == []
    image = by_key["pvp4real/robot/r0/step/rgb"]
    assert image.schema == "foxglove.CompressedImage"
    jpeg = base64.b64decode(json.loads(image.data)["data"])
    assert jpeg[:2] == b"\xff\xd8" and decode(data, Step).rgb.shape == (84, 84, 3)
    assert [r.schema for r in read_records([path], schema="Step")] == ["Step"]
