"""Training settings by device (learner.settings) and the learning benchmark's partial results and resume."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pvp4real.bench import learning as bench_learning
from pvp4real.common.config import UserError
from pvp4real.learner.config import LearnerConfig
from pvp4real.learner.settings import CPU_NAV_BATCH, PAPER_BATCH, choose
from pvp4real.learner.training import make_model


def test_nav_on_a_cpu_gets_the_cpu_settings_and_says_why() -> None:
    s = choose("nav", "cpu")
    assert (s.batch_size, s.share_features) == (CPU_NAV_BATCH, False)
    assert "CPU" in s.why and "docs/benchmarks.md" in s.describe()


@pytest.mark.parametrize(("task", "device"), [("nav", "cuda"), ("nav", "cuda:1"), ("follow", "cpu"),
                                              ("follow", "cuda")])
def test_the_paper_settings_elsewhere(task: str, device: str) -> None:
    s = choose(task, device)
    assert (s.batch_size, s.share_features) == (PAPER_BATCH, False)
    assert s.why.startswith("the paper's settings")


def test_what_the_user_asks_is_kept() -> None:
    s = choose("nav", "cpu", batch_size=1024, cnn="separate")
    assert (s.batch_size, s.share_features, s.why) == (1024, False, "as asked")
    assert choose("nav", "cuda", cnn="shared").share_features
    with pytest.raises(ValueError, match="cnn"):
        choose("nav", "cpu", cnn="both")


def test_the_learner_builds_its_model_with_the_chosen_settings() -> None:
    nav = make_model(LearnerConfig(task="nav", device="cpu", buffer_size=10))
    assert nav.batch_size == CPU_NAV_BATCH and not nav.policy.share_features_extractor
    shared = make_model(LearnerConfig(task="nav", device="cpu", buffer_size=10, cnn="shared"))
    assert shared.critic.features_extractor is shared.actor.features_extractor
    follow = make_model(LearnerConfig(task="follow", device="cpu", buffer_size=10, batch_size=32))
    assert follow.batch_size == 32 and not follow.policy.share_features_extractor


def _bench(path: Path, seeds: int, steps: int = 40) -> list[str]:
    return ["--steps", str(steps), "--seeds", str(seeds), "--methods", "pvp4real,bc_offline", "--bc-epochs", "2",
            "--trials", "1", "--eval-every", "0", "--batch-size", "16", "--json", str(path)]


@pytest.mark.slow
def test_learning_benchmark_writes_partial_results_and_resumes(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "learning.json"
    assert bench_learning.cli(_bench(out, seeds=1)) == 0
    first = json.loads(out.read_text())
    assert not first["meta"]["partial"] and [(r["method"], r["seed"]) for r in first["rows"]] == [
        ("pvp4real", 0), ("bc_offline", 0)]
    capsys.readouterr()
    assert bench_learning.cli([*_bench(out, seeds=2), "--resume"]) == 0
    assert "2 runs already in" in capsys.readouterr().out
    second = json.loads(out.read_text())
    assert [(r["method"], r["seed"]) for r in second["rows"]] == [
        ("pvp4real", 0), ("bc_offline", 0), ("pvp4real", 1), ("bc_offline", 1)]
    assert second["rows"][:2] == first["rows"]  # kept, not re-run
    assert len(second["figures"]["summary"]["pvp4real"]["success_std"]) == 5
    with pytest.raises(UserError, match="steps"):
        bench_learning.cli([*_bench(out, seeds=2, steps=41), "--resume"])


def test_baselines_get_their_own_seed_count_and_nav_on_a_cpu_its_bc_epochs() -> None:
    args = bench_learning.parse(["--task", "nav", "--device", "cpu", "--seeds", "3", "--baseline-seeds", "1",
                                 "--methods", "pvp4real,pvp,bc,bc_offline"])
    assert bench_learning.plan(args) == [("pvp4real", 0), ("pvp", 0), ("bc", 0), ("bc_offline", 0),
                                         ("pvp4real", 1), ("bc_offline", 1), ("pvp4real", 2), ("bc_offline", 2)]
    assert args.bc_epochs == bench_learning.CPU_CNN_BC_EPOCHS and args.batch_size == CPU_NAV_BATCH
    follow = bench_learning.parse(["--seeds", "2"])
    assert follow.baseline_seeds == 2 and follow.bc_epochs == bench_learning.PAPER_BC_EPOCHS


def test_continuous_training_makes_one_update_at_least_and_utd_max_at_most() -> None:
    import numpy as np
    from gymnasium import spaces

    from pvp4real.learner import PVP4Real

    box = spaces.Box(-1.0, 1.0, (3,), dtype=np.float32)
    model = PVP4Real.from_spaces(box, spaces.Box(-1.0, 1.0, (2,), dtype=np.float32), batch_size=4, device="cpu")
    for i in range(8):
        model.add_transition(np.full(3, i / 8, np.float32), np.zeros(3, np.float32), np.zeros(2), None, False)
    slow_robot = bench_learning.ContinuousTraining(model, rate_hz=1e-3, utd_max=3)  # a 1000 s period: the cap binds
    slow_robot()
    assert (slow_robot.steps, slow_robot.updates, model._n_updates) == (1, 3, 3)
    fast_robot = bench_learning.ContinuousTraining(model, rate_hz=1e6, utd_max=3)  # a period already over: one update
    fast_robot.last -= 1.0
    fast_robot()
    assert (fast_robot.steps, fast_robot.updates, model._n_updates) == (1, 1, 4)
