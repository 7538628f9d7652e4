"""The Gymnasium envs with the simulated human inside."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import pvp4real.common.sim  # noqa: F401  (registers the envs)
from pvp4real.common.obs import observation_space


@pytest.mark.parametrize("env_id", ["Pvp4Real/Nav-v0", "Pvp4Real/Follow-v0"])
def test_check_env_passes(env_id: str) -> None:
    env = gym.make(env_id)
    check_env(env.unwrapped, skip_render_check=False)
    env.close()


def test_embodiment_option_and_spaces() -> None:
    env = gym.make("Pvp4Real/Follow-v0", embodiment="go2")
    assert env.unwrapped.sim.profile.name == "go2"
    assert env.observation_space == observation_space("follow")
    obs, info = env.reset(seed=3)
    assert obs.shape == (25,) and info["episode_seed"] >= 0
    nav = gym.make("Pvp4Real/Nav-v0", scenario="estop")
    obs, info = nav.reset(seed=1)
    assert obs.shape == (84, 84, 20) and obs.dtype == np.uint8 and info["scenario"] == "estop"


def test_reset_with_a_seed_is_deterministic() -> None:
    env = gym.make("Pvp4Real/Nav-v0")
    a, _ = env.reset(seed=7)
    env.step(np.array([1.0, 0.3], np.float32))
    b, _ = env.reset(seed=7)
    assert np.array_equal(a, b)


def test_the_simulated_human_takes_over_and_reports_it() -> None:
    env = gym.make("Pvp4Real/Follow-v0")
    env.reset(seed=0)
    sim = env.unwrapped.sim
    follow = sim.expert_action()
    _, _, _, _, info = env.step(follow)  # the expert's own action: no takeover
    assert not info["takeover"] and not info["takeover_start"]
    assert np.array_equal(info["raw_action"], follow) and np.array_equal(info["a_n"], follow)
    infos = []
    for _ in range(3):  # steer hard away from the person: the human takes over and drives
        expert = sim.expert_action()
        infos.append(env.step(np.array([expert[0], -1.0], np.float32))[4])
        assert np.array_equal(infos[-1]["raw_action"], np.clip(expert, -1, 1))
    assert [i["takeover"] for i in infos] == [True, True, True]
    assert [i["takeover_start"] for i in infos] == [True, False, False]
    _, _, _, _, info = env.step(sim.expert_action())
    assert not info["takeover"]


def test_without_the_human_the_novice_drives_until_the_end_reason() -> None:
    env = gym.make("Pvp4Real/Follow-v0", human=False)
    env.reset(seed=0)
    for _ in range(300):
        _, reward, terminated, truncated, info = env.step(np.array([0.0, -1.0], np.float32))
        assert not info["takeover"] and isinstance(reward, float)
        if terminated or truncated:
            break
    assert terminated and info["reason"] == "lost" and info["score"] == 0.0
