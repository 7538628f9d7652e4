"""Fault injection with real processes: teleop killed while engaged, learner killed and restarted, garbage on
every key (docs/how-it-works.md, "When something fails")."""

from __future__ import annotations

import signal
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from pvp4real.common import topics
from pvp4real.common.config import NetConfig
from pvp4real.common.transport import open_session
from tests.system_helpers import (
    StatusWatch,
    expected_transitions,
    interrupt,
    read_json,
    recorded_steps,
    start,
    wait_for,
)

TASK = "follow"
TELEOP_STOPS = ("takeover stale", "no fresh Takeover")  # the arbiter's reasons for a stale teleop
pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]


def actor_argv(hub: str, tmp: Path, speedup: float = 2.0, **extra: str) -> list[str]:
    argv = ["actor", "--driver", "fake", "--task", TASK, "--connect", hub, "--speedup", str(speedup),
            "--stats-file", str(tmp / "actor.json"), "--record", str(tmp / "actor.mcap"),
            "--spool-dir", str(tmp / "spool")]
    for key, value in extra.items():
        argv += [f"--{key.replace('_', '-')}", value]
    return argv


def learner_argv(hub: str, run_dir: Path, *extra: str) -> list[str]:
    return ["learner", "--task", TASK, "--listen", hub, "--run-dir", str(run_dir), "--batch-size", "32",
            "--checkpoint-every-steps", "20", "--publish-every-s", "0.3", "--device", "cpu", *extra]


def teleop_argv(hub: str, *extra: str) -> list[str]:
    return ["teleop", "--device", "simulated", "--connect", hub, *extra]


def test_teleop_killed_while_engaged_stops_the_robot_within_the_deadline(hub: str, tmp_path: Path) -> None:
    deadline_s = 0.3
    with open_session(NetConfig(listen=[hub])) as session:
        status = StatusWatch(session)
        actor = start(actor_argv(hub, tmp_path, speedup=1.0), tmp_path / "actor.log")
        # epsilon huge: every a_n is "unlikely", so the simulated human holds the takeover all the time
        teleop = start(teleop_argv(hub, "--epsilon", "1e9"), tmp_path / "teleop.log")
        try:
            status.wait(lambda s: s.mode == "human", 60, "the simulated human to take over")
            human = len(status.history)
            status.wait(lambda s: len(status.history) > human and s.mode == "human", 10, "the takeover held")
            teleop.send_signal(signal.SIGKILL)
            killed_at = time.monotonic()
            teleop.wait(10)
            stopped = status.wait(lambda s: s.mode == "stopped", 10, "the robot to stop")
            since = len(status.history) - 1  # the Status that said stopped, or a later one
            wait_for(lambda: len(status.history) >= since + 3, 10, "two more Status")  # 0.5 s apart
            assert all(s.mode == "stopped" for _, s in status.history[since:])  # stays stopped: no fresh Takeover
        finally:
            assert interrupt(actor) == 0
            status.close()
    assert "teleop" in stopped.reason or "stale" in stopped.reason
    commands = np.array(read_json(tmp_path / "actor.json")["driver_commands"])
    after = commands[commands[:, 0] > killed_at]
    first_zero = after[np.flatnonzero((after[:, 1] == 0) & (after[:, 2] == 0))[0]]
    assert first_zero[0] - killed_at <= deadline_s
    moving_after_stop = after[(after[:, 0] >= first_zero[0]) & ((after[:, 1] != 0) | (after[:, 2] != 0))]
    assert len(moving_after_stop) == 0


