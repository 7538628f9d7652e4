"""PVP4Real as an SB3 algorithm: learn() on a simulated-human env, the feed API, update order, save/load."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from pvp4real.learner import PVP4Real
from pvp4real.learner.networks import prepare, twin_q
from tests.pvp_toy_env import TakeoverLog, ToyFollowEnv, ToyImageEnv

ACT = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
BOX = spaces.Box(-np.inf, np.inf, (4,), dtype=np.float32)


def params_of(module: th.nn.Module) -> list[th.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def same(a: list[th.Tensor], b: list[th.Tensor]) -> bool:
    return all(th.equal(x, y) for x, y in zip(a, b, strict=True))


def fed_model(variant: str = "pvp4real", n: int = 40, seed: int = 0, **kwargs: object) -> PVP4Real:
    model = PVP4Real.from_spaces(BOX, ACT, variant=variant, batch_size=16, seed=seed, device="cpu", **kwargs)
    rng = np.random.default_rng(seed)
    for i in range(n):
        obs = rng.normal(size=4).astype(np.float32)
        intervened = i % 2 == 0
        model.add_transition(obs, obs * 0.9, rng.uniform(-1, 1, 2), np.array([0.5, -0.5]) if intervened else None,
                             intervened, takeover_start=i % 8 == 0, done=i % 10 == 9)
    return model


@pytest.mark.slow
def test_learn_on_a_simulated_human_env_routes_takeovers_and_trains_from_the_first_step() -> None:
    env = ToyFollowEnv()
    model = PVP4Real("MlpPolicy", env, batch_size=32, seed=1, device="cpu")
    assert model.policy_delay == 1  # the policy learns at every interaction
    log = TakeoverLog()
    model.learn(60, callback=log)
    rb = model.replay_buffer
    assert rb.human.size() == sum(log.takeovers) and rb.novice.size() == 60 - sum(log.takeovers)
    assert model._n_updates == 60  # one update per env step, starting at the first
    values = model.logger.name_to_value
    for key in ("critic_td_loss", "critic_proxy_loss", "actor_q_loss", "actor_bc_loss", "q_human", "q_novice",
                "buffer_human", "buffer_novice", "updates_per_s"):
        assert f"train/{key}" in values
    assert values["train/buffer_human"] + values["train/buffer_novice"] == 60


@pytest.mark.slow
def test_learn_on_an_image_env_with_the_cnn_policy() -> None:
    env = ToyImageEnv(episode_steps=15)
    model = PVP4Real("CnnPolicy", env, batch_size=8, seed=0, device="cpu",
                     policy_kwargs={"features_extractor_kwargs": {"kernels": [3, 3, 3, 3], "strides": [2, 1, 1, 1]}})
    model.learn(30)
    rb = model.replay_buffer
    assert rb.size() == 30 and rb.frames is not None
    assert rb.frames.frames_in_use <= 30 + 2 * 5  # about one frame a step, plus the episodes' first frames
    assert model.actor.features_extractor is not model.critic.features_extractor  # not shared


def test_update_order_critic_every_step_actor_and_targets_every_policy_delay() -> None:
    model = fed_model(policy_delay=2)
    actor, critic, actor_t, critic_t = (params_of(m) for m in (model.actor, model.critic, model.actor_target,
                                                                 model.critic_target))
    model.train(1)
    assert not same(critic, params_of(model.critic))
    assert same(actor, params_of(model.actor)) and same(actor_t, params_of(model.actor_target))
    assert same(critic_t, params_of(model.critic_target))
    critic = params_of(model.critic)
    model.train(1)
    assert not same(critic, params_of(model.critic)) and not same(actor, params_of(model.actor))
    assert not same(actor_t, params_of(model.actor_target)) and not same(critic_t, params_of(model.critic_target))


def test_polyak_update_uses_tau() -> None:
    model = fed_model(tau=0.05, policy_delay=2)
    before_t = params_of(model.critic_target)
    model.train(2)
    after, after_t = params_of(model.critic), params_of(model.critic_target)
    for b, a, t in zip(before_t, after, after_t, strict=True):
        th.testing.assert_close(t, 0.95 * b + 0.05 * a)


def test_train_is_a_no_op_on_empty_buffers() -> None:
    model = PVP4Real.from_spaces(BOX, ACT, batch_size=8, device="cpu")
    model.train(3)
    assert model._n_updates == 0


@pytest.mark.parametrize("only", ["human", "novice"])
def test_training_works_while_one_buffer_is_empty(only: str) -> None:
    model = PVP4Real.from_spaces(BOX, ACT, batch_size=8, device="cpu", seed=0)
    for i in range(10):
        obs = np.full(4, i, dtype=np.float32)
        model.add_transition(obs, obs, np.zeros(2), np.ones(2) if only == "human" else None, only == "human")
    model.train(4)
    assert model._n_updates == 4
    assert model.logger.name_to_value[f"train/buffer_{only}"] == 10


@pytest.mark.slow
def test_proxy_value_separates_human_from_intervened_novice_actions() -> None:
    model = fed_model(n=64, seed=3)
    model.train(150)
    rb = model.replay_buffer
    rows = rb.human.rows(np.arange(rb.human.size()))
    obs = th.as_tensor(rows["observations"])
    q_h = model.critic.q1_forward(obs, th.as_tensor(rows["actions"]))
    q_n = model.critic.q1_forward(obs, th.as_tensor(rows["novice_actions"]))
    assert (q_h.mean() - q_n.mean()).item() > 0.5  # towards +B and -B


@pytest.mark.slow
def test_bc_variant_imitates_the_human_action() -> None:
    model = fed_model(variant="bc", n=40, seed=4, learning_rate=1e-3)
    model.train(200)
    obs = th.as_tensor(model.replay_buffer.human.rows(np.arange(20))["observations"])
    with th.no_grad():
        err = (model.actor(obs) - th.tensor([0.5, -0.5])).abs().mean().item()
    assert err < 0.1


def test_twin_q_shares_features_and_matches_the_critic_on_the_chosen_rows() -> None:
    env = ToyImageEnv()
    model = PVP4Real("CnnPolicy", env, batch_size=8, seed=0, device="cpu",
                     policy_kwargs={"features_extractor_kwargs": {"kernels": [3, 3, 3, 3], "strides": [2, 1, 1, 1]}})
    obs = th.randint(0, 256, (6, 20, 24, 24), dtype=th.uint8)
    a, a_n = th.rand(6, 2) * 2 - 1, th.rand(6, 2) * 2 - 1
    rows = th.tensor([1, 4])
    q_all, q_rows = twin_q(model.critic, prepare(obs, model.observation_space), a, rows, a_n[rows])
    for got, want in zip(q_all, model.critic(obs, a), strict=True):
        th.testing.assert_close(got, want)
    for got, want in zip(q_rows, model.critic(obs[rows], a_n[rows]), strict=True):
        th.testing.assert_close(got, want)


def test_feed_api_with_channel_last_rgbd_observations() -> None:
    space = spaces.Box(0, 255, (84, 84, 20), dtype=np.uint8)
    model = PVP4Real.from_spaces(space, ACT, batch_size=4, device="cpu", seed=0)
    assert model.observation_space.shape == (20, 84, 84)
    rng = np.random.default_rng(0)
    stack = rng.integers(0, 256, (84, 84, 20), dtype=np.uint8)
    for i in range(6):
        nxt = np.concatenate([stack[..., 4:], rng.integers(0, 256, (84, 84, 4), dtype=np.uint8)], axis=-1)
        model.add_transition(stack, nxt, np.zeros(2), np.ones(2) if i < 3 else None, i < 3)
        stack = nxt
    model.train(1)
    assert model.replay_buffer.frames.frames_in_use == 5 + 6
    assert model.num_timesteps == 6


def test_save_and_load_with_sb3_zip_and_buffers_on_request(tmp_path: Path) -> None:
    model = fed_model(variant="pvp", proxy_value=2.0, bc_weight=0.5, tau=0.1)
    model.train(3)
    model.save(tmp_path / "model.zip")
    model.save_replay_buffer(tmp_path / "buffers.pkl")
    loaded = PVP4Real.load(tmp_path / "model.zip", device="cpu")
    assert (loaded.variant, loaded.proxy_value, loaded.bc_weight, loaded.tau) == ("pvp", 2.0, 0.5, 0.1)
    assert loaded.replay_buffer.size() == 0  # buffers only on request
    obs = np.ones(4, dtype=np.float32)
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    loaded.load_replay_buffer(tmp_path / "buffers.pkl")
    assert (loaded.replay_buffer.human.size(), loaded.replay_buffer.novice.size()) == (20, 20)
    loaded.train(2)  # a loaded model trains (and logs) without learn()
    assert loaded.logger.name_to_value["train/buffer_human"] == 20


def test_unknown_variant_is_rejected() -> None:
    with pytest.raises(ValueError, match="variant"):
        PVP4Real.from_spaces(BOX, ACT, variant="haco")


def test_reward_td3_baseline_has_the_paper_networks_and_learns_from_reward() -> None:
    from pvp4real.learner.baselines import reward_td3

    model = reward_td3(ToyFollowEnv(human=False), seed=0, batch_size=16, device="cpu")
    assert [m.out_features for m in model.actor.mu if isinstance(m, th.nn.Linear)] == [256, 256, 2]
    assert (model.tau, model.gamma, model.learning_rate) == (0.05, 0.99, 1e-4)
    model.learn(20)
    assert model.replay_buffer.size() == 20 and model.replay_buffer.rewards[:20].min() < 0  # it sees the reward


@pytest.mark.slow
def test_offline_bc_fits_the_expert_actions() -> None:
    from pvp4real.learner.baselines import offline_bc

    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, (256, 4)).astype(np.float32)
    actions = np.clip(obs[:, :2] * [1.5, -0.8], -1, 1).astype(np.float32)
    model = offline_bc(obs, actions, BOX, epochs=150, batch_size=64, learning_rate=1e-3, seed=0, device="cpu")
    spec, _ = model.export_policy()
    with th.no_grad():
        err = (model.actor(th.as_tensor(obs)) - th.as_tensor(actions)).abs().mean().item()
    assert err < 0.05 and spec["kind"] == "mlp"


def reference_update(model: PVP4Real, batch: object) -> None:
    """One update written with SB3's own network calls (each preprocesses uint8 images itself), the paper's
    losses and SB3's order: what `PVP4Real.train` must compute with its one-pass preprocessing and reuse."""
    from stable_baselines3.common.utils import polyak_update

    from pvp4real.learner import losses

    with th.no_grad():
        target = losses.td_target(batch, model.actor_target, model.critic_target, model.gamma,
                                  model.target_policy_noise, model.target_noise_clip)
    rows = batch.intervened_rows
    q_applied = list(model.critic(batch.observations, batch.actions))
    q_novice = list(model.critic(batch.observations[rows], batch.novice_actions[rows]))
    loss, _ = losses.critic_loss(batch, q_applied, q_novice, target, model.proxy_value)
    model.critic.optimizer.zero_grad()
    loss.backward()
    model.critic.optimizer.step()
    actions = model.actor(batch.observations)
    loss, _ = losses.actor_loss(batch, actions, model.critic.q1_forward(batch.observations, actions), model.bc_weight)
    model.actor.optimizer.zero_grad()
    loss.backward()
    model.actor.optimizer.step()
    polyak_update(model.critic.parameters(), model.critic_target.parameters(), model.tau)
    polyak_update(model.actor.parameters(), model.actor_target.parameters(), model.tau)


