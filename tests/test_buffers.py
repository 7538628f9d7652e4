"""The two buffers: routing, balanced sampling, frame-deduplicated RGB-D storage (learner/buffers.py)."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from gymnasium import spaces

from pvp4real.learner.buffers import HumanNoviceBuffers

BOX = spaces.Box(-np.inf, np.inf, (3,), dtype=np.float32)
ACT = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
IMAGE = spaces.Box(0, 255, (20, 12, 12), dtype=np.uint8)  # 5 frames of 4 channels, channel-first


def box_buffers(size: int = 100) -> HumanNoviceBuffers:
    return HumanNoviceBuffers(size, BOX, ACT, device="cpu")


def add_box(buf: HumanNoviceBuffers, value: float, intervened: bool, start: bool = False) -> None:
    obs = np.full(3, value, dtype=np.float32)
    a_n = np.array([value, -value], dtype=np.float32) / 100
    a_h = np.array([0.5, 0.5], dtype=np.float32) if intervened else None
    buf.add_transition(obs, obs + 1, a_n, a_h, intervened, takeover_start=start)


# ------------------------------------------------------------------------------------------ routing
def test_sb3_add_routes_by_takeover_and_takeover_start() -> None:
    buf = box_buffers()
    obs = np.zeros((1, 3), dtype=np.float32)
    novice = np.array([[0.1, 0.2]], dtype=np.float32)
    cases = [({"takeover": False, "raw_action": novice[0]}, "novice"),
             ({"takeover": True, "raw_action": np.array([0.9, -0.9])}, "human"),
             ({"takeover": False, "takeover_start": True, "raw_action": novice[0]}, "human"),
             ({"takeover": False, "raw_action": np.array([0.7, 0.7])}, "novice")]
    for info, _ in cases:
        buf.add(obs, obs, novice, np.zeros(1), np.array([False]), [info])
    assert (buf.human.size(), buf.novice.size()) == (2, 2)
    # D_h keeps a_n and the applied a_h, with I = takeover (the takeover-start step without takeover has I = 0)
    np.testing.assert_allclose(buf.human.actions[:2, 0], [[0.9, -0.9], [0.1, 0.2]], rtol=1e-6)
    np.testing.assert_allclose(buf.human.novice_actions[:2, 0], [[0.1, 0.2], [0.1, 0.2]], rtol=1e-6)
    assert buf.human.interventions[:2, 0].tolist() == [1.0, 0.0]
    np.testing.assert_allclose(buf.novice.actions[:2, 0], buf.novice.novice_actions[:2, 0])


def test_raw_action_in_env_units_is_scaled_to_the_buffer_range() -> None:
    wide = spaces.Box(np.array([0.0, -2.0], dtype=np.float32), np.array([1.0, 2.0], dtype=np.float32))
    buf = HumanNoviceBuffers(10, BOX, wide, device="cpu")
    obs = np.zeros((1, 3), dtype=np.float32)
    buf.add(obs, obs, np.zeros((1, 2), dtype=np.float32), np.zeros(1), np.array([False]),
            [{"takeover": True, "raw_action": np.array([1.0, -1.0])}])
    np.testing.assert_allclose(buf.human.actions[0, 0], [1.0, -0.5])


def test_raw_action_outside_the_action_space_is_clipped_to_it() -> None:
    wide = spaces.Box(np.array([0.0, -2.0], dtype=np.float32), np.array([1.0, 2.0], dtype=np.float32))
    buf = HumanNoviceBuffers(10, BOX, wide, device="cpu")
    obs = np.zeros((1, 3), dtype=np.float32)
    for raw in ([1.5, -3.0], [-0.5, 2.5]):
        buf.add(obs, obs, np.zeros((1, 2), dtype=np.float32), np.zeros(1), np.array([False]),
                [{"takeover": True, "raw_action": np.array(raw)}])
    # clipped to [0, 1] x [-2, 2] first, then scaled to [-1, 1]
    np.testing.assert_allclose(buf.human.actions[:2, 0], [[1.0, -1.0], [-1.0, 1.0]])
    buf.add_transition(obs[0], obs[0], np.zeros(2), np.array([1.7, -0.3]), intervened=True)  # feed API: a_h in [-1, 1]
    np.testing.assert_allclose(buf.human.actions[2, 0], [1.0, -0.3], rtol=1e-6)


@pytest.mark.parametrize(("info", "missing"), [
    ({"raw_action": np.zeros(2)}, "takeover"),
    ({"takeover": False}, "raw_action"),
    ({"takeover": True}, "raw_action"),
])
def test_info_without_takeover_or_raw_action_is_a_clear_error(info: dict, missing: str) -> None:
    buf = HumanNoviceBuffers(10, BOX, ACT, device="cpu", n_envs=2)
    obs = np.zeros((2, 3), dtype=np.float32)
    good = {"takeover": False, "raw_action": np.zeros(2)}
    with pytest.raises(ValueError, match=f"env info has no '{missing}'"):  # env 1 of a VecEnv of 2
        buf.add(obs, obs, np.zeros((2, 2)), np.zeros(2), np.array([False, False]), [good, info])
    assert buf.size() == 0  # env 0's step was not stored either: no half-added VecEnv step
    with pytest.raises(ValueError, match="a_h"):
        buf.add_transition(obs[0], obs[0], np.zeros(2), None, intervened=True)


def test_time_limit_ends_bootstrap_but_terminal_ends_do_not() -> None:
    buf = box_buffers()
    obs = np.zeros((1, 3), dtype=np.float32)
    base = {"takeover": False, "raw_action": np.zeros(2)}
    for info, done in (({"TimeLimit.truncated": True}, True), ({}, True), ({}, False)):
        buf.add(obs, obs, np.zeros((1, 2), dtype=np.float32), np.zeros(1), np.array([done]), [{**base, **info}])
    assert buf.novice.rows(np.arange(3))["dones"][:, 0].tolist() == [0.0, 1.0, 0.0]


# ------------------------------------------------------------------------------------------ sampling
@pytest.mark.parametrize(("n_human", "n_novice", "batch", "expected"), [
    (5, 7, 1024, (512, 512)),
    (5, 7, 7, (3, 4)),
    (0, 7, 16, (0, 16)),
    (5, 0, 16, (16, 0)),
])
def test_split_is_half_each_or_all_from_the_non_empty_buffer(n_human: int, n_novice: int, batch: int,
                                                             expected: tuple[int, int]) -> None:
    buf = box_buffers()
    for i in range(n_human):
        add_box(buf, i, intervened=True)
    for i in range(n_novice):
        add_box(buf, 100 + i, intervened=False)
    assert buf.split(batch) == expected
    sample = buf.sample(batch)
    values = sample.observations[:, 0].numpy()
    n_h = expected[0]
    assert (values[:n_h] < 100).all() and (values[n_h:] >= 100).all()  # human rows first, then novice
    assert sample.intervened_rows.tolist() == list(range(n_h))
    assert sample.interventions.shape == (batch, 1) and sample.dones.shape == (batch, 1)


def test_sampling_from_empty_buffers_is_an_error() -> None:
    with pytest.raises(ValueError, match="empty"):
        box_buffers().sample(4)


def test_balanced_sampling_covers_the_small_human_buffer_uniformly() -> None:
    np.random.seed(0)
    buf = box_buffers(1000)
    for i in range(4):
        add_box(buf, i, intervened=True)
    for i in range(500):
        add_box(buf, 100 + i, intervened=False)
    values = buf.sample(4000).observations[:2000, 0].numpy()
    counts = np.bincount(values.astype(int), minlength=4)
    assert counts.sum() == 2000 and counts.min() > 400  # about 500 each of the 4 human steps


def test_sample_carries_novice_and_applied_actions_row_by_row() -> None:
    buf = box_buffers()
    add_box(buf, 7, intervened=True)
    add_box(buf, 109, intervened=False)
    sample = buf.sample(2)
    np.testing.assert_allclose(sample.novice_actions.numpy(), [[0.07, -0.07], [1.09, -1.09]], rtol=1e-6)
    np.testing.assert_allclose(sample.actions.numpy(), [[0.5, 0.5], [1.09, -1.09]], rtol=1e-6)
    np.testing.assert_allclose(sample.next_observations[:, 0].numpy(), [8, 110])


# ------------------------------------------------------------------------------------------ RGB-D frames
def episode_stacks(rng: np.random.Generator, steps: int, frame_shape: tuple[int, ...] = (4, 12, 12),
                   stack: int = 5) -> list[np.ndarray]:
    """Channel-first stacks of one episode: the reset stack repeats its frame, then one new frame a step."""
    frames = [rng.integers(0, 256, frame_shape, dtype=np.uint8) for _ in range(steps + 1)]
    return [np.concatenate([frames[max(0, t - stack + 1 + k)] for k in range(stack)]) for t in range(steps + 1)]


def feed_episodes(buf: HumanNoviceBuffers, episodes: int, steps: int, seed: int = 0,
                  channel_last: bool = False) -> list[tuple[np.ndarray, np.ndarray, bool]]:
    rng = np.random.default_rng(seed)
    stored = []
    for _ in range(episodes):
        stacks = episode_stacks(rng, steps)
        for t in range(steps):
            intervened = (t // 3) % 2 == 1  # takeovers come and go: steps alternate between D_h and D_n
            obs, nxt = stacks[t], stacks[t + 1]
            if channel_last:
                obs, nxt = np.moveaxis(obs, 0, -1), np.moveaxis(nxt, 0, -1)
            buf.add_transition(obs, nxt, np.zeros(2), np.ones(2) if intervened else None, intervened,
                               done=t == steps - 1)
            stored.append((stacks[t], stacks[t + 1], intervened))
    return stored


def all_rows(buf: HumanNoviceBuffers, part: str) -> tuple[np.ndarray, np.ndarray]:
    b = getattr(buf, part)
    rows = b.rows(np.arange(b.size()))
    return buf.frames.gather(rows["observations"]), buf.frames.gather(rows["next_observations"])


def test_rgbd_stacks_are_rebuilt_exactly_from_frames_stored_once() -> None:
    buf = HumanNoviceBuffers(1000, IMAGE, ACT, device="cpu")
    stored = feed_episodes(buf, episodes=3, steps=20)
    # one frame per step plus the reset frame of each episode: nothing stored twice across D_h/D_n
    assert buf.frames.frames_in_use == 3 * 21
    for part, flag in (("human", True), ("novice", False)):
        obs, nxt = all_rows(buf, part)
        expected = [(s, n) for s, n, i in stored if i == flag]
        assert len(obs) == len(expected)
        for k, (s, n) in enumerate(expected):
            assert np.array_equal(obs[k], s) and np.array_equal(nxt[k], n)


def test_channel_last_stacks_from_the_actor_are_accepted() -> None:
    buf = HumanNoviceBuffers(1000, IMAGE, ACT, device="cpu")
    stored = feed_episodes(buf, episodes=1, steps=10, channel_last=True)
    obs, _ = all_rows(buf, "novice")
    assert np.array_equal(obs[0], stored[0][0])
    with pytest.raises(ValueError, match="shape"):
        buf.add_transition(np.zeros((12, 12, 19), np.uint8), np.zeros((12, 12, 20), np.uint8), np.zeros(2), None,
                           False)


def test_overwritten_transitions_free_their_frames_and_survivors_stay_intact() -> None:
    buf = HumanNoviceBuffers(8, IMAGE, ACT, device="cpu")  # each buffer wraps many times
    stored = feed_episodes(buf, episodes=6, steps=20, seed=3)
    assert buf.human.full and buf.novice.full
    # live frames are bounded by what the 16 live transitions use, not by what was ever added
    assert buf.frames.frames_in_use <= 16 * 2 + 5
    assert buf.frames.top <= 64  # freed slots are reused
    for part, flag in (("human", True), ("novice", False)):
        obs, nxt = all_rows(buf, part)
        b = getattr(buf, part)
        newest = [(s, n) for s, n, i in stored if i == flag][-8:]
        order = np.roll(np.arange(8), -b.pos)  # ring order: oldest first
        for k, (s, n) in zip(order, newest, strict=True):
            assert np.array_equal(obs[k], s) and np.array_equal(nxt[k], n)


def test_rgbd_step_costs_at_most_30_kb_at_the_paper_size() -> None:
    space = spaces.Box(0, 255, (20, 84, 84), dtype=np.uint8)
    buf = HumanNoviceBuffers(500, space, ACT, device="cpu")
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (84, 84, 4), dtype=np.uint8) for _ in range(5)]
    stack = np.concatenate(frames, axis=-1)
    for t in range(300):
        nxt = np.concatenate([stack[..., 4:], rng.integers(0, 256, (84, 84, 4), dtype=np.uint8)], axis=-1)
        intervened = t % 7 < 3
        buf.add_transition(stack, nxt, np.zeros(2), np.ones(2) if intervened else None, intervened)
        stack = nxt
    per_step = buf.storage_bytes() / buf.size()
    assert 84 * 84 * 4 <= per_step <= 30_000


def test_sampled_rgbd_batch_is_uint8_channel_first() -> None:
    buf = HumanNoviceBuffers(1000, IMAGE, ACT, device="cpu")
    feed_episodes(buf, episodes=2, steps=12)
    sample = buf.sample(16)
    assert sample.observations.shape == (16, 20, 12, 12) and sample.observations.dtype.is_floating_point is False
    assert sample.next_observations.shape == (16, 20, 12, 12)


def test_pickle_round_trip_keeps_frames_and_sampling() -> None:
    buf = HumanNoviceBuffers(100_000, IMAGE, ACT, device="cpu")
    stored = feed_episodes(buf, episodes=2, steps=10)
    blob = pickle.dumps(buf)
    assert len(blob) < 16 * 1024 * 1024  # only used frame slots travel, not the whole capacity
    back = pickle.loads(blob)
    obs, _ = all_rows(back, "novice")
    assert np.array_equal(obs[0], stored[0][0])
    feed_episodes(back, episodes=1, steps=5, seed=9)  # still usable: it grows again as needed
    assert back.sample(8).observations.shape == (8, 20, 12, 12)


# ------------------------------------------------------------------------------------------ ring contents
def assert_rings_hold_the_newest(buf: HumanNoviceBuffers, stored: list[tuple[np.ndarray, np.ndarray, bool]]) -> None:
    """Each of D_h / D_n holds exactly the newest transitions routed to it, in ring order, frames intact."""
    for part, flag in (("human", True), ("novice", False)):
        b = getattr(buf, part)
        routed = [(s, n) for s, n, i in stored if i == flag]
        assert b.size() == min(len(routed), b.buffer_size)
        if b.size() == 0:
            continue
        obs, nxt = all_rows(buf, part)
        order = np.roll(np.arange(b.size()), -b.pos) if b.full else np.arange(b.size())  # oldest first
        for k, (s, n) in zip(order, routed[-b.size():], strict=True):
            assert np.array_equal(obs[k], s) and np.array_equal(nxt[k], n), f"{part} row {k} corrupted"


def test_capacity_1_buffers_hold_their_last_transition_intact_after_every_add() -> None:
    # At capacity 1 a step's obs frames come from the transition it is overwriting: they must survive it.
    buf = HumanNoviceBuffers(1, IMAGE, ACT, device="cpu")
    rng = np.random.default_rng(5)
    stored: list[tuple[np.ndarray, np.ndarray, bool]] = []
    for episode in range(3):
        stacks = episode_stacks(rng, 6)
        for t in range(6):
            intervened = (t + episode) % 3 == 0
            buf.add_transition(stacks[t], stacks[t + 1], np.zeros(2), np.ones(2) if intervened else None, intervened)
            stored.append((stacks[t], stacks[t + 1], intervened))
            assert_rings_hold_the_newest(buf, stored)
    # both live transitions plus the linker's pin: never more than their 2·(5+5) frame slots
    assert buf.frames.frames_in_use <= 20
    sample = buf.sample(2)
    assert np.array_equal(sample.observations[0].numpy(), [s for s, _, i in stored if i][-1])
    assert np.array_equal(sample.next_observations[1].numpy(), [n for _, n, i in stored if not i][-1])


@pytest.mark.parametrize(("frame_shape", "stack", "frame_channels"), [
    ((3, 10, 10), 1, None),  # one RGB image
    ((1, 10, 10), 1, None),  # one grey image
    ((1, 10, 10), 5, None),  # 5 grey frames: 1-channel frames by default
    ((3, 10, 10), 4, 3),  # 4 RGB frames (12 channels, which 4-channel frames would also divide): say so
    ((1, 10, 10), 4, 1),  # 4 grey frames, as VecFrameStack makes them
])
def test_any_image_channel_count_is_stored_once_per_frame(frame_shape: tuple[int, ...], stack: int,
                                                         frame_channels: int | None) -> None:
    channels = frame_shape[0] * stack
    space = spaces.Box(0, 255, (channels, *frame_shape[1:]), dtype=np.uint8)
    buf = HumanNoviceBuffers(100, space, ACT, device="cpu", frame_channels=frame_channels)
    assert buf.frames.frame_shape == frame_shape and buf.stack == stack
    rng = np.random.default_rng(1)
    stored = []
    for _ in range(2):
        stacks = episode_stacks(rng, 10, frame_shape, stack)
        for t in range(10):
            buf.add_transition(stacks[t], stacks[t + 1], np.zeros(2), np.ones(2) if t % 2 else None, t % 2 == 1)
            stored.append((stacks[t], stacks[t + 1], t % 2 == 1))
    assert buf.frames.frames_in_use == 2 * 11  # the reset frame and one frame a step, per episode
    assert_rings_hold_the_newest(buf, stored)


def test_a_stack_that_is_no_whole_number_of_frames_is_refused() -> None:
    space = spaces.Box(0, 255, (10, 8, 8), dtype=np.uint8)
    with pytest.raises(ValueError, match="10 image channels are not a whole number of 4-channel frames"):
        HumanNoviceBuffers(10, space, ACT, device="cpu", frame_channels=4)


# ------------------------------------------------------------------------------------------ robots (sources)
def feed_interleaved(buf: HumanNoviceBuffers, sources: int, steps: int, frame_shape: tuple[int, ...],
                     channel_last: bool = False, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray, bool]]:
    """`sources` robots' episodes, one step of each in turn (as a fleet's Steps reach one learner)."""
    rng = np.random.default_rng(seed)
    episodes = [episode_stacks(rng, steps, frame_shape) for _ in range(sources)]
    stored = []
    for t in range(steps):
        for robot, stacks in enumerate(episodes):
            intervened = (t + robot) % 5 < 2
            obs, nxt = stacks[t], stacks[t + 1]
            if channel_last:
                obs, nxt = np.moveaxis(obs, 0, -1), np.moveaxis(nxt, 0, -1)
            buf.add_transition(obs, nxt, np.zeros(2), np.ones(2) if intervened else None, intervened,
                               source=f"robot{robot}")
            stored.append((stacks[t], stacks[t + 1], intervened))
    return stored


def test_four_interleaved_robots_on_nav_cost_at_most_30_kb_a_step_and_sample_what_they_added() -> None:
    space = spaces.Box(0, 255, (20, 84, 84), dtype=np.uint8)  # nav: uint8[84, 84, 20] from the actor
    buf = HumanNoviceBuffers(1000, space, ACT, device="cpu")
    stored = feed_interleaved(buf, sources=4, steps=60, frame_shape=(4, 84, 84), channel_last=True)
    per_step = buf.storage_bytes() / buf.size()
    assert buf.size() == 240 and per_step <= 30_000, per_step
    assert buf.frames.frames_in_use == 4 * 61  # each robot: its reset frame, then one frame a step
    assert_rings_hold_the_newest(buf, stored)
    added = {s.tobytes() for s, _, _ in stored}
    added_next = {n.tobytes() for _, n, _ in stored}
    sample = buf.sample(64)
    assert all(o.numpy().tobytes() in added for o in sample.observations)
    assert all(o.numpy().tobytes() in added_next for o in sample.next_observations)


def test_robots_overwriting_each_other_in_small_rings_keep_every_stored_stack_intact() -> None:
    # 4 robots, rings of 2: a robot's last transition is overwritten by the others' before its next step,
    # and its next step's obs still uses that transition's frames
    buf = HumanNoviceBuffers(2, IMAGE, ACT, device="cpu")
    stored = feed_interleaved(buf, sources=4, steps=30, frame_shape=(4, 12, 12), seed=2)
    assert_rings_hold_the_newest(buf, stored)
    assert buf.frames.frames_in_use <= 2 * 2 * 10 + 4 * 10  # the live rows, plus each robot's pinned stacks


def test_the_number_of_robot_links_is_bounded_and_the_idle_one_goes_first() -> None:
    buf = HumanNoviceBuffers(1000, IMAGE, ACT, device="cpu", max_sources=2)
    rng = np.random.default_rng(4)
    stacks = {name: episode_stacks(rng, 6) for name in ("a", "b", "c")}
    stored = []
    for t, name in enumerate("ababcbcb"):  # "a" is idle from t = 3 on and goes when "c" comes
        k = t // 2
        buf.add_transition(stacks[name][k], stacks[name][k + 1], np.zeros(2), None, False, source=name)
        stored.append((stacks[name][k], stacks[name][k + 1], False))
        assert len(buf.linkers) <= 2
    assert list(buf.linkers) == ["c", "b"]
    assert_rings_hold_the_newest(buf, stored)


def test_sb3_add_links_frames_per_env_of_a_vec_env() -> None:
    buf = HumanNoviceBuffers(100, IMAGE, ACT, device="cpu", n_envs=3)
    rng = np.random.default_rng(6)
    episodes = [episode_stacks(rng, 8) for _ in range(3)]
    info = {"takeover": False, "raw_action": np.zeros(2)}
    for t in range(8):
        buf.add(np.stack([e[t] for e in episodes]), np.stack([e[t + 1] for e in episodes]),
                np.zeros((3, 2), dtype=np.float32), np.zeros(3), np.zeros(3, dtype=bool), [info] * 3)
    assert sorted(buf.linkers) == ["env0", "env1", "env2"]
    assert buf.frames.frames_in_use == 3 * 9


# ------------------------------------------------------------------------------------------ Dict observations
DICT = spaces.Dict({"pose": spaces.Box(-np.inf, np.inf, (3,), dtype=np.float32),
                    "scan": spaces.Box(0.0, 10.0, (5,), dtype=np.float32)})


def test_dict_observations_are_stored_per_key_and_sampled_as_dicts() -> None:
    buf = HumanNoviceBuffers(10, DICT, ACT, device="cpu")
    for i in range(6):
        obs = {"pose": np.full(3, i, np.float32), "scan": np.full(5, i / 10, np.float32)}
        nxt = {"pose": obs["pose"] + 1, "scan": obs["scan"] + 1}
        buf.add_transition(obs, nxt, np.zeros(2), np.ones(2) if i < 2 else None, i < 2)
    assert buf.human.observations["pose"][:2, 0, 0].tolist() == [0.0, 1.0]
    np.testing.assert_allclose(buf.novice.next_observations["scan"][:4, 0, 0], [1.2, 1.3, 1.4, 1.5])
    sample = buf.sample(8)
    assert set(sample.observations) == {"pose", "scan"} and sample.observations["scan"].shape == (8, 5)
    np.testing.assert_allclose(sample.next_observations["pose"][:, 0].numpy(),
                               sample.observations["pose"][:, 0].numpy() + 1)
    assert (sample.observations["pose"][:4, 0] < 2).all() and (sample.observations["pose"][4:, 0] >= 2).all()
    assert buf.storage_bytes() == 6 * (2 * (3 + 5) * 4 + 2 * 2 * 4 + 4 * 4)
    with pytest.raises(ValueError, match="keys"):
        buf.add_transition({"pose": np.zeros(3)}, {"pose": np.zeros(3)}, np.zeros(2), None, False)
