"""The learner's delivery parts on their own: per-robot inbox bounds and fairness, watermark verdicts,
ingest's per-robot episode caps and index-jump bound."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pvp4real.common.protocol import Step
from pvp4real.learner.delivery import RobotInbox, Watermarks
from pvp4real.learner.ingest import MAX_INDEX_JUMP, MAX_OPEN_PER_ROBOT, Ingest


def step(i: int, episode: str = "e0", robot: str = "r0", done: bool = False) -> Step:
    return Step(robot=robot, episode=episode, index=i, a_n=np.zeros(2, np.float32),
                box=np.array([0.01 * i, 0.5, 0.1, 0.2, 1.0], np.float32), done=done)


def test_one_robots_flood_neither_evicts_nor_starves_another() -> None:
    inbox = RobotInbox(max_queued=10, max_bytes=1 << 20, max_robots=2)
    for i in range(100):
        inbox.put("flood", "k", b"x", float(i))
    inbox.put("quiet", "k", b"q", 0.0)
    assert inbox.dropped == {"flood": 90} and inbox.qsize() == 11
    assert not inbox.put("third", "k", b"z", 0.0) and inbox.dropped_robots == 1  # bounded robots too
    first_two = [inbox.get(0.0)[0] for _ in range(2)]
    assert sorted(first_two) == ["flood", "quiet"]  # round robin: the quiet robot is next, not 10th


def test_inbox_bounds_bytes_per_robot() -> None:
    inbox = RobotInbox(max_queued=100, max_bytes=100, max_robots=4)
    assert inbox.put("r", "k", b"x" * 60, 0.0) and not inbox.put("r", "k", b"x" * 60, 0.0)
    assert inbox.put("s", "k", b"x" * 60, 0.0)


def test_watermark_verdicts() -> None:
    marks = Watermarks()
    assert marks.classify("r", 7, known=False) == "new"  # a robot never seen starts where it is
    marks.advance("r", 7)
    assert marks.classify("r", 8, known=False) == "new"
    assert marks.classify("r", 8, known=True) == "covered"  # held already, next: the mark moves on
    assert marks.classify("r", 9, known=False) == "ahead" and marks.ahead == {"r": 1}
    assert marks.classify("r", 5, known=True) == "duplicate"
    assert marks.classify("r", 1, known=False) == "reset" and marks.resets == {"r": 1}
    assert marks.take_changed() == {"r": 7} and marks.take_changed() == {}


def test_open_episode_caps_are_per_robot() -> None:
    ingest = Ingest("follow")
    for i in range(3):
        ingest.add(step(i, "keep", robot="a"))
    for e in range(4 * MAX_OPEN_PER_ROBOT):
        ingest.add(step(0, f"churn{e}", robot="b"))
    assert ingest.stats.evicted_open == 3 * MAX_OPEN_PER_ROBOT
    transition = ingest.add(step(3, "keep", robot="a"))
    assert transition is not None and ingest.stats.gaps == 0  # robot a's episode was never evicted


def test_a_forged_jump_is_held_then_refused_and_a_real_long_stop_is_taken() -> None:
    ingest = Ingest("follow")
    for i in range(10):
        ingest.add(step(i))
    assert ingest.add(step(10 + 99_997)) is None  # forged: held
    transitions = [ingest.add(step(i)) for i in range(10, 20)]
    assert all(t is not None for t in transitions)
    assert ingest.stats.refused_jumps == 1 and ingest.stats.missing_steps == 0 and ingest.stats.gaps == 0
    far = 20 + MAX_INDEX_JUMP + 5  # a real stop that long: the next Step continues it
    ingest.add(step(far))
    ingest.add(step(far + 1))
    assert ingest.stats.refused_jumps == 1 and ingest.stats.gaps == 1
    assert ingest.stats.missing_steps == far - 20
    assert ingest.known(step(far)) and ingest.known(step(15)) and not ingest.known(step(far + 2))


def test_weights_versions_only_go_up_across_restarts_even_with_the_clock_set_back() -> None:
    from pvp4real.learner.publication import COUNTER_BITS, weights_epoch, weights_version

    first = weights_epoch(1_800_000_000.0, -1)
    last_of_first = weights_version(first, (1 << COUNTER_BITS) - 1)
    second = weights_epoch(1_700_000_000.0, first)  # the wall clock went back 3 years
    assert second == first + 1 and weights_version(second, 1) > last_of_first
    assert weights_version(weights_epoch(1_800_000_100.0, second), 1) > weights_version(second, 5)
    assert weights_version(2**38, (1 << COUNTER_BITS) - 1) < 2**63  # fits an int64 for any real clock


@pytest.mark.slow
def test_a_learner_that_fails_at_start_leaves_no_run_folder(tmp_path: Path) -> None:
    import subprocess

    from tests.conftest import endpoint, free_port
    from tests.system_helpers import CLI

    run_dir = tmp_path / "run"
    out = subprocess.run([*CLI, "learner", "--task", "follow", "--listen", endpoint(free_port()), "--run-dir",
                          str(run_dir), "--device", "no-such-device"], capture_output=True, timeout=120)
    assert out.returncode != 0 and not run_dir.exists()