@pytest.mark.slow
@pytest.mark.parametrize("share", [False, True])
def test_one_pass_preprocessing_and_feature_reuse_compute_sb3s_update(share: bool) -> None:
    """Same batch, same noise: the fast update (prepared channels-last batch, features of s and s' once when the
    extractor is shared) leaves every parameter where SB3's calls leave it."""
    import copy

    env = ToyImageEnv(episode_steps=15)
    kwargs = {"features_extractor_kwargs": {"kernels": [3, 3, 3, 3], "strides": [2, 1, 1, 1]},
              "share_features_extractor": share}
    model = PVP4Real("CnnPolicy", env, batch_size=8, seed=0, device="cpu", policy_kwargs=kwargs)
    model.learn(20)
    assert (model.critic.features_extractor is model.actor.features_extractor) == share
    twin = copy.deepcopy(model)
    np.random.seed(7)
    th.manual_seed(7)
    model.train(1)
    np.random.seed(7)
    th.manual_seed(7)
    reference_update(twin, twin.replay_buffer.sample(twin.batch_size))
    for name in ("actor", "critic", "actor_target", "critic_target"):
        for got, want in zip(params_of(getattr(model, name)), params_of(getattr(twin, name)), strict=True):
            th.testing.assert_close(got, want, rtol=1e-4, atol=1e-6)


def test_export_policy_copies_and_leaves_the_training_rng_alone() -> None:
    """Publishing weights must not change what training does next (a paced run is deterministic only so)."""
    model = fed_model()
    state = th.random.get_rng_state()
    _spec, params = model.export_policy()
    assert th.equal(th.random.get_rng_state(), state)
    name = next(iter(params))
    before = params[name].copy()
    model.train(3)
    assert np.array_equal(params[name], before) and params[name].flags["C_CONTIGUOUS"]
