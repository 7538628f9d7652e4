"""A damaged checkpoint set is never loaded: garbled bytes at a random offset of any of its files, or a file
cut short or missing, make `--resume` quarantine that set (moved aside, not deleted) and fall back to the
previous one, with `current` pointed at it; readers (eval, the policy file) skip it too."""

from __future__ import annotations

import random
from pathlib import Path

import pytest

from pvp4real.common.policy_net import spec_hash
from pvp4real.common.protocol import Weights
from pvp4real.learner import checkpoint
from pvp4real.learner.config import LearnerConfig
from pvp4real.learner.training import make_model


@pytest.fixture(scope="module")
def model():
    return make_model(LearnerConfig(task="follow", batch_size=4, buffer_size=100, device="cpu"))


def save(run_dir: Path, model, n: int) -> Path:
    spec, params = model.export_policy()
    w = Weights(robot="learner", policy="default", version=n, spec=spec, spec_hash=spec_hash(spec), params=params)
    return checkpoint.save(run_dir, model, w, {"updates": 100 * n, "transitions": 10 * n, "epoch": n, "version": n})


def garble(path: Path, rng: random.Random) -> None:
    data = bytearray(path.read_bytes())
    at = rng.randrange(len(data) - 4)
    for i in range(at, at + rng.randrange(1, 4)):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("name", [checkpoint.MODEL, checkpoint.POLICY, checkpoint.META])
@pytest.mark.parametrize("seed", range(3))
def test_a_garbled_file_sends_resume_back_to_the_previous_set(tmp_path: Path, model, name: str, seed: int) -> None:
    save(tmp_path, model, 1)
    second = save(tmp_path, model, 2)
    garble(second / name, random.Random(seed))
    assert checkpoint.current_set(tmp_path).name == "000001"  # readers skip it, and move nothing
    assert second.is_dir()
    moved: list[str] = []
    meta = checkpoint.load_meta(tmp_path, moved)
    assert moved == ["000002"] and meta["updates"] == 100 and Path(meta["dir"]).name == "000001"
    assert not second.exists() and len(list((tmp_path / "quarantine").iterdir())) == 1  # moved, not deleted
    assert (tmp_path / checkpoint.CURRENT).resolve().name == "000001"
    assert checkpoint.load_policy_weights(tmp_path).version == 1
    third = save(tmp_path, model, 3)  # saving goes on, numbered after every set it knows
    assert checkpoint.load_meta(tmp_path)["updates"] == 300 and third.name == "000002"


def test_a_cut_or_missing_file_counts_as_damage_and_no_intact_set_loads_none(tmp_path: Path, model) -> None:
    first, second = save(tmp_path, model, 1), save(tmp_path, model, 2)
    data = (second / checkpoint.MODEL).read_bytes()
    (second / checkpoint.MODEL).write_bytes(data[: len(data) // 2])
    (first / checkpoint.POLICY).unlink()
    assert checkpoint.load_meta(tmp_path, []) is None
    assert len(list((tmp_path / "quarantine").iterdir())) == 2
