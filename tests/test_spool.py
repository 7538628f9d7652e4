"""The on-disk Step spool: FIFO, exactly once, bounded, survives a restart of the actor."""

from __future__ import annotations

from pathlib import Path

from pvp4real.actor.spool import Spool


def test_records_come_out_in_order_exactly_once(tmp_path: Path) -> None:
    spool = Spool(tmp_path, max_bytes=1 << 20, segment_bytes=100)
    records = [f"step-{i}".encode() * (i % 7 + 1) for i in range(50)]
    for r in records[:30]:
        spool.append(r)
    got: list[bytes] = []
    assert spool.drain(got.append) == 30
    for r in records[30:]:
        spool.append(r)
    spool.drain(got.append)
    assert got == records and len(spool) == 0 and spool.drain(got.append) == 0
    assert not list(tmp_path.glob("*.spool"))


def test_bound_drops_the_oldest_segments_and_counts_them(tmp_path: Path) -> None:
    spool = Spool(tmp_path, max_bytes=1000, segment_bytes=200)
    for i in range(100):
        spool.append(i.to_bytes(4, "little") * 10)
    got: list[bytes] = []
    spool.drain(got.append)
    indices = [int.from_bytes(r[:4], "little") for r in got]
    assert spool.dropped > 0 and spool.dropped + len(got) == 100
    assert indices == list(range(spool.dropped, 100))  # what is left is the newest, still in order


def test_a_new_spool_on_the_same_folder_delivers_what_a_previous_run_left(tmp_path: Path) -> None:
    first = Spool(tmp_path, max_bytes=1 << 20, segment_bytes=64)
    for i in range(10):
        first.append(bytes([i]) * 20)
    with open(sorted(tmp_path.glob("*.spool"), key=lambda p: int(p.stem))[-1], "ab") as f:
        f.write(b"\x40\x00\x00\x00partial")  # a record cut short by a crash
    second = Spool(tmp_path, max_bytes=1 << 20, segment_bytes=64)
    assert len(second) == 10
    got: list[bytes] = []
    second.drain(got.append)
    assert got == [bytes([i]) * 20 for i in range(10)]
