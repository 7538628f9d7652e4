"""The plain-torch policy of the robot (common/policy_net.py) and the learner's export into it."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable

import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from pvp4real.common import policy_net as pn
from pvp4real.learner import PVP4Real

ACT = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)


def trained_model(space: spaces.Box, seed: int = 0) -> PVP4Real:
    """A model whose weights moved away from their init (so a wrong mapping cannot pass by chance)."""
    model = PVP4Real.from_spaces(space, ACT, batch_size=4, seed=seed, device="cpu")
    rng = np.random.default_rng(seed)
    for i in range(6):
        obs = rng.integers(0, 256, space.shape).astype(space.dtype)
        nxt = rng.integers(0, 256, space.shape).astype(space.dtype)
        model.add_transition(obs, nxt, rng.uniform(-1, 1, 2), rng.uniform(-1, 1, 2), i % 2 == 0)
    model.train(2)
    return model


def test_exported_box_policy_gives_the_sb3_actor_outputs() -> None:
    model = trained_model(spaces.Box(0.0, 1.0, (25,), dtype=np.float32))
    spec, params = model.export_policy()
    assert spec["kind"] == "mlp" and spec["obs_shape"] == [25] and spec["hidden"] == [256, 256]
    net = pn.build_policy(spec)
    pn.load_params(net, params)
    obs = th.rand(16, 25)
    with th.no_grad():
        np.testing.assert_allclose(net(obs).numpy(), model.actor(obs).numpy(), atol=1e-6)
    np.testing.assert_allclose(net(obs[:1]).detach().numpy()[0], model.predict(obs[0].numpy(), deterministic=True)[0],
                               atol=1e-6)


def test_exported_rgbd_policy_takes_channel_last_uint8_like_the_actor() -> None:
    model = trained_model(spaces.Box(0, 255, (84, 84, 20), dtype=np.uint8))
    spec, params = model.export_policy()
    assert spec["kind"] == "cnn" and spec["obs_shape"] == [84, 84, 20]
    assert spec["cnn"]["channels"] == [16, 32, 64, 128] and spec["cnn"]["features_dim"] == 256
    assert all(v.dtype == np.float32 for v in params.values())
    net = pn.build_policy(spec)
    pn.load_params(net, params)
    obs = th.randint(0, 256, (3, 84, 84, 20), dtype=th.uint8)
    with th.no_grad():
        sb3 = model.actor(obs.permute(0, 3, 1, 2))  # SB3's model sees images channel-first
        np.testing.assert_allclose(net(obs).numpy(), sb3.numpy(), atol=1e-6)


def test_export_is_a_copy_not_a_view_of_the_learner_weights() -> None:
    model = trained_model(spaces.Box(0.0, 1.0, (25,), dtype=np.float32))
    _, params = model.export_policy()
    before = {k: v.copy() for k, v in params.items()}
    model.train(2)
    assert all(np.array_equal(before[k], params[k]) for k in params)


def box_net_and_params() -> tuple[th.nn.Module, dict[str, np.ndarray]]:
    net = pn.build_policy(pn.mlp_spec(25))
    return net, {k: v.numpy().copy() for k, v in net.state_dict().items()}


@pytest.mark.parametrize(("mutate", "message"), [
    (lambda p: p.pop("mu.0.weight"), "missing array 'mu.0.weight'"),
    (lambda p: p.update(extra=np.zeros(1, np.float32)), "unexpected array 'extra'"),
    (lambda p: p.update({"mu.2.bias": np.zeros(3, np.float32)}), "'mu.2.bias' has shape"),
    (lambda p: p.update({"mu.0.bias": p["mu.0.bias"].astype(np.float64)}), "'mu.0.bias' must be a float32"),
    (lambda p: p["mu.4.weight"].__setitem__((0, 0), np.nan), "'mu.4.weight' holds NaN"),
])
def test_load_params_rejects_bad_arrays_by_name(mutate: Callable[[dict], object], message: str) -> None:
    net, params = box_net_and_params()
    before = {k: v.clone() for k, v in net.state_dict().items()}
    mutate(params)
    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        pn.load_params(net, params)
    assert all(th.equal(before[k], v) for k, v in net.state_dict().items())  # nothing half-loaded


def test_spec_hash_is_stable_and_tells_architectures_apart() -> None:
    spec = pn.cnn_spec()
    reordered = dict(reversed(list(spec.items())))
    assert pn.spec_hash(spec) == pn.spec_hash(reordered)
    assert pn.spec_hash(spec) != pn.spec_hash(pn.cnn_spec(hidden=(128, 128)))
    assert pn.spec_hash(pn.mlp_spec(25)) != pn.spec_hash(pn.mlp_spec(20))


@pytest.mark.parametrize("bad", [
    {"version": 99},
    {"kind": "transformer"},
    {"hidden": [256, -1]},
    {"obs_shape": [84, 84]},
    {"cnn": {"channels": [16], "kernels": [8], "strides": [4]}},
])
def test_validate_spec_rejects_malformed_specs(bad: dict) -> None:
    with pytest.raises(ValueError, match="policy spec"):
        pn.build_policy({**pn.cnn_spec(), **bad})


@pytest.mark.slow
def test_policy_net_does_not_load_stable_baselines3_and_learner_package_is_cheap() -> None:
    code = ("import sys, pvp4real.common.policy_net, pvp4real.learner; "
            "assert 'stable_baselines3' not in sys.modules, 'policy_net pulled in SB3'")
    subprocess.run([sys.executable, "-c", code], check=True)
    cheap = "import sys, pvp4real.learner; assert 'torch' not in sys.modules, 'learner package pulled in torch'"
    subprocess.run([sys.executable, "-c", cheap], check=True)


@pytest.mark.parametrize("spec", [
    pn.mlp_spec(25), pn.mlp_spec(25, hidden=()), pn.mlp_spec(7, act_dim=3, hidden=(5, 9, 2)), pn.cnn_spec(),
    pn.cnn_spec((64, 48, 4), hidden=(32,), channels=(8, 16), kernels=(5, 3), strides=(2, 2), features_dim=64),
])
def test_param_count_from_the_spec_equals_the_built_network(spec: dict) -> None:
    net = pn.build_policy(spec)
    assert pn.param_count(spec) == sum(p.numel() for p in net.parameters())
    assert pn.tensor_count(spec) == len(net.state_dict())


@pytest.mark.parametrize(("bad", "reason"), [
    ({"hidden": [20_000, 20_000]}, "hidden must be"),
    ({"hidden": [4096] * 4}, "parameters exceed"),
    ({"hidden": [64] * 9}, "hidden must be at most 8"),
    ({"obs_shape": [10**6]}, "obs_shape must be"),
    ({"obs_shape": [1024, 1024, 3]}, "obs_shape must be"),
    ({"act_dim": 10**9}, "act_dim must be"),
    ({"hidden": [2**63]}, "hidden must be"),
    ({"hidden": [True]}, "hidden must be"),
])
def test_check_spec_bounds_the_network_before_anything_is_built(bad: dict, reason: str) -> None:
    spec = {**pn.mlp_spec(1000), **bad}
    with pytest.raises(ValueError, match=reason):
        pn.check_spec(spec)
    with pytest.raises(ValueError, match=reason):
        pn.build_policy(spec)


@pytest.mark.parametrize(("cnn", "reason"), [
    ({"channels": [256] * 4, "kernels": [1] * 4, "strides": [1] * 4, "features_dim": 1}, "multiply-adds"),
    ({"channels": [16], "kernels": [100], "strides": [4]}, "kernels must be"),
    ({"channels": [16], "kernels": [8], "strides": [4], "features_dim": 10**7}, "features_dim"),
    ({"channels": [16, 32], "kernels": [8], "strides": [4, 2]}, "of one length"),
])
def test_check_spec_bounds_the_cnn(cnn: dict, reason: str) -> None:
    spec = pn.cnn_spec()
    spec["cnn"] = {**spec["cnn"], **cnn}
    with pytest.raises(ValueError, match=reason):
        pn.build_policy(spec)


@pytest.mark.slow
def test_a_hostile_spec_allocates_nothing() -> None:
    """hidden [20000, 20000] on 1000 inputs was a 1.6 GB network built before any check: now refused first."""
    code = ("import resource, torch\nfrom pvp4real.common import policy_net as pn\n"
            "before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
            "for hidden in ([4096, 4096, 4096], [20000, 20000], [2**40]):\n"
            "    try:\n        pn.build_policy(pn.mlp_spec(1000, hidden=hidden))\n"
            "    except ValueError:\n        pass\n    else:\n        raise SystemExit('built')\n"
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before)")
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True, timeout=120)
    assert int(out.stdout.split()[-1]) < 20_000, out.stdout  # KiB: nothing near the 1.6 GB it would have taken

