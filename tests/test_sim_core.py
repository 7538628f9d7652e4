"""The fake robot's core: determinism by seed, latency, noise, embodiments, the simulated human's rule."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pvp4real.common.sim import PROFILES, SimulatedHuman, gaussian_density, get_profile, make_sim
from pvp4real.common.sim.person import Person, Segment

QUIET = {"v_noise": 0.0, "w_noise": 0.0, "wobble_w": 0.0}


def drive(sim, actions: np.ndarray) -> list:
    """Steps through `actions` (or until the episode ends); returns the frames."""
    frames = [sim.frame]
    for a in actions:
        if sim.done:
            break
        frames.append(sim.step(a))
    return frames


@pytest.mark.parametrize("task", ["nav", "follow"])
def test_same_seed_same_episode(task: str) -> None:
    actions = np.random.default_rng(1).uniform(-0.2, 1.0, (40, 2))
    runs = []
    for _ in range(2):
        sim = make_sim(task, "go2", seed=11)
        frames = drive(sim, actions)
        runs.append((frames, sim.robot.pose(), sim.outcome, sim.steps))
    (fa, pa, oa, sa), (fb, pb, ob, sb) = runs
    assert (pa, oa, sa) == (pb, ob, sb)
    for a, b in zip(fa, fb, strict=True):
        for key in a:
            assert np.array_equal(a[key], b[key])


def test_other_seed_other_world_and_the_world_ignores_the_policy() -> None:
    a, b = make_sim("nav", seed=1), make_sim("nav", seed=2)
    assert a.world.hazards != b.world.hazards or not np.array_equal(a.world.boxes, b.world.boxes)
    c = make_sim("nav", seed=1)
    drive(c, np.tile([1.0, 1.0], (5, 1)))
    c.reset(seed=a.episode_seed)
    assert np.array_equal(c.world.boxes, a.world.boxes)
    assert [w.trigger_x for w in c.world.walkers] == [w.trigger_x for w in a.world.walkers]


def test_reset_without_seed_gives_a_new_but_reproducible_sequence() -> None:
    def episode_seeds(sim) -> list[int]:
        seeds = []
        for _ in range(3):
            sim.reset()
            seeds.append(sim.episode_seed)
        return seeds

    seeds = episode_seeds(make_sim("follow", seed=5))
    assert seeds == episode_seeds(make_sim("follow", seed=5)) and len(set(seeds)) == 3


def test_command_latency_delays_motion() -> None:
    # a command takes effect latency_s after it is sent: one whole period of latency → no motion in it
    late = make_sim("follow", seed=0, latency_s=0.2, **QUIET)
    late.load_person(Person(3.0, 0.0, 0.0, [Segment("stand", duration_s=30.0)]))
    late.step(np.array([1.0, 0.0]))
    assert late.robot.x == 0.0 and late.robot.v == 0.0
    late.step(np.array([1.0, 0.0]))
    assert late.robot.v > 0.0


def test_noise_is_configurable() -> None:
    def lateral_drift(**overrides: float) -> float:
        sim = make_sim("follow", seed=3, **overrides)
        sim.load_person(Person(4.0, 0.0, 0.0, [Segment("walk", 20.0, 1.0)]))
        drive(sim, np.tile([0.65, 0.0], (10, 1)))
        return abs(sim.robot.y)

    assert lateral_drift(**QUIET) == 0.0
    assert lateral_drift() > 0.0


def test_embodiments_map_actions_and_differ_in_dynamics() -> None:
    for profile in PROFILES.values():
        assert profile.command(np.array([1.0, 1.0])) == (profile.v_max, profile.w_max)
        assert profile.command(np.array([-1.0, -1.0])) == (-profile.v_reverse, -profile.w_max)
        assert profile.normalise(*profile.command(np.array([0.3, -0.4]))) == pytest.approx([0.3, -0.4])
    speeds = {}
    for name in ("coco", "go2"):
        sim = make_sim("follow", name, seed=0, **QUIET)
        sim.load_person(Person(3.0, 0.0, 0.0, [Segment("walk", 30.0, 1.4)]))
        drive(sim, np.tile([0.6, 0.0], (2, 1)))
        speeds[name] = sim.robot.v
    assert speeds["go2"] < speeds["coco"]  # the legged robot lags more
    assert get_profile("coco").follow_camera != get_profile("go2").follow_camera
    with pytest.raises(ValueError, match="embodiment"):
        get_profile("tank")


def test_sim_state_carries_what_a_remote_simulated_human_needs() -> None:
    sim = make_sim("nav", seed=4)
    sim.step(np.array([0.5, 0.0]))
    state = sim.sim_state()
    assert np.array_equal(state["expert_action"], sim.expert_action())
    assert state["robot"]["x"] == sim.robot.x and state["robot"]["theta"] == sim.robot.theta
    assert state["task"] == "nav" and state["step"] == 1
    assert state["obstacles"].shape[1] == 3 and state["people"].shape[1] == 5  # (x, y, r) and (x, y, vx, vy, r)
    follow = make_sim("follow").sim_state()
    assert follow["people"][0, 0] == follow["person"]["x"] > 0


def test_gaussian_density_matches_the_formula() -> None:
    sigma = np.array([0.46, 0.14])
    a, mu = np.array([0.1, 0.2]), np.array([0.5, 0.0])
    z = (a - mu) / sigma
    expected = math.exp(-0.5 * float(z @ z)) / (2 * math.pi * 0.46 * 0.14)
    assert gaussian_density(a, mu, sigma) == pytest.approx(expected)


def test_simulated_human_engages_only_on_unlikely_actions() -> None:
    human = SimulatedHuman((0.46, 0.14), 0.05)
    expert = np.array([0.6, 0.1])
    assert human.decide(expert, expert)[0] is False
    assert human.decide(np.array([0.6, 0.1 + 0.3]), expert)[0] is False  # 2.1 σ on steering: tolerated
    engaged, a_h = human.decide(np.array([0.6, 0.1 + 0.45]), expert)  # 3.2 σ: takes over
    assert engaged and np.array_equal(a_h, expert.astype(np.float32))
    assert human.decide(np.zeros(2), np.array([3.0, -2.0]))[1].tolist() == [1.0, -1.0]  # a_h clipped
    starts = [human.step(a, expert)[1] for a in ([0.6, 0.9], [0.6, 0.9], [0.6, 0.1], [0.6, -0.9])]
    assert starts == [True, False, False, True]
    with pytest.raises(ValueError):
        SimulatedHuman((0.0, 0.1))
