"""Every Step reaches the buffers exactly once across any crash, with real processes, real Zenoh
and real MCAP: the learner, the actor, or both killed with SIGKILL at random instants and restarted.

Ground truth is the actor's own record (`--record`, written once a Step is in the spool): the learner's
record must hold each of those Steps exactly once, and the learner's transitions must equal those an
`Ingest` rebuilds from the actor's record. An actor killed between its spool append and its record write
(two calls a few microseconds apart) may leave the learner one Step the actor's record lacks: counted and
bounded by the number of actor kills, never a duplicate and never a loss.
"""

from __future__ import annotations

import contextlib
import itertools
import random
import signal
import subprocess
import time
from collections import Counter
from pathlib import Path
from typing import Any

import pytest

from pvp4real.common import topics
from pvp4real.common.config import NetConfig
from pvp4real.common.protocol import DecodeError, Message, Weights, decode
from pvp4real.common.recording import read_records
from pvp4real.common.transport import LivelinessWatch, open_session
from pvp4real.learner.ingest import Ingest
from tests.system_helpers import StatusWatch, interrupt, read_json, recorded_steps, start, wait_for

TASK = "follow"
pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]


def learner_argv(hub: str, run_dir: Path, *extra: str, net: str = "--listen") -> list[str]:
    return ["learner", "--task", TASK, net, hub, "--run-dir", str(run_dir), "--batch-size", "16",
            "--checkpoint-every-steps", "5", "--publish-every-s", "0.2", "--device", "cpu", *extra]


def actor_argv(hub: str, tmp: Path, run: int, spool: Path, *extra: str) -> list[str]:
    return ["actor", "--driver", "fake", "--task", TASK, "--connect", hub, "--speedup", "4",
            "--stats-file", str(tmp / f"actor-{run}.json"), "--record", str(tmp / f"actor-{run}.mcap"),
            "--spool-dir", str(spool), *extra]


def teleop_argv(hub: str) -> list[str]:
    return ["teleop", "--device", "simulated", "--connect", hub]


def actor_steps(tmp: Path) -> list[Any]:
    from pvp4real.common.protocol import Step

    files = sorted(tmp.glob("actor-*.mcap"), key=lambda p: int(p.stem.split("-")[1]))
    return [decode(r.data, Step) for r in read_records(files, schema="Step")]


def transitions_of(steps: list[Any]) -> int:
    return rebuild(steps).transitions


def gaps_of(steps: list[Any]) -> int:
    return rebuild(steps).gaps


def rebuild(steps: list[Any]) -> Any:
    ingest = Ingest(TASK)
    for step in steps:
        ingest.add(step)
    return ingest.stats


class Versions:
    """Every Weights version a real subscriber receives, in arrival order."""

    def __init__(self, session: Any) -> None:
        self.seen: list[int] = []
        self._sub = session.declare_subscriber(topics.weights("default"), self._on)

    def _on(self, sample: Any) -> None:
        with contextlib.suppress(DecodeError):
            self.seen.append(decode(sample.payload.to_bytes(), Weights).version)

    def close(self) -> None:
        self._sub.undeclare()


class Marks(Versions):
    """Every durable watermark a real subscriber receives for robot0."""

    def __init__(self, session: Any) -> None:
        self.seen = []
        self._sub = session.declare_subscriber(topics.durable("default", "robot0"), self._on)

    def _on(self, sample: Any) -> None:
        with contextlib.suppress(DecodeError):
            self.seen.append(decode(sample.payload.to_bytes(), Message).seq)


def has_steps(record: Path) -> bool:
    return record.is_file() and any(True for _ in read_records([record], schema="Step"))


def last_actor_delivering(session: Any, record: Path) -> None:
    """The last actor started has made 20 Steps and the learner acknowledges them (its spool nearly empty)."""
    status = StatusWatch(session)
    try:
        wait_for(lambda: has_steps(record), 90, "the last actor driving")
        status.wait(lambda s: s.steps >= 20 and s.spooled <= 5, 90, "the last actor's Steps acknowledged")
    finally:
        status.close()


