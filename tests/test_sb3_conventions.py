"""SB3 conventions users rely on, each on a small env that is not the fake robot (learner/algorithm.py, buffers.py).

VecNormalize, the `info` keys, Dict observations with MultiInputPolicy, image channel counts, a raw
action outside the action space, capacity-1 buffers and a VecEnv of several envs, each with its own human.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from pvp4real.learner import PVP4Real
from pvp4real.learner.buffers import HumanNoviceBuffers
from pvp4real.learner.losses import TransitionBatch
from tests.pvp_toy_env import DictObs, DropInfoKey, OffsetObs, OverdriveHuman, ToyFollowEnv, ToyImageEnv, VecLog

SMALL_CNN = {"features_extractor_kwargs": {"kernels": [3, 3, 3, 3], "strides": [2, 1, 1, 1]}}


class RecordingBuffers(HumanNoviceBuffers):
    """The real buffers, keeping the observation batches that `train()` sampled."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.sampled: list[th.Tensor] = []

    def sample(self, batch_size: int, env: Any = None) -> TransitionBatch:
        batch = super().sample(batch_size, env)
        self.sampled.append(batch.observations.clone())
        return batch


def stored_rows(model: PVP4Real, part: str) -> dict[str, Any]:
    buf = getattr(model.replay_buffer, part)
    return buf.rows(np.arange(buf.size()))


# ------------------------------------------------------------------------------------------ VecNormalize
@pytest.mark.slow
def test_vec_normalize_stores_raw_observations_and_trains_on_normalised_ones() -> None:
    venv = VecNormalize(DummyVecEnv([lambda: OffsetObs(ToyFollowEnv())]), norm_reward=False)
    model = PVP4Real("MlpPolicy", venv, batch_size=256, seed=0, device="cpu", replay_buffer_class=RecordingBuffers)
    model.learn(400)
    rb = model.replay_buffer
    trained = th.cat(rb.sampled[-100:]).numpy()  # the last 100 of the 400 batches train() sampled
    assert len(rb.sampled) == 400 and np.abs(trained.mean(0)).max() < 0.3, trained.mean(0)
    raw = np.concatenate([stored_rows(model, "human")["observations"], stored_rows(model, "novice")["observations"]])
    assert len(raw) == 400 and abs(raw.mean() - 100.0) < 10.0  # stored raw, as SB3's buffers do
    assert np.allclose(raw.mean(0), venv.obs_rms.mean, atol=2.0)  # the same data VecNormalize saw
    normalised = rb.sample(1024, env=venv).observations.numpy()
    assert np.abs(normalised.mean(0)).max() < 0.3, normalised.mean(0)
    assert np.all((normalised.std(0) > 0.6) & (normalised.std(0) < 1.4)), normalised.std(0)
    assert rb.sample(64).observations.mean().item() > 50.0  # without the env: raw


# ------------------------------------------------------------------------------------------ info keys
@pytest.mark.parametrize(("key", "meaning"), [("takeover", "bool"), ("raw_action", "the action applied")])
def test_an_env_whose_info_lacks_a_key_fails_on_the_first_step_naming_it(key: str, meaning: str) -> None:
    model = PVP4Real("MlpPolicy", DropInfoKey(ToyFollowEnv(), key), batch_size=8, seed=0, device="cpu")
    with pytest.raises(ValueError, match=f"env info has no '{key}'") as error:
        model.learn(50)
    assert meaning in str(error.value)
    assert model.num_timesteps == 1 and model.replay_buffer.size() == 0  # the first step, nothing stored


# ------------------------------------------------------------------------------------------ Dict observations
@pytest.mark.slow
def test_dict_observations_learn_with_multi_input_policy() -> None:
    env = DictObs(ToyFollowEnv())
    model = PVP4Real("MultiInputPolicy", env, batch_size=32, seed=0, device="cpu")
    log = VecLog()
    model.learn(80, callback=log)
    takeovers = [info["takeover"] for _, _, info in log.steps]
    assert model.replay_buffer.human.size() == sum(takeovers) > 0
    assert model.replay_buffer.novice.size() == 80 - sum(takeovers)
    first = log.steps[0][1]
    novice = stored_rows(model, "novice" if not takeovers[0] else "human")
    np.testing.assert_array_equal(novice["observations"]["state"][0], first["state"])
    np.testing.assert_array_equal(novice["observations"]["prev"][0], first["prev"])
    # ToyFollowEnv: s'.prev is s.state, in every stored row of both buffers
    for part in ("human", "novice"):
        rows = stored_rows(model, part)
        np.testing.assert_array_equal(rows["next_observations"]["prev"], rows["observations"]["state"])
    assert model._n_updates == 80 and np.isfinite(model.logger.name_to_value["train/critic_loss"])
    action, _ = model.predict(env.observation_space.sample(), deterministic=True)
    assert action.shape == (2,)
    assert PVP4Real.from_spaces(env.observation_space, env.action_space, device="cpu").policy_class.__name__ \
        == "MultiInputPolicy"


