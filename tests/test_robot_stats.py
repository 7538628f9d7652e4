"""The learner report's per-robot figures: transitions, takeover rates, weights lag in Steps."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from pvp4real.common import topics
from pvp4real.common.protocol import Step, encode
from pvp4real.learner.config import LearnerConfig
from pvp4real.learner.publication import weights_version
from pvp4real.learner.robot_stats import RobotStats
from pvp4real.learner.service import LearnerService
from tests.system_helpers import in_thread, wait_for

V = [weights_version(7, c) for c in range(6)]  # one epoch's versions, counters 0..5


def test_transitions_and_takeover_rates_are_kept_per_robot() -> None:
    stats = RobotStats()
    for i in range(10):  # r0: every other Step intervened; r1: none; a terminal Step has no takeover flag
        stats.step("r0", V[0], intervened=i % 2 == 0, done=False, transition=i > 0)
        stats.step("r1", V[0], intervened=False, done=i == 9, transition=i > 0)
    report = stats.report()
    assert report["r0"]["steps"] == 10 and report["r0"]["transitions"] == 9
    assert report["r0"]["takeover_rate"] == 0.5 and report["r1"]["takeover_rate"] == 0.0
    assert report["r1"]["steps"] == 10 and report["r1"]["transitions"] == 9
    assert report["r0"]["takeover_rate_last_500"] == 0.5
    for _ in range(500):  # the recent rate is over the last 500 non-terminal Steps only
        stats.step("r0", V[0], intervened=False, done=False, transition=True)
    r0 = stats.report()["r0"]
    assert r0["takeover_rate_last_500"] == 0.0 and r0["takeover_rate"] == round(5 / 510, 4)


def test_weights_lag_counts_the_robots_steps_since_a_newer_version_than_its_own_was_published() -> None:
    stats = RobotStats()
    stats.published(V[1])
    stats.step("r0", V[1], intervened=False, done=False, transition=False)
    assert stats.report()["r0"]["weights_lag_steps"] == 0  # acting with the newest
    stats.published(V[2])  # r0 is behind from here
    for _ in range(3):
        stats.step("r0", V[1], intervened=False, done=False, transition=True)
    stats.published(V[3])
    stats.step("r0", V[1], intervened=False, done=False, transition=True)
    r0 = stats.report()["r0"]
    assert r0["weights_lag_steps"] == 4 and r0["weights_lag_versions"] == 2  # 4 Steps since V[2]
    stats.step("r0", V[2], intervened=False, done=False, transition=True)  # caught up with V[2], not V[3]
    assert stats.report()["r0"]["weights_lag_steps"] == 2  # the Steps since V[3]: the last two
    stats.step("r0", V[3], intervened=False, done=False, transition=True)
    assert stats.report()["r0"]["weights_lag_steps"] == 0 and stats.report()["r0"]["weights_lag_versions"] == 0


def test_a_robot_first_heard_with_old_weights_is_behind_from_its_first_step() -> None:
    stats = RobotStats()
    stats.published(V[4])
    stats.step("late", -1, intervened=False, done=False, transition=False)  # still on its random policy
    stats.step("late", -1, intervened=False, done=False, transition=True)
    late = stats.report()["late"]
    assert late["weights_lag_steps"] == 2 and late["weights_lag_versions"] == -1 and late["weights_version"] == -1


def _step(robot: str, seq: int, index: int, version: int) -> bytes:
    box = np.array([0.01 * index, 0.5, 0.1, 0.2, 1.0], np.float32)
    return encode(Step(robot=robot, t=time.monotonic(), seq=seq, episode=f"{robot}-e0", index=index,
                       a_n=np.array([0.1, 0.2], np.float32), box=box, weights_version=version))


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_the_learner_reports_each_robots_figures_and_its_buffers(hub, sessions, tmp_path: Path) -> None:
    cfg = LearnerConfig(task="follow", listen=[hub], batch_size=4, run_dir=str(tmp_path / "run"), device="cpu",
                        publish_every_s=60.0)  # only the start-up weights go out during the test
    service = LearnerService(cfg, sessions(listen=[hub]), tmp_path / "run")
    stop = threading.Event()
    thread = in_thread(service.run, stop)
    robot = sessions(connect=[hub])
    try:
        wait_for(lambda: service.published_version >= 0, 30, "the start-up weights")
        first = service.published_version
        pubs = {r: robot.declare_publisher(topics.step(r)) for r in ("r0", "r1")}
        wait_for(lambda: all(p.matching_status.matching for p in pubs.values()), 30, "the learner's Step subscriber")
        for i in range(12):  # interleaved; r0 acts with the start-up weights, r1 still with its random ones
            pubs["r0"].put(_step("r0", i + 1, i, first))
            if i < 7:
                pubs["r1"].put(_step("r1", i + 1, i, -1))
        wait_for(lambda: service.report()["steps"] == 19, 30, "all 19 Steps ingested")
        wait_for(lambda: service.fed == 17, 30, "all 17 transitions in the buffers")
        report = service.report()
    finally:
        stop.set()
        thread.join(60)
        service.close()
    robots = report["robots"]
    assert set(robots) == {"r0", "r1"}
    assert robots["r0"]["transitions"] == 11 and robots["r1"]["transitions"] == 6
    assert robots["r0"]["weights_lag_steps"] == 0 and robots["r0"]["weights_version"] == first
    assert robots["r1"]["weights_lag_steps"] == 7  # all its Steps came after a newer version than its own
    buffers = report["buffers"]
    assert buffers["novice"] == 17 and buffers["human"] == 0 and buffers["frames"] == 0
    assert buffers["bytes_per_step"] > 0