def kill(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)


def settle(tmp: Path, run_dir: Path, actor: subprocess.Popen, learner: subprocess.Popen,
           teleop: subprocess.Popen) -> dict[str, Any]:
    """Stops the actor (it waits for the acknowledgements), waits until the learner has every Step, stops all."""
    try:
        assert interrupt(actor) == 0
    finally:
        interrupt(teleop)
    expected = {(s.episode, s.index) for s in actor_steps(tmp)}
    wait_for(lambda: expected <= {(s.episode, s.index) for s in recorded_steps(run_dir)}, 90,
             "every Step of the actor's record at the learner")
    assert interrupt(learner, 120) == 0
    return read_json(run_dir / "stats.json")


def check_exactly_once(tmp: Path, run_dir: Path, stats: dict[str, Any], actor_kills: int) -> None:
    sent = actor_steps(tmp)
    sent_keys = Counter((s.episode, s.index) for s in sent)
    got = Counter((s.episode, s.index) for s in recorded_steps(run_dir))
    assert max(got.values()) == 1, "a Step recorded twice"  # exactly once in the learner's record ...
    assert set(sent_keys) <= set(got), f"lost: {sorted(set(sent_keys) - set(got))[:5]}"  # ... every one
    extra = set(got) - set(sent_keys)
    assert len(extra) <= actor_kills  # only a Step killed between spool and record (see the module doc)
    if not extra:
        assert stats["transitions"] == transitions_of(sent)  # what the actor's own record rebuilds
    assert stats["transitions"] == transitions_of(recorded_steps(run_dir)) == stats["fed"]
    assert stats["steps"] == len(got) and stats["refused_jumps"] == 0
    assert stats["gaps"] == gaps_of(sent) or extra  # only the actor's own gaps (periods it was stopped)


def test_learner_killed_ten_times_at_random_instants_every_step_once(hub: str, tmp_path: Path) -> None:
    rng = random.Random(11)
    run_dir, spool = tmp_path / "run", tmp_path / "spool"
    with open_session(NetConfig(connect=[hub])) as session:
        versions = Versions(session)
        learner_up = LivelinessWatch(session, topics.learner_alive("default"))
        learner = start(learner_argv(hub, run_dir), tmp_path / "learner-0.log")
        teleop = start(teleop_argv(hub), tmp_path / "teleop.log")
        actor = start(actor_argv(hub, tmp_path, 0, spool), tmp_path / "actor-0.log")
        marks = Marks(session)
        kills: list[int] = []
        try:
            # a first checkpoint set before any kill: each life may be killed before it makes one of its own
            wait_for(lambda: read_json(run_dir / "stats.json").get("transitions", 0) >= 10
                     and (run_dir / "checkpoint.json").is_file(), 120, "a first run and checkpoint")
            for k in range(10):
                wait_for(learner_up.alive, 60, "the learner serving again")
                time.sleep(rng.uniform(0.0, 0.5))  # while it ingests, trains, checkpoints (every 5 transitions: 0.25 s)
                kills.append(len(marks.seen))
                kill(learner)
                wait_for(lambda: not learner_up.alive(), 30, "the learner's token gone")
                learner = start(learner_argv(hub, run_dir, "--resume"), tmp_path / f"learner-{k + 1}.log")
            wait_for(learner_up.alive, 60, "the last learner up")
            stats = settle(tmp_path, run_dir, actor, learner, teleop)
        finally:
            for proc in (actor, teleop, learner):
                if proc.poll() is None:
                    proc.kill()
            versions.close()
            marks.close()
            learner_up.close()
    check_exactly_once(tmp_path, run_dir, stats, actor_kills=0)
    assert stats["resumed_from"] is not None and len(kills) == 10
    assert all(b > a for a, b in itertools.pairwise(versions.seen)), "versions must only go up"
    serving = sum(b > a for a, b in itertools.pairwise(kills))  # kills after it acknowledged Steps
    actor_stats = read_json(tmp_path / "actor-0.json")
    assert actor_stats["spool_pending"] == 0 and actor_stats["spool_dropped"] == 0
    assert actor_stats["resent"] > 0  # the kills cost re-sends, and the copies were dropped (recorded once)
    print(f"learner kills after watermarks {kills} ({serving} while serving); {stats['steps']} Steps, "
          f"{stats['transitions']} transitions, {stats['duplicates']} duplicates dropped, "
          f"{actor_stats['resent']} re-sent")


