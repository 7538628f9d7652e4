"""Ingest: consecutive Steps of one episode become transitions; gaps are counted and never bridged."""

from __future__ import annotations

import numpy as np

from pvp4real.common.obs import FrameStack
from pvp4real.common.protocol import Step, decode, encode
from pvp4real.learner.ingest import Ingest


def box(i: int) -> np.ndarray:
    return np.array([0.01 * i, 0.5, 0.1, 0.2, 1.0], np.float32)


def step(i: int, episode: str = "e0", robot: str = "r0", done: bool = False, reason: str = "",
         intervened: bool = False) -> Step:
    a_h = np.array([0.5, -0.5], np.float32) if intervened else None
    return Step(robot=robot, episode=episode, index=i, a_n=np.array([0.1, 0.2], np.float32), a_h=a_h,
                intervened=intervened, box=box(i), done=done, terminal_reason=reason)


def feed(ingest: Ingest, steps: list[Step]) -> list:
    out = [ingest.add(decode(encode(s), Step)) for s in steps]
    return [t for t in out if t is not None]


def test_consecutive_steps_pair_into_transitions_with_the_actors_stacks() -> None:
    ingest = Ingest("follow")
    transitions = feed(ingest, [step(i) for i in range(8)])
    assert [t.index for t in transitions] == list(range(7))
    stack = FrameStack("follow")
    expected = [stack.reset({"box": box(0)})] + [stack.push({"box": box(i)}) for i in range(1, 8)]
    for t in transitions:
        np.testing.assert_array_equal(t.obs, expected[t.index])
        np.testing.assert_array_equal(t.next_obs, expected[t.index + 1])
    assert ingest.stats.transitions == 7 and ingest.stats.gaps == 0


def test_a_gap_is_counted_and_no_transition_spans_it_or_uses_a_cut_stack() -> None:
    ingest = Ingest("follow")
    steps = [step(i) for i in range(4)] + [step(i) for i in range(6, 16)]
    transitions = feed(ingest, steps)
    indices = [t.index for t in transitions]
    assert indices == [0, 1, 2, *range(10, 15)]  # after the gap, 5 frames are needed again
    assert ingest.stats.gaps == 1 and ingest.stats.missing_steps == 2


def test_duplicates_and_replays_are_dropped() -> None:
    ingest = Ingest("follow")
    steps = [step(i) for i in range(5)]
    transitions = feed(ingest, steps + steps[2:] + [step(5)])
    assert [t.index for t in transitions] == [0, 1, 2, 3, 4]
    assert ingest.stats.duplicates == 3


def test_terminal_step_sets_done_and_closes_the_episode() -> None:
    ingest = Ingest("follow")
    steps = [step(0), step(1, intervened=True), step(2, done=True, reason="collision")]
    transitions = feed(ingest, [*steps, step(2, done=True, reason="collision")])
    assert [(t.done, t.timeout, t.intervened) for t in transitions] == [(False, False, False), (True, False, True)]
    np.testing.assert_array_equal(transitions[1].a_h, [0.5, -0.5])
    assert ingest.stats.finished == {"collision": 1} and ingest.stats.duplicates == 1


def test_timeout_is_a_truncation_not_a_terminal() -> None:
    (t,) = feed(Ingest("follow"), [step(0), step(1, done=True, reason="timeout")])
    assert t.timeout and not t.done


def test_episodes_and_robots_never_mix() -> None:
    ingest = Ingest("follow")
    steps = [step(0, "a"), step(0, "b"), step(1, "a"), step(0, "a", robot="r1"), step(1, "b"), step(1, "a", robot="r1")]
    transitions = feed(ingest, steps)
    assert sorted(t.episode for t in transitions) == ["a", "a", "b"]
    assert ingest.stats.episodes == 3 and ingest.stats.gaps == 0


def test_late_join_mid_episode_counts_a_gap() -> None:
    ingest = Ingest("follow")
    transitions = feed(ingest, [step(i) for i in range(10, 20)])
    assert [t.index for t in transitions] == list(range(14, 19))
    assert ingest.stats.gaps == 1 and ingest.stats.missing_steps == 10