def test_learner_killed_and_restarted_actor_drives_on_spool_drains_exactly_once(hub: str, tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    with open_session(NetConfig(connect=[hub])) as session:
        status = StatusWatch(session)
        learner = start(learner_argv(hub, run_dir), tmp_path / "learner-1.log")
        teleop = start(teleop_argv(hub), tmp_path / "teleop.log")
        actor = start(actor_argv(hub, tmp_path, wait_learner_s="60"), tmp_path / "actor.log")
        try:
            wait_for(lambda: (run_dir / "checkpoint.json").is_file(), 120, "a first checkpoint")
            before = status.wait(lambda s: s.weights_version >= 2, 60, "trained weights at the robot")
            learner.send_signal(signal.SIGKILL)
            learner.wait(10)
            killed_at = time.monotonic()
            during = status.wait(lambda s: s.spooled >= 10 and time.monotonic() > killed_at + 2.0, 60,
                                 "Steps to be spooled while no learner listens")
            outage = [s for t, s in status.history if t > killed_at + 0.5]
            # the robot drives on: no stop but a teleop's (a starved simulated human's Takeover can go stale)
            assert during.steps > before.steps, (before, during)
            assert all(s.mode != "stopped" or s.reason.startswith(TELEOP_STOPS) for s in outage), outage
            assert len({s.weights_version for s in outage}) == 1  # driving on with the last weights received
            assert outage[0].weights_version >= before.weights_version
            learner = start(learner_argv(hub, run_dir, "--resume"), tmp_path / "learner-2.log")
            status.wait(lambda s: s.spooled == 0 and s.steps > during.steps + 10, 120, "the spool to drain")
        finally:
            assert interrupt(actor) == 0
            interrupt(teleop)
            status.close()
        sent = read_json(tmp_path / "actor.json")["steps"]
        wait_for(lambda: read_json(run_dir / "stats.json").get("steps", 0) >= sent, 60, "every Step at the learner")
        assert interrupt(learner, 120) == 0
    expected, sent_keys = expected_transitions(tmp_path / "actor.mcap", TASK)
    stats = read_json(run_dir / "stats.json")
    assert stats["resumed_from"] is not None
    assert stats["transitions"] == expected  # every transition exactly once ...
    recorded = Counter((s.episode, s.index) for s in recorded_steps(run_dir))
    assert set(recorded) == set(sent_keys)  # ... from every Step the actor sent
    resent = read_json(tmp_path / "actor.json")["resent"]
    # what was not durable at the kill is re-sent (none if the kill found everything acknowledged);
    # the copies the learner already had are dropped
    assert stats["duplicates"] <= resent


def test_garbage_on_every_key_is_counted_and_nothing_is_lost(hub: str, tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    keys = [topics.step("robot0"), topics.takeover("robot0"), topics.status("robot0"), topics.sim_state("robot0"),
            topics.weights("default")]
    garbage = [b"", b"\x00" * 7, b"\xff" * 300, b"\x81\xa1k\xa4Step", np.random.default_rng(0).bytes(5000)]
    with open_session(NetConfig(connect=[hub])) as session:
        status = StatusWatch(session)
        learner = start(learner_argv(hub, run_dir), tmp_path / "learner.log")
        teleop = start(teleop_argv(hub), tmp_path / "teleop.log")
        actor = start(actor_argv(hub, tmp_path, wait_learner_s="60"), tmp_path / "actor.log")
        try:
            first = status.wait(lambda s: s.weights_version >= 1 and s.steps >= 20, 120, "the system running")
            for _ in range(20):
                for key in keys:
                    for payload in garbage:
                        session.put(key, payload)
                time.sleep(0.02)
            status.wait(lambda s: s.steps >= first.steps + 40, 60, "the actor to keep driving")
        finally:
            assert interrupt(actor) == 0
            interrupt(teleop)
            status.close()
        sent = read_json(tmp_path / "actor.json")["steps"]
        wait_for(lambda: read_json(run_dir / "stats.json").get("steps", 0) >= sent, 60, "every Step at the learner")
        assert interrupt(learner, 120) == 0
    actor_stats = read_json(tmp_path / "actor.json")
    learner_stats = read_json(run_dir / "stats.json")
    assert actor_stats["bad_messages"].get("takeover", 0) > 0 and actor_stats["bad_messages"].get("weights", 0) > 0
    assert learner_stats["bad_messages"] >= 20 * len(garbage)
    assert "malformed SimState" in (tmp_path / "teleop.log").read_text()
    expected, _ = expected_transitions(tmp_path / "actor.mcap", TASK)
    # gaps only where the actor skipped periods (stopped: no motion without a fresh deadman stream)
    assert learner_stats["transitions"] == expected
    assert learner_stats["gaps"] == sum(e["gaps"] for e in actor_stats["episodes"])
    assert actor_stats["weights_version"] == learner_stats["weights_version"] or actor_stats["weights_accepted"] > 1


def test_actor_killed_and_restarted_new_episodes_and_the_learner_keeps_its_buffers(hub: str, tmp_path: Path) -> None:
    run_dir, first, second = tmp_path / "run", tmp_path / "a1", tmp_path / "a2"
    first.mkdir()
    second.mkdir()
    with open_session(NetConfig(connect=[hub])) as session:
        status = StatusWatch(session)
        learner = start(learner_argv(hub, run_dir), tmp_path / "learner.log")
        teleop = start(teleop_argv(hub), tmp_path / "teleop.log")
        actor = start(actor_argv(hub, first, wait_learner_s="60"), first / "actor.log")
        try:
            wait_for(lambda: read_json(run_dir / "stats.json").get("transitions", 0) >= 30, 120, "30 transitions")
            actor.send_signal(signal.SIGKILL)
            actor.wait(10)
            first_episode = status.latest.episode
            before = read_json(run_dir / "stats.json")["transitions"]
            actor = start(actor_argv(hub, second, wait_learner_s="60"), second / "actor.log")
            status.wait(lambda s: s.episode != first_episode and s.steps >= 30, 120, "the new actor driving")
        finally:
            assert interrupt(actor) == 0
            interrupt(teleop)
            status.close()
        sent = read_json(second / "actor.json")["steps"]
        wait_for(lambda: read_json(run_dir / "stats.json").get("steps", 0) >= before + sent, 60, "the new Steps")
        assert interrupt(learner, 120) == 0
    expected_second, second_keys = expected_transitions(second / "actor.mcap", TASK)
    stats = read_json(run_dir / "stats.json")
    assert stats["transitions"] >= before + expected_second and stats["duplicates"] == 0
    boot = {e.rsplit("-", 1)[0] for e, _ in second_keys}
    first_boots = {s.episode.rsplit("-", 1)[0] for s in recorded_steps(run_dir)} - boot
    assert len(boot) == 1 and len(first_boots) == 1  # the restarted actor's episodes are new ones
