"""`--resume` over a damaged run folder, with real processes, real Zenoh and real MCAP: Step records of the
learner's MCAP garbled at random offsets (a run of three, the last Step), the current checkpoint set's model
garbled, `epoch.json` garbled. The resumed learner falls back to the previous set, replays every intact
Step, quarantines and counts the rest, and takes the robot's new Steps exactly once (no wait on a seq only
the damaged bytes knew)."""

from __future__ import annotations

import random
from collections import Counter
from pathlib import Path

import pytest

from pvp4real.common.config import NetConfig
from pvp4real.common.protocol import Step, decode
from pvp4real.common.recording import read_records
from pvp4real.common.transport import open_session
from pvp4real.learner import checkpoint
from tests.system_helpers import StatusWatch, interrupt, read_json, recorded_steps, start, wait_for
from tests.test_delivery import actor_argv, learner_argv, teleop_argv

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]


def garble(path: Path, at: int, n: int = 3) -> None:
    data = bytearray(path.read_bytes())
    for i in range(at, at + n):
        data[i] ^= 0x3C
    path.write_bytes(bytes(data))


def test_resume_over_damaged_records_and_a_damaged_checkpoint_set(hub: str, tmp_path: Path) -> None:
    rng = random.Random(7)
    run_dir, spool = tmp_path / "run", tmp_path / "spool"
    with open_session(NetConfig(listen=[hub])) as session:
        status = StatusWatch(session)
        teleop = start(teleop_argv(hub), tmp_path / "teleop.log")
        learner = start(learner_argv(hub, run_dir, net="--connect"), tmp_path / "learner-0.log")
        actor = start(actor_argv(hub, tmp_path, 0, spool), tmp_path / "actor-0.log")
        procs = [teleop, learner, actor]
        try:
            wait_for(lambda: len(recorded_steps(run_dir)) >= 50 and len(list((run_dir / "checkpoints").glob("0*")))
                     >= 2, 180, "Steps recorded and two checkpoint sets")
            assert interrupt(actor) == 0 and interrupt(learner, 120) == 0
            record = run_dir / "record-0.mcap"
            steps = list(read_records([record], schema="Step"))
            content = record.read_bytes()
            run = rng.randrange(5, len(steps) - 8)
            hit = {*rng.sample(range(len(steps)), 3), run, run + 1, run + 2, len(steps) - 1}
            for i in hit:
                garble(record, content.index(steps[i].data) + rng.randrange(len(steps[i].data) - 3))
            lost = {(decode(steps[i].data, Step).episode, decode(steps[i].data, Step).index) for i in hit}
            current = checkpoint.current_set(run_dir)
            model = current / checkpoint.MODEL
            garble(model, rng.randrange(model.stat().st_size - 3))
            garble(run_dir / "epoch.json", 3)
            learner = start(learner_argv(hub, run_dir, "--resume", net="--connect"), tmp_path / "learner-1.log")
            actor = start(actor_argv(hub, tmp_path, 1, spool), tmp_path / "actor-1.log")
            procs = [teleop, learner, actor]
            wait_for(lambda: sum(1 for _ in read_records([run_dir / "record-1.mcap"], schema="Step")) >= 30
                     if (run_dir / "record-1.mcap").is_file() else False, 120, "new Steps after the resume")
            status.wait(lambda s: s.spooled <= 2, 60, "the actor's Steps acknowledged")
            assert interrupt(actor) == 0  # it waits for the last acknowledgements
            assert interrupt(learner, 120) == 0
        finally:
            for proc in procs:
                if proc.poll() is None:
                    proc.kill()
            status.close()
    stats = read_json(run_dir / "stats.json")
    assert read_json(tmp_path / "actor-1.json")["spool_pending"] == 0
    assert stats["resumed_from"]["set"] < int(current.name) and stats["damaged"]["checkpoint_sets"] == [current.name]
    assert stats["damaged"]["records"] == len(hit) and stats["damaged"]["epoch"] == 1
    assert len(list((run_dir / "quarantine").iterdir())) == len(hit) + 2  # records, the set, epoch.json
    got = Counter((s.episode, s.index) for s in recorded_steps(run_dir))
    assert max(got.values()) == 1 and not lost & set(got)
    new = [decode(r.data, Step) for r in read_records([tmp_path / "actor-1.mcap"], schema="Step")]
    assert new and all((s.episode, s.index) in got for s in new)  # every new Step delivered, once
    print(f"resumed from set {stats['resumed_from']['set']} ({current.name} damaged), {len(hit)} damaged records "
          f"skipped, {len(new)} new Steps delivered once")
