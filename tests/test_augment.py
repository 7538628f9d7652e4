"""DrQ's random shift of image batches (learner.augment) and PVP4Real's `augment` option."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import torch as th
import torch.nn.functional as F
from gymnasium import spaces

from pvp4real.learner import PVP4Real
from pvp4real.learner.augment import augment, random_shift, shift
from pvp4real.learner.baselines import offline_bc
from pvp4real.learner.networks import prepare
from tests.pvp_toy_env import ToyImageEnv

IMAGES = spaces.Box(0, 255, (20, 84, 84), dtype=np.uint8)
CNN_KWARGS = {"features_extractor_kwargs": {"kernels": [3, 3, 3, 3], "strides": [2, 1, 1, 1]}}


def test_a_shift_of_the_padded_image_is_the_hand_computed_crop() -> None:
    image = th.arange(1, 10, dtype=th.float32).reshape(1, 1, 3, 3)  # rows 1 2 3 / 4 5 6 / 7 8 9
    top_left = shift(image, th.tensor([0]), th.tensor([0]), pad=1)
    assert top_left[0, 0].tolist() == [[1, 1, 2], [1, 1, 2], [4, 4, 5]]
    down_one = shift(image, th.tensor([2]), th.tensor([1]), pad=1)  # 2 rows down the padded image, 1 column in
    assert down_one[0, 0].tolist() == [[4, 5, 6], [7, 8, 9], [7, 8, 9]]
    assert th.equal(shift(image, th.tensor([1]), th.tensor([1]), pad=1), image)  # (pad, pad): unshifted


def test_every_offset_equals_replicate_padding_then_cropping() -> None:
    gen = th.Generator().manual_seed(0)
    images = th.rand(6, 3, 7, 9, generator=gen)
    dy, dx = th.tensor([0, 1, 2, 3, 4, 2]), th.tensor([4, 3, 2, 1, 0, 2])
    padded = F.pad(images, (2, 2, 2, 2), mode="replicate")
    expected = th.stack([padded[i, :, dy[i]:dy[i] + 7, dx[i]:dx[i] + 9] for i in range(6)])
    assert th.equal(shift(images, dy, dx, pad=2), expected)


@pytest.mark.parametrize("dtype", [th.uint8, th.float32])
def test_random_shifts_keep_shape_dtype_and_give_a_channels_last_batch(dtype: th.dtype) -> None:
    images = (th.rand(8, 20, 84, 84) * 255).to(dtype)
    out = random_shift(images)
    assert out.shape == images.shape and out.dtype == dtype
    assert out.is_contiguous(memory_format=th.channels_last)


def test_offsets_are_drawn_per_sample_and_reproducible_with_a_seeded_generator() -> None:
    image = th.rand(1, 2, 16, 16, generator=th.Generator().manual_seed(1))
    batch = image.expand(32, -1, -1, -1)  # one image, 32 times: different crops are different offsets
    a = random_shift(batch, generator=th.Generator().manual_seed(3))
    b = random_shift(batch, generator=th.Generator().manual_seed(3))
    c = random_shift(batch, generator=th.Generator().manual_seed(4))
    assert th.equal(a, b) and not th.equal(a, c)
    distinct = {a[i].numpy().tobytes() for i in range(32)}
    assert len(distinct) > 10  # of 81 offsets


def test_channels_of_one_sample_shift_together() -> None:
    plane = th.rand(1, 1, 12, 12, generator=th.Generator().manual_seed(2))
    stack = th.cat([plane, plane * 2], dim=1).expand(16, -1, -1, -1)
    out = random_shift(stack, generator=th.Generator().manual_seed(0))
    th.testing.assert_close(out[:, 1], out[:, 0] * 2)


def test_augment_is_a_no_op_for_non_image_spaces() -> None:
    vectors = th.rand(8, 4)
    assert augment(vectors, spaces.Box(-1.0, 1.0, (4,), dtype=np.float32)) is vectors
    space = spaces.Dict({"image": IMAGES, "state": spaces.Box(-1.0, 1.0, (4,), dtype=np.float32)})
    obs = {"image": th.randint(0, 256, (8, 20, 84, 84), dtype=th.uint8), "state": vectors}
    out = augment(obs, space, generator=th.Generator().manual_seed(0))
    assert out["state"] is vectors and out["image"].shape == obs["image"].shape
    assert not th.equal(out["image"], obs["image"])


def image_model(augment_images: bool) -> PVP4Real:
    model = PVP4Real("CnnPolicy", ToyImageEnv(episode_steps=15), batch_size=8, seed=0, device="cpu",
                     augment=augment_images, policy_kwargs=CNN_KWARGS)
    model.learn(20)
    return model


@pytest.mark.slow
def test_the_update_shifts_s_and_s_prime_each_with_their_own_offsets() -> None:
    model = image_model(True)
    sampled = model.replay_buffer.sample(model.batch_size)
    th.manual_seed(5)
    got = model._prepared(sampled)
    th.manual_seed(5)
    space = model.observation_space
    want_obs = prepare(augment(sampled.observations, space), space)
    want_next = prepare(augment(sampled.next_observations, space), space)
    assert th.equal(got.observations, want_obs) and th.equal(got.next_observations, want_next)
    assert not th.equal(got.observations, prepare(sampled.observations, space))
    plain = copy.deepcopy(model)
    plain.augment = False
    assert th.equal(plain._prepared(sampled).observations, prepare(sampled.observations, space))


@pytest.mark.slow
def test_an_augmented_update_is_reproducible_and_differs_from_the_plain_one() -> None:
    model = image_model(True)
    twin, plain = copy.deepcopy(model), copy.deepcopy(model)
    plain.augment = False
    for m in (model, twin, plain):
        np.random.seed(7)
        th.manual_seed(7)
        m.train(1)
    weights = [[p.detach().clone() for p in m.actor.parameters()] for m in (model, twin, plain)]
    assert all(th.equal(a, b) for a, b in zip(weights[0], weights[1], strict=True))
    assert not all(th.equal(a, c) for a, c in zip(weights[0], weights[2], strict=True))


@pytest.mark.slow
def test_the_option_survives_save_and_load(tmp_path: Path) -> None:
    model = PVP4Real.from_spaces(IMAGES, spaces.Box(-1.0, 1.0, (2,), dtype=np.float32), augment=True, batch_size=4,
                                 buffer_size=10, device="cpu", policy_kwargs=CNN_KWARGS)
    model.save(tmp_path / "model.zip")
    assert PVP4Real.load(tmp_path / "model.zip", device="cpu").augment is True


def test_offline_bc_trains_on_shifted_images() -> None:
    rng = np.random.default_rng(0)
    obs = rng.integers(0, 256, (16, 84, 84, 20), dtype=np.uint8)
    actions = rng.uniform(-1, 1, (16, 2)).astype(np.float32)
    space = spaces.Box(0, 255, (84, 84, 20), dtype=np.uint8)
    shifted = offline_bc(obs, actions, space, epochs=1, batch_size=8, seed=0, device="cpu", augment=True)
    plain = offline_bc(obs, actions, space, epochs=1, batch_size=8, seed=0, device="cpu")
    assert shifted.augment and not plain.augment
    pairs = zip(shifted.actor.parameters(), plain.actor.parameters(), strict=True)
    assert not all(th.equal(a, b) for a, b in pairs)


def test_the_learner_service_builds_its_model_with_the_option() -> None:
    from pvp4real.common.config import parse
    from pvp4real.learner.config import LearnerConfig
    from pvp4real.learner.training import make_model

    cfg = parse(LearnerConfig, ["--task", "nav", "--device", "cpu", "--buffer-size", "10", "--augment"])
    assert cfg.augment is True and make_model(cfg).augment
    assert not make_model(LearnerConfig(task="nav", device="cpu", buffer_size=10)).augment


def test_bench_learning_takes_augment_for_images_only() -> None:
    from pvp4real.bench import learning as bench_learning

    args = bench_learning.parse(["--task", "nav", "--augment", "--device", "cpu"])
    assert args.augment and bench_learning.algorithm_kwargs(args)["augment"]
    assert not bench_learning.parse(["--task", "nav", "--device", "cpu"]).augment
    for argv in (["--task", "nav", "--obs", "state", "--augment"], ["--task", "follow", "--augment"]):
        with pytest.raises(SystemExit):
            bench_learning.parse(argv)
