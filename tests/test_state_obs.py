"""Nav's privileged state vector (common.sim.state_obs) and `bench learning --obs state`, its upper bound."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from pvp4real.bench import learning as bench_learning
from pvp4real.common.policy_net import build_policy, load_params
from pvp4real.common.sim import make_sim
from pvp4real.common.sim.evaluate import evaluate
from pvp4real.common.sim.nav_world import MID_Y, NavWorld, building_look
from pvp4real.common.sim.state_obs import FIELDS, STATE_DIM, privileged_obs
from pvp4real.common.sim.walkers import Walker
from pvp4real.learner.algorithm import PVP4Real
from pvp4real.learner.baselines import collect_expert, make_env


def world(boxes=(), bins=(), walkers=(), start=(2.0, 1.0, 0.0)) -> NavWorld:
    """A hand-built corridor: no doors, these boxes, bins and people."""
    boxes, bins = np.array(boxes, np.float64).reshape(-1, 4), np.array(bins, np.float64).reshape(-1, 4)
    return NavWorld(boxes=boxes, box_height=np.ones(len(boxes)), box_colour=np.full((len(boxes), 3), 0.5),
                    bins=bins, bin_colour=np.full((len(bins), 3), 0.5), walkers=list(walkers), recesses=[],
                    hazards=[], start=start, look=building_look())


def person(x: float, y: float, vx: float = 0.0, vy: float = 0.0, kind: str = "crossing") -> Walker:
    walker = Walker(kind, x, y, [], trigger_x=math.inf)
    walker.vx, walker.vy = vx, vy
    return walker


def entries(vec: np.ndarray, prefix: str) -> list[float]:
    return [float(v) for name, v in zip(FIELDS, vec, strict=True) if name.startswith(prefix)]


@pytest.mark.parametrize("scenario", ["train", "static", "dynamic", "estop"])
def test_the_vector_has_a_fixed_shape_and_stays_in_bounds_along_an_episode(scenario: str) -> None:
    sim = make_sim("nav", seed=5, scenario=scenario)
    seen = [privileged_obs(sim)]
    for _ in range(80):
        if sim.done:
            break
        sim.step(sim.expert_action())
        seen.append(privileged_obs(sim))
    vecs = np.stack(seen)
    assert vecs.dtype == np.float32 and vecs.shape[1] == STATE_DIM == len(FIELDS)
    assert np.isfinite(vecs).all() and vecs.min() >= -1.0 and vecs.max() <= 1.0
    if scenario != "train":
        assert vecs[:, FIELDS.index("obstacle0_present")].any() or vecs[:, FIELDS.index("person0_present")].any()


def test_a_hand_built_corridor_gives_the_hand_computed_entries() -> None:
    sim = make_sim("nav", seed=0)
    sim.load_world(world(
        boxes=[(5.0, 0.9, 5.6, 1.5), (0.0, 0.2, 0.5, 0.6), (10.5, 0.2, 11.0, 0.6)],  # ahead; behind; beyond 8 m
        bins=[(4.0, 2.0, 0.3, 1.0)],  # its bounding square (3.7, 1.7, 4.3, 2.3) is nearer than the first box
        walkers=[person(3.0, 1.5, 0.5, -0.4), person(6.0, 1.0), person(7.5, 2.0),
                 person(9.0, 1.0),  # a fourth within range: dropped
                 person(4.0, -0.5),  # inside a door recess: hidden
                 person(11.0, 1.0), person(0.5, 1.0)]))  # beyond 8 m; 1.5 m behind
    vec = privileged_obs(sim)
    # robot at (2, 1), heading 0, standing: y (1 - 1.25) / 1 m, goal (19 - 2) / 20
    np.testing.assert_allclose(vec[:6], [-0.25, 1.0, 0.0, 0.0, 0.0, 0.85], atol=1e-6)
    np.testing.assert_allclose(entries(vec, "obstacle"), [
        1.0, 2.0 / 8, 1.0, 0.3 / 0.5, 0.3 / 0.5,  # the bin, 1.84 m away: dx 2, dy 1 m, half-sizes 0.3
        1.0, 3.3 / 8, 0.2, 0.3 / 0.5, 0.3 / 0.5], atol=1e-6)  # the box, 3 m away
    np.testing.assert_allclose(entries(vec, "person"), [
        1.0, 1.0 / 8, 0.5, 0.5 / 2, -0.4 / 2,
        1.0, 4.0 / 8, 0.0, 0.0, 0.0,
        1.0, 5.5 / 8, 1.0, 0.0, 0.0], atol=1e-6)


def test_empty_slots_are_zero() -> None:
    sim = make_sim("nav", seed=0)
    sim.load_world(world(walkers=[person(4.0, 1.0)]))
    vec = privileged_obs(sim)
    assert not any(entries(vec, "obstacle")) and not any(entries(vec, "person1")) and not any(entries(vec, "person2"))


def test_a_persons_kind_is_not_observable() -> None:
    sims = []
    for kind in ("headon", "estop"):
        sim = make_sim("nav", seed=0, v_noise=0.0, w_noise=0.0)
        sim.load_world(world(walkers=[person(5.0, MID_Y, -0.8, 0.0, kind=kind)], start=(0.5, MID_Y, 0.0)))
        sims.append(sim)
    for _ in range(10):
        a, b = (privileged_obs(s) for s in sims)
        np.testing.assert_array_equal(a, b)
        for s in sims:
            s.step(np.array([0.5, 0.1]))


def test_the_state_env_and_the_evaluation_observe_the_vector() -> None:
    env = make_env("nav", obs="state")
    obs, _ = env.reset(seed=3)
    assert env.observation_space.shape == (STATE_DIM,) and env.observation_space.contains(obs)
    obs, *_ = env.step(np.zeros(2, np.float32))
    np.testing.assert_array_equal(obs, privileged_obs(env.unwrapped.sim))
    env.close()
    shapes = set()

    def policy(o: np.ndarray) -> np.ndarray:
        shapes.add((o.shape, o.dtype))
        return np.array([0.6, 0.0], np.float32)

    evaluate(policy, "nav", trials=1, subtasks=["straight"], obs="state")
    assert shapes == {((STATE_DIM,), np.dtype(np.float32))}
    with pytest.raises(ValueError, match="only the nav task"):
        make_env("follow", obs="state")


def test_expert_data_and_the_exported_mlp_take_the_vector() -> None:
    obs, actions = collect_expert("nav", "coco", 12, seed=0, obs="state")
    assert obs.shape == (12, STATE_DIM) and actions.shape == (12, 2)
    env = make_env("nav", obs="state")
    model = PVP4Real("MlpPolicy", env, batch_size=8, seed=0, device="cpu")
    spec, params = model.export_policy()
    assert spec["kind"] == "mlp" and spec["obs_shape"] == [STATE_DIM] and spec["hidden"] == [256, 256]
    net = build_policy(spec)
    load_params(net, params)
    with torch.no_grad():
        exported = net(torch.as_tensor(obs[:2])).numpy()
    np.testing.assert_allclose(exported, model.predict(obs[:2], deterministic=True)[0], atol=1e-5)
    env.close()


@pytest.mark.slow
def test_bench_learning_on_the_state_trains_and_evaluates_on_it(tmp_path: Path) -> None:
    out = tmp_path / "state.json"
    assert bench_learning.cli(["--task", "nav", "--obs", "state", "--steps", "60", "--seeds", "1", "--trials", "1",
                               "--eval-every", "0", "--methods", "pvp4real,bc_offline", "--bc-epochs", "2",
                               "--device", "cpu", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["config"]["obs"] == "state" and data["config"]["look"] == "building"
    assert data["config"]["batch_size"] == 1024  # an MLP: the paper's N on a CPU too
    assert [r["method"] for r in data["rows"]] == ["pvp4real", "bc_offline"]
    assert set(data["figures"]["summary"]["pvp4real"]["success_mean"]) == {"straight", "static", "dynamic", "estop"}


def test_bench_learning_refuses_a_state_for_follow() -> None:
    with pytest.raises(SystemExit):
        bench_learning.parse(["--task", "follow", "--obs", "state"])


def test_look_reaches_the_env_and_the_expert_data() -> None:
    args = bench_learning.parse(["--task", "nav", "--look", "random", "--device", "cpu"])
    assert bench_learning.sim_options(args) == {"obs": "image", "look": "random"}
    env = make_env("nav", **bench_learning.sim_options(args))
    assert env.unwrapped.sim.look == "random"
    env.close()
    assert make_env("nav", obs="state", look="random").unwrapped.sim.look == "random"
    with pytest.raises(SystemExit):
        bench_learning.parse(["--task", "follow", "--look", "random"])