# ------------------------------------------------------------------------------------------ image channels
@pytest.mark.slow
@pytest.mark.parametrize(("frame_channels", "stack"), [(3, 1), (1, 1), (3, 4), (1, 5)])
def test_images_of_any_channel_count_learn_and_are_stored_once_per_frame(frame_channels: int, stack: int) -> None:
    env = ToyImageEnv(frame_channels=frame_channels, stack=stack, episode_steps=12, record=True)
    # 12 channels divide into 4-channel frames as well: an RGB stack says its frame size
    buffer_kwargs = {"frame_channels": frame_channels} if (frame_channels, stack) == (3, 4) else {}
    model = PVP4Real("CnnPolicy", env, batch_size=8, seed=0, device="cpu", policy_kwargs=SMALL_CNN,
                     replay_buffer_kwargs=buffer_kwargs)
    model.learn(30)
    rb = model.replay_buffer
    assert rb.frames.frame_shape == (frame_channels, 24, 24) and rb.size() == 30
    episodes = 30 // 12 + 1
    assert rb.frames.frames_in_use <= 30 + episodes  # one frame a step, plus each episode's first frame
    emitted = {obs.tobytes() for obs in env.emitted}
    for part in ("human", "novice"):
        rows = stored_rows(model, part)
        for idx in (rows["observations"], rows["next_observations"]):
            assert all(stack_.tobytes() in emitted for stack_ in rb.frames.gather(idx))  # exactly what the env showed


# ------------------------------------------------------------------------------------------ raw_action
@pytest.mark.slow
def test_raw_action_outside_the_action_space_is_stored_clipped() -> None:
    model = PVP4Real("MlpPolicy", OverdriveHuman(ToyFollowEnv(), gain=3.0), batch_size=16, seed=2, device="cpu")
    log = VecLog()
    model.learn(60, callback=log)
    raw = np.array([info["raw_action"] for _, _, info in log.steps if info["takeover"]])
    assert len(raw) > 0 and np.abs(raw).max() > 1.0  # the env did report out-of-range actions
    np.testing.assert_allclose(stored_rows(model, "human")["actions"][: len(raw)], np.clip(raw, -1.0, 1.0), atol=1e-6,
                               rtol=1e-6)


# ------------------------------------------------------------------------------------------ capacity 1
@pytest.mark.slow
def test_capacity_1_buffers_on_an_image_env_hold_the_last_transition_of_each_kind() -> None:
    env = ToyImageEnv(episode_steps=10, record=True)
    model = PVP4Real("CnnPolicy", env, buffer_size=1, batch_size=4, seed=0, device="cpu", policy_kwargs=SMALL_CNN)
    log = VecLog()
    model.learn(25, callback=log)
    rb = model.replay_buffer
    assert rb.human.size() == 1 and rb.novice.size() == 1
    last = {kind: [obs for _, obs, info in log.steps if bool(info["takeover"]) == (kind == "human")][-1]
            for kind in ("human", "novice")}
    for kind, obs in last.items():
        assert np.array_equal(rb.frames.gather(stored_rows(model, kind)["observations"])[0], obs)
    assert rb.frames.frames_in_use <= 2 * 2 * 5  # two live transitions (and the linker's pin)


# ------------------------------------------------------------------------------------------ n_envs > 1
@pytest.mark.slow
def test_a_vec_env_of_three_envs_routes_each_envs_takeovers_by_env_index() -> None:
    # each env has its own human (its own ToyFollowEnv); different episode lengths keep them out of step
    venv = DummyVecEnv([lambda n=n: ToyFollowEnv(episode_steps=20 + 7 * n) for n in range(3)])
    model = PVP4Real("MlpPolicy", venv, batch_size=32, seed=0, device="cpu")
    log = VecLog()
    model.learn(90, callback=log)
    assert model.n_envs == 3 and len(log.steps) == 90
    assert model._n_updates == 30  # SB3's train_freq: one update per VecEnv step of 3 transitions
    assert {i for i, _, _ in log.steps} == {0, 1, 2}
    for part, flag in (("human", True), ("novice", False)):
        expected = sorted(obs.tobytes() for _, obs, info in log.steps if info["takeover"] == flag)
        got = sorted(row.tobytes() for row in stored_rows(model, part)["observations"])
        assert got == expected, part  # each env's step in the buffer its own human's flag chose
    assert model.replay_buffer.human.size() > 0 and model.replay_buffer.novice.size() > 0


@pytest.mark.slow
def test_a_vec_env_of_image_envs_links_frames_per_env() -> None:
    envs = [ToyImageEnv(episode_steps=15, record=True) for _ in range(2)]
    model = PVP4Real("CnnPolicy", DummyVecEnv([lambda e=e: e for e in envs]), batch_size=8, seed=0, device="cpu",
                     policy_kwargs=SMALL_CNN)
    model.learn(30)  # 15 steps of each env, interleaved
    rb = model.replay_buffer
    assert rb.size() == 30 and sorted(rb.linkers) == ["env0", "env1"]
    assert rb.frames.frames_in_use <= 30 + 2 * 2  # one frame a step per env (a shared link would cost ~6)
    emitted = {obs.tobytes() for env in envs for obs in env.emitted}
    for part in ("human", "novice"):
        idx = stored_rows(model, part)["observations"]
        assert all(s.tobytes() in emitted for s in rb.frames.gather(idx))

