"""A damaged spool never stalls delivery: records with damaged bytes at random offsets (several in a row, the
last one, a garbled length, a damaged counter file) are quarantined, counted, and every intact Step is sent
once, in order; a damaged Step that had been sent keeps its seq as a lost entry, so the seqs stay consecutive."""

from __future__ import annotations

import random
from pathlib import Path

import pytest

from pvp4real.actor.spool import HEADER_SIZE, DamagedRecordError, Spool, pack_record


def records(n: int, seed: int = 0) -> list[bytes]:
    rng = random.Random(seed)
    return [i.to_bytes(4, "little") + rng.randbytes(rng.randrange(10, 200)) for i in range(n)]


def offsets(folder: Path) -> list[tuple[Path, int, int]]:
    """(segment file, offset, size) of every record, in creation order (the records are all intact here)."""
    out = []
    for path in sorted(folder.glob("*.spool"), key=lambda p: int(p.stem)):
        data, at = path.read_bytes(), 0
        while at < len(data):
            size = int.from_bytes(data[at + 4:at + 8], "little")
            out.append((path, at, size))
            at += HEADER_SIZE + size
    return out


def garble(path: Path, at: int, n: int, rng: random.Random) -> None:
    with open(path, "r+b") as f:
        f.seek(at)
        old = f.read(n)
        f.seek(at)
        f.write(bytes(b ^ (rng.randrange(255) + 1) for b in old))  # every byte changes


def send_all(spool: Spool) -> list[tuple[int, bytes]]:
    out = []
    while (entry := spool.next_to_send()) is not None:
        out.append((entry.seq, spool.read(entry)))
    return out


@pytest.mark.parametrize("seed", range(8))
def test_damaged_payloads_at_random_offsets_cost_those_steps_only(tmp_path: Path, seed: int) -> None:
    rng = random.Random(seed)
    data = records(60, seed)
    spool = Spool(tmp_path, max_bytes=1 << 20, segment_bytes=1500)
    for d in data:
        spool.append(d)
    spool.close()
    where = offsets(tmp_path)
    run = rng.randrange(5, 50)
    damaged = {rng.randrange(60) for _ in range(4)} | {run, run + 1, run + 2, 59}  # a run of three, the last
    for i in damaged:
        path, at, size = where[i]
        start = at + HEADER_SIZE + rng.randrange(size - 3)
        garble(path, start, rng.randrange(1, 4), rng)
    again = Spool(tmp_path, max_bytes=1 << 20, segment_bytes=1500)
    assert again.damaged == len(damaged) and len(again) == 60 - len(damaged)
    again.append(b"new")
    sent = send_all(again)
    assert [d for _, d in sent] == [d for i, d in enumerate(data) if i not in damaged] + [b"new"]
    assert [s for s, _ in sent] == list(range(1, len(sent) + 1))
    quarantined = list((tmp_path / "quarantine").iterdir())
    assert sum(p.stat().st_size for p in quarantined) == again.damaged_bytes > 0
    again.close()
    third = Spool(tmp_path, max_bytes=1 << 20, segment_bytes=1500)  # quarantined once, never again
    assert third.damaged == 0 and len(third) == len(sent)
    third.close()


@pytest.mark.parametrize("seed", range(6))
def test_garbled_heads_and_lengths_resynchronise_at_the_next_intact_record(tmp_path: Path, seed: int) -> None:
    rng = random.Random(100 + seed)
    data = records(40, seed)
    spool = Spool(tmp_path, max_bytes=1 << 20, segment_bytes=1 << 20)
    for d in data:
        spool.append(d)
    spool.close()
    where = offsets(tmp_path)
    hit = sorted({rng.randrange(40) for _ in range(3)} | {39})
    for i in hit:
        path, at, _ = where[i]
        garble(path, at + rng.randrange(HEADER_SIZE), rng.randrange(1, 5), rng)  # magic, length, crc or slot
    again = Spool(tmp_path, max_bytes=1 << 20, segment_bytes=1 << 20)
    got = [d for _, d in send_all(again)]
    assert got == [d for i, d in enumerate(data) if i not in hit]
    assert again.damaged >= 1 and len(got) == 40 - len(hit)
    again.close()


def test_a_damaged_step_that_was_sent_becomes_a_lost_entry_and_seqs_stay_consecutive(tmp_path: Path) -> None:
    rng = random.Random(3)
    data = records(20)
    spool = Spool(tmp_path, max_bytes=1 << 20)
    for d in data:
        spool.append(d)
    assert [spool.next_to_send().seq for _ in range(10)] == list(range(1, 11))
    spool.acknowledge(3)
    spool.close()
    where = offsets(tmp_path)
    for i in (5, 6, 19):  # two sent (seqs 6 and 7), the last never sent
        path, at, size = where[i]
        garble(path, at + HEADER_SIZE + rng.randrange(size), 1, rng)
    again = Spool(tmp_path, max_bytes=1 << 20)
    assert [(e.seq, e.lost) for e in again.inflight] == [(s, s in (6, 7)) for s in range(4, 11)]
    assert again.lost_sent == 2 and again.damaged == 3 and again.unsent == 9
    with pytest.raises(DamagedRecordError):
        again.read(again.inflight[2])
    again.append(b"after")
    rest = send_all(again)  # the never-sent damaged one is skipped: it leaves no hole
    assert [s for s, _ in rest] == list(range(11, 21)) and rest[-1][1] == b"after"
    assert again.acknowledge(20) == 17 and len(again) == 0
    again.close()


def test_damage_found_while_running_is_quarantined_when_read(tmp_path: Path) -> None:
    spool = Spool(tmp_path, max_bytes=1 << 20)
    for d in records(5):
        spool.append(d)
    first = spool.next_to_send()
    path, at, _ = offsets(tmp_path)[0]
    garble(path, at + HEADER_SIZE + 2, 1, random.Random(1))
    with pytest.raises(DamagedRecordError):
        spool.read(first)
    assert spool.inflight[0].lost and spool.inflight[0].seq == 1 and spool.damaged == 1
    path, at, _ = offsets(tmp_path)[2]
    garble(path, at + HEADER_SIZE + 1, 1, random.Random(2))
    assert [(s, d[:4]) for s, d in send_all(spool)] == [(2, (1).to_bytes(4, "little")),
                                                         (3, (3).to_bytes(4, "little")),
                                                         (4, (4).to_bytes(4, "little"))]  # the unsent one skipped
    assert spool.damaged == 2
    spool.close()


def test_damaged_counter_files_are_quarantined_and_rebuilt_from_the_records(tmp_path: Path) -> None:
    spool = Spool(tmp_path, max_bytes=1 << 20)
    for d in records(6):
        spool.append(d)
    for _ in range(4):
        spool.next_to_send()
    spool.acknowledge(2)
    spool.close()
    for name in ("seq", "acked"):
        (tmp_path / name).write_bytes(b"\xff" * 12)
    again = Spool(tmp_path, max_bytes=1 << 20)
    # the watermark heard is gone: 1 and 2 are sent again (the learner drops copies), no seq is reused
    assert again.damaged == 2 and [e.seq for e in again.inflight] == [1, 2, 3, 4]
    assert sorted(p.name for p in (tmp_path / "quarantine").iterdir()) == ["acked", "seq"]
    assert again.next_to_send().seq == 5
    again.close()


def test_pack_record_is_what_the_spool_writes(tmp_path: Path) -> None:
    spool = Spool(tmp_path, max_bytes=1 << 20)
    spool.append(b"abc", human=True)
    spool.close()
    assert (tmp_path / "0.spool").read_bytes() == pack_record(b"abc", flags=1)