def test_actor_killed_and_restarted_its_spool_replayed_every_step_once(hub: str, tmp_path: Path) -> None:
    rng = random.Random(12)
    run_dir, spool = tmp_path / "run", tmp_path / "spool"
    with open_session(NetConfig(connect=[hub])) as session:
        learner = start(learner_argv(hub, run_dir), tmp_path / "learner.log")
        teleop = start(teleop_argv(hub), tmp_path / "teleop.log")
        actor = start(actor_argv(hub, tmp_path, 0, spool), tmp_path / "actor-0.log")
        try:
            wait_for(lambda: read_json(run_dir / "stats.json").get("transitions", 0) >= 10, 120, "a first run")
            for k in range(6):
                wait_for(lambda k=k: has_steps(tmp_path / f"actor-{k}.mcap"), 90, "the actor driving")
                time.sleep(rng.uniform(0.0, 0.5))  # a random instant of its 20 Steps a second
                kill(actor)
                actor = start(actor_argv(hub, tmp_path, k + 1, spool), tmp_path / f"actor-{k + 1}.log")
            last_actor_delivering(session, tmp_path / "actor-6.mcap")
            stats = settle(tmp_path, run_dir, actor, learner, teleop)
        finally:
            for proc in (actor, teleop, learner):
                if proc.poll() is None:
                    proc.kill()
    check_exactly_once(tmp_path, run_dir, stats, actor_kills=6)
    boots = {s.episode.rsplit("-", 1)[0] for s in recorded_steps(run_dir)}
    assert len(boots) >= 2  # the restarted actors' episodes are new ones, nothing mixed across them


def test_learner_and_actor_killed_at_once_every_step_once(hub: str, tmp_path: Path) -> None:
    rng = random.Random(13)
    run_dir, spool = tmp_path / "run", tmp_path / "spool"
    with open_session(NetConfig(connect=[hub])) as session:
        learner = start(learner_argv(hub, run_dir), tmp_path / "learner-0.log")
        teleop = start(teleop_argv(hub), tmp_path / "teleop.log")
        actor = start(actor_argv(hub, tmp_path, 0, spool), tmp_path / "actor-0.log")
        learner_up = LivelinessWatch(session, topics.learner_alive("default"))
        try:
            wait_for(lambda: read_json(run_dir / "stats.json").get("transitions", 0) >= 10, 120, "a first run")
            for k in range(5):
                wait_for(lambda k=k: has_steps(tmp_path / f"actor-{k}.mcap") and learner_up.alive(), 90,
                         "both serving")
                time.sleep(rng.uniform(0.0, 0.5))
                kill(actor)
                kill(learner)
                wait_for(lambda: not learner_up.alive(), 30, "the learner's token gone")
                learner = start(learner_argv(hub, run_dir, "--resume"), tmp_path / f"learner-{k + 1}.log")
                actor = start(actor_argv(hub, tmp_path, k + 1, spool), tmp_path / f"actor-{k + 1}.log")
            last_actor_delivering(session, tmp_path / "actor-5.mcap")
            stats = settle(tmp_path, run_dir, actor, learner, teleop)
        finally:
            for proc in (actor, teleop, learner):
                if proc.poll() is None:
                    proc.kill()
            learner_up.close()
    check_exactly_once(tmp_path, run_dir, stats, actor_kills=5)


