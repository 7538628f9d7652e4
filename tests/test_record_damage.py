"""Damaged MCAP records are skipped, not the rest of the file: payloads garbled at random offsets (several
in a row, the last one), a garbled length or opcode; every intact message is read once, in order, the
damage counted and copied aside; a file of the older format (no CRCs) still reads up to its first damage."""

from __future__ import annotations

import random
from pathlib import Path

import pytest

from pvp4real.common.recording import Damage, Recorder, read_records


def write(path: Path, n: int, rng: random.Random) -> list[bytes]:
    payloads = [b"P%05d" % i + rng.randbytes(rng.randrange(20, 300)) for i in range(n)]
    with Recorder(path) as rec:
        for i, data in enumerate(payloads):
            rec.write("pvp4real/robot/r0/step" if i % 5 else "pvp4real/policy/default/durable/r0",
                      "Step" if i % 5 else "Durable", data)
    return payloads


def garble(path: Path, at: int, n: int) -> None:
    data = bytearray(path.read_bytes())
    for i in range(at, at + n):
        data[i] ^= 0xA5
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("seed", range(6))
def test_garbled_payloads_cost_those_messages_only(tmp_path: Path, seed: int) -> None:
    rng = random.Random(seed)
    path = tmp_path / "record-0.mcap"
    payloads = write(path, 80, rng)
    content = path.read_bytes()
    run = rng.randrange(10, 70)
    hit = {*rng.sample(range(80), 4), run, run + 1, run + 2, 79}
    for i in hit:
        at = content.index(payloads[i]) + rng.randrange(len(payloads[i]) - 3)
        garble(path, at, rng.randrange(1, 4))
    damage = Damage(quarantine=tmp_path / "quarantine")
    got = [r.data for r in read_records([path], damage=damage)]
    assert got == [p for i, p in enumerate(payloads) if i not in hit]
    assert damage.regions == len(hit) and len(damage.copies) == len(hit)
    assert [r.data for r in read_records([path], schema="Durable")] == \
        [p for i, p in enumerate(payloads) if i % 5 == 0 and i not in hit]


@pytest.mark.parametrize("seed", range(6))
def test_a_garbled_length_or_opcode_resynchronises_at_the_next_intact_message(tmp_path: Path, seed: int) -> None:
    rng = random.Random(50 + seed)
    path = tmp_path / "record-0.mcap"
    payloads = write(path, 60, rng)
    content = path.read_bytes()
    i = rng.randrange(5, 55)
    head = content.index(payloads[i]) - 31  # the message record: opcode, length, channel, sequence, times
    garble(path, head + rng.randrange(9), 1)  # its opcode or its length
    damage = Damage()
    got = [r.data for r in read_records([path], damage=damage)]
    assert damage.regions == 1 and payloads[i] not in got
    assert got == [p for k, p in enumerate(payloads) if k != i]


def test_a_cut_tail_ends_the_file_uncounted_and_old_files_stop_at_their_first_damage(tmp_path: Path) -> None:
    path = tmp_path / "record-0.mcap"
    payloads = write(path, 20, random.Random(1))
    content = path.read_bytes()
    cut = content.index(payloads[15]) + 5
    path.write_bytes(content[:cut])  # a writer killed mid-record
    damage = Damage()
    assert [r.data for r in read_records([path], damage=damage)] == payloads[:15] and damage.regions == 0
    old = tmp_path / "old.mcap"
    old.write_bytes(content.replace(b"pvp4real crc32", b"pvp4real-crc32"))  # another library: no CRCs
    garble(old, content.index(payloads[10]) - 31, 1)
    assert [r.data for r in read_records([old])] == payloads[:10]
