"""The durable Step spool: every Step kept until acknowledged, consecutive seqs across restarts, bounded
with novice Steps dropped before human ones, a crash's cut record cut off."""

from __future__ import annotations

from pathlib import Path

import pytest

from pvp4real.actor.spool import Spool, SpoolLockedError, default_spool_dir


def send_all(spool: Spool) -> list[tuple[int, bytes]]:
    out = []
    while (entry := spool.next_to_send()) is not None:
        out.append((entry.seq, spool.read(entry)))
    return out


def test_steps_stay_until_the_watermark_covers_them_and_seqs_follow_each_other(tmp_path: Path) -> None:
    spool = Spool(tmp_path, max_bytes=1 << 20, segment_bytes=100)
    records = [f"step-{i}".encode() * (i % 7 + 1) for i in range(50)]
    for r in records[:30]:
        spool.append(r)
    sent = send_all(spool)
    assert [s for s, _ in sent] == list(range(1, 31)) and [d for _, d in sent] == records[:30]
    assert len(spool) == 30  # sent is not delivered: nothing leaves before the watermark
    assert spool.acknowledge(10) == 10 and len(spool) == 20 and spool.inflight[0].seq == 11
    for r in records[30:]:
        spool.append(r)
    sent += send_all(spool)
    assert [d for _, d in sent] == records and [s for s, _ in sent] == list(range(1, 51))
    spool.acknowledge(50)
    assert len(spool) == 0 and spool.delivered == 50
    assert len(list(tmp_path.glob("*.spool"))) <= 1  # only the segment being written stays


def test_a_restart_replays_what_is_not_acknowledged_keeping_seqs_and_never_reusing_one(tmp_path: Path) -> None:
    first = Spool(tmp_path, max_bytes=1 << 20, segment_bytes=64)
    for i in range(10):
        first.append(bytes([i]) * 20, human=i % 3 == 0)
    sent = [first.next_to_send() for _ in range(6)]
    first.acknowledge(4)
    first.close()
    second = Spool(tmp_path, max_bytes=1 << 20, segment_bytes=64)
    assert len(second) == 6 and second.replayed == 6
    assert [e.seq for e in second.inflight] == [5, 6]  # in flight before: same seqs, sent again
    assert [second.read(e) for e in second.inflight] == [bytes([4]) * 20, bytes([5]) * 20]
    rest = send_all(second)
    assert rest == [(7 + k, bytes([6 + k]) * 20) for k in range(4)]
    assert [e.human for e in second.inflight] == [False, False, True, False, False, True]
    second.acknowledge(10)
    second.close()
    third = Spool(tmp_path, max_bytes=1 << 20, segment_bytes=64)  # everything delivered, segments gone
    third.append(b"new")
    assert len(third) == 1 and third.next_to_send().seq == 11 and sent[0].seq == 1
    third.close()


def test_a_record_cut_by_a_crash_is_cut_off(tmp_path: Path) -> None:
    first = Spool(tmp_path, max_bytes=1 << 20, segment_bytes=1 << 20)
    for i in range(5):
        first.append(bytes([i]) * 20)
    first.close()
    with open(tmp_path / "0.spool", "ab") as f:
        f.write(b"\x40\x00\x00\x00\xff\xff")  # a header cut short
    second = Spool(tmp_path, max_bytes=1 << 20)
    assert len(second) == 5
    second.append(b"after")
    assert [d for _, d in send_all(second)] == [bytes([i]) * 20 for i in range(5)] + [b"after"]


def test_bound_drops_oldest_novice_steps_first_then_human_never_in_flight(tmp_path: Path) -> None:
    spool = Spool(tmp_path, max_bytes=1000, segment_bytes=200)
    spool.append(b"F" * 40)
    in_flight = spool.next_to_send()
    for i in range(100):
        spool.append(i.to_bytes(4, "little") * 10, human=i % 10 == 0)
    assert spool.dropped > 0 and spool.dropped_human == 0
    assert spool.read(spool.inflight[0]) == b"F" * 40 and in_flight.seq == 1  # in flight: never dropped
    got = [int.from_bytes(d[:4], "little") for _, d in send_all(spool)]
    humans = [i for i in range(100) if i % 10 == 0]
    assert set(humans) <= set(got)  # every human Step kept while novice ones could go
    assert len(got) + spool.dropped == 100 and got == sorted(got)
    assert spool.nbytes <= 2 * 1000 + 200 + 100  # disk: compacted
    spool.close()
    again = Spool(tmp_path, max_bytes=1000, segment_bytes=200)  # drops persist across a restart
    assert len(again) == len(got) + 1


def test_bound_drops_human_steps_last(tmp_path: Path) -> None:
    spool = Spool(tmp_path, max_bytes=500, segment_bytes=100)
    for i in range(50):
        spool.append(i.to_bytes(4, "little") * 10, human=True)
    assert spool.dropped == 0 and spool.dropped_human > 0
    got = [int.from_bytes(d[:4], "little") for _, d in send_all(spool)]
    assert got == list(range(spool.dropped_human, 50))  # the newest kept, in order


def test_one_actor_per_folder_and_a_stable_default_place(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    spool = Spool(tmp_path, max_bytes=1 << 20)
    with pytest.raises(SpoolLockedError):
        Spool(tmp_path, max_bytes=1 << 20)
    spool.close()
    Spool(tmp_path, max_bytes=1 << 20).close()
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    assert default_spool_dir("robot7") == tmp_path / "state" / "pvp4real" / "spool" / "robot7"
    monkeypatch.delenv("XDG_STATE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert default_spool_dir("robot7") == tmp_path / "home" / ".local" / "state" / "pvp4real" / "spool" / "robot7"