def test_spool_survives_an_actor_restart_without_any_learner(hub: str, tmp_path: Path) -> None:
    """Steps made with no learner anywhere, the actor killed: the next actor delivers them to a new learner."""
    run_dir, spool = tmp_path / "run", tmp_path / "spool"
    with open_session(NetConfig(listen=[hub])) as session:
        status = StatusWatch(session)
        teleop = start(["teleop", "--device", "simulated", "--connect", hub], tmp_path / "teleop.log")
        actor = start(actor_argv(hub, tmp_path, 0, spool), tmp_path / "actor-0.log")
        try:
            status.wait(lambda s: s.spooled >= 30, 60, "Steps spooled with no learner")
            kill(actor)
            first = {(s.episode, s.index) for s in actor_steps(tmp_path)}
            assert len(first) >= 30
            actor = start(actor_argv(hub, tmp_path, 1, spool), tmp_path / "actor-1.log")
            learner = start(learner_argv(hub, run_dir, net="--connect"), tmp_path / "learner.log")
            wait_for(lambda: first <= {(s.episode, s.index) for s in recorded_steps(run_dir)}, 90,
                     "the first actor's Steps at the learner")
            status.wait(lambda s: s.spooled < 10, 60, "the spool to drain")
        finally:
            interrupt(actor)
            interrupt(teleop)
            status.close()
        assert interrupt(learner, 120) == 0
    got = Counter((s.episode, s.index) for s in recorded_steps(run_dir))
    assert max(got.values()) == 1
    assert read_json(tmp_path / "actor-1.json")["spool_replayed"] >= len(first)



BURN = "import time\nwhile True:\n    sum(i * i for i in range(10_000))\n"


def test_the_robot_never_runs_far_ahead_of_ingestion_on_a_busy_machine(hub: str, tmp_path: Path) -> None:
    """Ingest never waits for training: with every core kept busy by other processes and a learner training
    continuously (free-running, up to utd_max updates a Step) on big batches, the Steps made but not yet
    durable at the learner stay few (max reported)."""
    from tests.system_helpers import CLI

    run_dir, spool = tmp_path / "run", tmp_path / "spool"
    burners = [subprocess.Popen([CLI[0], "-c", BURN]) for _ in range(2)]  # one per core of a CI box
    with open_session(NetConfig(connect=[hub])) as session:
        marks, status = Marks(session), StatusWatch(session)
        learner = start(learner_argv(hub, run_dir, "--batch-size", "128", "--checkpoint-every-steps", "100"),
                        tmp_path / "learner.log")
        teleop = start(teleop_argv(hub), tmp_path / "teleop.log")
        actor = start(actor_argv(hub, tmp_path, 0, spool, "--wait-learner-s", "120"), tmp_path / "actor-0.log")
        lags: list[int] = []
        try:
            wait_for(lambda: marks.seen, 120, "a first watermark")
            seen = [0]

            def sampled() -> bool:  # at each new Status (every 0.5 s): Steps made minus the newest watermark
                if len(status.history) > seen[0]:
                    seen[0] = len(status.history)
                    lags.append(status.latest.steps - marks.seen[-1])
                return len(lags) >= 24  # 12 s of Status

            wait_for(sampled, 120, "24 samples of the lag", poll=0.1)
            stats = settle(tmp_path, run_dir, actor, learner, teleop)
        finally:
            for proc in (actor, teleop, learner, *burners):
                if proc.poll() is None:
                    proc.kill()
            marks.close()
            status.close()
    from pvp4real.actor.steps import WINDOW

    print(f"ingestion lag over {len(lags)} samples: max {max(lags)} Steps, median {sorted(lags)[len(lags) // 2]}; "
          f"learner {stats['updates']} updates for {stats['transitions']} transitions")
    assert len(lags) >= 10 and max(lags) <= WINDOW
    check_exactly_once(tmp_path, run_dir, stats, actor_kills=0)
