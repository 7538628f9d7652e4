"""Atomic checkpoints: a write that dies half-way leaves the previous file whole and no temp file behind."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from pvp4real.actor.weights import initial_spec
from pvp4real.common import policy_net
from pvp4real.common.protocol import Weights, encode
from pvp4real.learner import checkpoint
from pvp4real.learner.policy_file import load_policy


def test_a_failed_write_keeps_the_previous_file(tmp_path: Path) -> None:
    target = tmp_path / "policy.zip"
    checkpoint.write_bytes_atomic(target, b"version 1")

    def dies_half_way(f) -> None:
        f.write(b"version 2, half")
        raise KeyboardInterrupt  # as a kill would, mid-write

    with pytest.raises(KeyboardInterrupt):
        checkpoint.write_atomic(target, dies_half_way)
    assert target.read_bytes() == b"version 1"
    assert [p.name for p in tmp_path.iterdir()] == ["policy.zip"]


def test_saved_policy_weights_load_as_a_policy(tmp_path: Path) -> None:
    spec = initial_spec("follow")
    module = policy_net.build_policy(spec)
    params = {k: v.numpy().copy() for k, v in module.state_dict().items()}
    msg = Weights(policy="default", version=4, spec=spec, spec_hash=policy_net.spec_hash(spec), params=params)
    checkpoint.write_bytes_atomic(tmp_path / checkpoint.POLICY, encode(msg))
    act, loaded_spec = load_policy(tmp_path)  # the run folder, or the file itself
    obs = np.linspace(0, 1, 25, dtype=np.float32)
    with torch.inference_mode():
        expected = module(torch.from_numpy(obs[None]))[0].numpy()
    np.testing.assert_allclose(act(obs), expected, rtol=1e-6)
    assert loaded_spec == spec and (tmp_path / checkpoint.POLICY).stat().st_mode & 0o044
