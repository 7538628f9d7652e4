"""Actor, learner and simulated teleop as three sessions in one pytest process, on a free loopback port."""

from __future__ import annotations

import itertools
import threading
from pathlib import Path

import pytest

import pvp4real.actor.drivers  # noqa: F401 - registers the fake driver
from pvp4real.actor.config import ActorConfig
from pvp4real.learner.config import LearnerConfig
from pvp4real.learner.service import LearnerService
from tests.system_helpers import drive, expected_transitions, in_thread, recorded_steps, simulated_teleop, wait_for

TASK = "follow"
TICKS = 300


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_weights_rise_transitions_arrive_in_order_takeovers_engage_and_release(hub, sessions, tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    lcfg = LearnerConfig(task=TASK, listen=[hub], batch_size=32, run_dir=str(run_dir), publish_every_updates=5,
                         publish_every_s=0.5, checkpoint_every_steps=100, device="cpu")
    service = LearnerService(lcfg, sessions(listen=[hub]), run_dir)
    learner_stop = threading.Event()
    learner = in_thread(service.run, learner_stop)

    # connect: the guard's own session joins there (the actor's session below is opened by the test)
    acfg = ActorConfig(task=TASK, speedup=10, max_steps=TICKS, wait_learner_s=30, spool_dir=str(tmp_path / "spool"),
                       connect=[hub], record=str(tmp_path / "actor.mcap"))
    with simulated_teleop(sessions, hub):
        actor, _ = drive(acfg, sessions(connect=[hub]))
    wait_for(lambda: service.ingest.stats.steps >= actor.stats.steps, 60, "the learner to receive every Step")
    learner_stop.set()
    learner.join(60)
    service.close()

    versions = list(actor.policy.stats.versions)
    assert len(versions) >= 3 and versions == sorted(versions) and versions[-1] > versions[0]
    steps = recorded_steps(run_dir)
    assert len(steps) == actor.stats.steps == actor.sender.sent_live  # every Step went out live, exactly once
    by_episode: dict[str, list[int]] = {}
    for s in steps:
        by_episode.setdefault(s.episode, []).append(s.index)
    for indices in by_episode.values():
        assert indices == sorted(set(indices))  # in order, none twice
    stats = service.ingest.stats
    # the only gaps are the periods the robot spent stopped (e.g. the simulated human's stream starved on a busy
    # box: no motion without a person), exactly as the actor counted them; no transition spans one
    actor_gaps = sum(e.gaps for e in actor.stats.episodes)
    assert stats.gaps == actor_gaps and stats.duplicates == 0
    assert stats.transitions == expected_transitions(tmp_path / "actor.mcap", TASK)[0]  # what the actor sent
    assert service.updates >= stats.transitions  # at least one update per transition
    flags = [s.intervened for s in steps if not s.done]
    starts = [s.takeover_start for s in steps]
    released_after_engage = any(a and not b for a, b in itertools.pairwise(flags))
    assert actor.report()["engages"] >= 1 and any(starts) and released_after_engage
    assert all(s.a_h is not None for s in steps if s.intervened)
    # every intervened Step names the teleop and the Takeover (its seq) that gave its a_h
    teleops = {s.teleop for s in steps if s.intervened}
    assert len(teleops) == 1 and "" not in teleops and all(s.takeover_seq >= 0 for s in steps if s.intervened)
    assert all(s.teleop == "" and s.takeover_seq == -1 for s in steps if not s.intervened)
