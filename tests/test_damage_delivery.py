"""A damaged spool does not stall delivery, with real processes, real Zenoh and real MCAP: the learner is
frozen while the actor sends (Steps pile up in flight), killed, the actor stopped; then records of the
spool at random offsets are garbled (sent and never-sent ones, three in a row, the last one), and a new
learner (`--resume`) and actor take over. Every intact Step reaches the learner exactly once, the damaged
ones are counted on both sides, and new Steps keep flowing."""

from __future__ import annotations

import os
import random
import signal
import struct
from collections import Counter
from pathlib import Path

import pytest

from pvp4real.actor.spool import HEADER_SIZE
from pvp4real.common.config import NetConfig
from pvp4real.common.protocol import Step, decode
from pvp4real.common.transport import open_session
from tests.system_helpers import StatusWatch, interrupt, read_json, recorded_steps, start, wait_for
from tests.test_delivery import actor_argv, actor_steps, kill, learner_argv, teleop_argv

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]


def spool_records(folder: Path) -> list[tuple[Path, int, int, int, tuple[str, int]]]:
    """(segment, offset, size, seq, (episode, index)) of every live record, in creation order."""
    out = []
    for path in sorted(folder.glob("*.spool"), key=lambda p: int(p.stem)):
        data, at = path.read_bytes(), 0
        while at + HEADER_SIZE <= len(data):
            size = int.from_bytes(data[at + 4:at + 8], "little")
            seq, flags = struct.unpack_from("<qB", data, at + 16)
            if not flags & 2:
                step = decode(data[at + HEADER_SIZE:at + HEADER_SIZE + size], Step)
                out.append((path, at, size, seq, (step.episode, step.index)))
            at += HEADER_SIZE + size
    return out


def garble(path: Path, at: int) -> None:
    with open(path, "r+b") as f:
        f.seek(at)
        old = f.read(3)
        f.seek(at)
        f.write(bytes(b ^ 0x5A for b in old))


def test_damaged_spool_records_cost_those_steps_only(hub: str, tmp_path: Path) -> None:
    rng = random.Random(22)
    run_dir, spool = tmp_path / "run", tmp_path / "spool"
    with open_session(NetConfig(listen=[hub])) as session:
        status = StatusWatch(session)
        learner = start(learner_argv(hub, run_dir, net="--connect"), tmp_path / "learner-0.log")
        teleop = start(teleop_argv(hub), tmp_path / "teleop.log")
        actor = start(actor_argv(hub, tmp_path, 0, spool), tmp_path / "actor-0.log")
        procs = [learner, teleop, actor]
        try:
            wait_for(lambda: len(recorded_steps(run_dir)) >= 10, 120, "a first delivery")
            os.kill(learner.pid, signal.SIGSTOP)  # matching but silent: the actor fills its window
            steps_then = status.latest.steps
            status.wait(lambda s: s.steps >= steps_then + 60, 90, "Steps sent to the frozen learner")
            kill(learner)
            status.wait(lambda s: s.steps >= steps_then + 90, 90, "Steps spooled with no learner")
            assert interrupt(actor) == 0
            had = {(s.episode, s.index) for s in recorded_steps(run_dir)}
            live = spool_records(spool)
            sent = [i for i, r in enumerate(live) if r[3] >= 0 and r[4] not in had]
            unsent = [i for i, r in enumerate(live) if r[3] < 0]
            assert len(sent) >= 10 and len(unsent) >= 10, (len(sent), len(unsent))
            run = rng.choice(unsent[:-4])
            hit = {*rng.sample(sent, 3), *rng.sample(unsent, 3), run, run + 1, run + 2, len(live) - 1}
            for i in hit:
                path, at, size, *_ = live[i]
                garble(path, at + HEADER_SIZE + rng.randrange(size - 3))
            damaged = {live[i][4] for i in hit}
            learner = start(learner_argv(hub, run_dir, "--resume", net="--connect"), tmp_path / "learner-1.log")
            actor = start(actor_argv(hub, tmp_path, 1, spool), tmp_path / "actor-1.log")
            procs = [learner, teleop, actor]
            wanted = {(s.episode, s.index) for s in actor_steps(tmp_path)} - damaged
            wait_for(lambda: wanted <= {(s.episode, s.index) for s in recorded_steps(run_dir)}, 120,
                     "every intact Step at the learner")
            first_new = len(recorded_steps(run_dir))
            wait_for(lambda: len(recorded_steps(run_dir)) >= first_new + 20, 90, "new Steps flowing")
            assert interrupt(actor) == 0
            assert interrupt(learner, 120) == 0
        finally:
            for proc in procs:
                if proc.poll() is None:
                    proc.kill()
            interrupt(teleop)
            status.close()
    got = Counter((s.episode, s.index) for s in recorded_steps(run_dir))
    expected = {(s.episode, s.index) for s in actor_steps(tmp_path)} - damaged
    assert max(got.values()) == 1 and set(got) == expected, sorted(set(got) ^ expected)[:5]
    actor_stats, stats = read_json(tmp_path / "actor-1.json"), read_json(run_dir / "stats.json")
    lost_sent = sum(1 for i in hit if live[i][3] >= 0)
    assert actor_stats["spool_damaged"] == len(hit) and actor_stats["spool_lost_sent"] == lost_sent
    assert stats["lost_at_actor"] == {"robot0": lost_sent}
    assert len(list((spool / "quarantine").iterdir())) >= 1
    log = (tmp_path / "actor-1.log").read_text()
    assert log.count("damaged:") <= 3 and "FormatError" not in log  # logged once, then counted
    print(f"{len(hit)} damaged ({lost_sent} sent), {len(got)} Steps delivered once each")
