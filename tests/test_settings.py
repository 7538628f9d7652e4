"""Training settings by device (learner.settings: N, CNN, utd) and the learning benchmark's options, report,
partial results and resume."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pvp4real.bench import learning as bench_learning
from pvp4real.common.config import ConfigError, UserError, parse
from pvp4real.learner.config import LearnerConfig
from pvp4real.learner.settings import (
    CONTROL_PERIOD_MS,
    CPU_NAV_BATCH,
    MAX_UTD,
    PAPER_BATCH,
    UPDATE_MS,
    UTD_SHARE,
    choose,
    choose_utd,
)
from pvp4real.learner.training import make_model, per_transition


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


@pytest.mark.parametrize(("network", "device"), [("mlp", "cpu"), ("cnn", "cpu")])
def test_utd_is_as_many_measured_updates_as_fit_the_period_share_and_the_log_says_so(network: str,
                                                                                      device: str) -> None:
    utd, why = choose_utd(network, device)
    ms = UPDATE_MS[(network, device)]
    budget = CONTROL_PERIOD_MS * UTD_SHARE
    assert 1 <= utd <= MAX_UTD
    assert utd * ms <= budget < (utd + 1) * ms or (utd == 1 and ms > budget)
    assert f"{ms:.0f} ms" in why and f"{CONTROL_PERIOD_MS:.0f} ms period on {device} ({network})" in why
    assert why.startswith(f"{utd} updates of") or (utd == 1 and why.startswith("one update of"))


def test_utd_by_network_for_each_task_and_the_paper_s_one_where_nothing_was_measured() -> None:
    assert choose("follow", "cpu").utd == choose_utd("mlp", "cpu")[0]
    assert choose("nav", "cpu", images=False).utd == choose_utd("mlp", "cpu")[0]  # nav's state: an MLP too
    assert choose("nav", "cpu").utd == choose_utd("cnn", "cpu")[0]
    gpu = choose("nav", "cuda:1")
    assert gpu.utd == 1 and "no update time measured for the cnn on cuda" in gpu.utd_why
    assert f"utd {gpu.utd:g}: " in gpu.describe()
    asked = choose("follow", "cpu", utd=3)
    assert (asked.utd, asked.utd_why) == (3, "as asked")


def test_utd_is_capped_at_the_free_running_bound(monkeypatch: pytest.MonkeyPatch) -> None:
    from pvp4real.learner import settings

    monkeypatch.setitem(settings.UPDATE_MS, ("mlp", "cuda"), 1.0)  # 150 updates would fit
    utd, why = choose_utd("mlp", "cuda")
    assert utd == MAX_UTD == LearnerConfig().utd_max and f"at most {MAX_UTD}" in why


def test_the_paced_learner_counts_utd_and_the_free_running_one_utd_max() -> None:
    assert per_transition(LearnerConfig(paced=True, utd=3, utd_max=5)) == 3
    assert per_transition(LearnerConfig(paced=True, device="cpu")) == choose("follow", "cpu").utd
    assert per_transition(LearnerConfig(utd_max=5)) == 5
    with pytest.raises(ConfigError, match="utd: the paced learner's updates per transition"):
        parse(LearnerConfig, ["--utd", "2"])
    with pytest.raises(ConfigError, match="utd"):
        parse(LearnerConfig, ["--utd", "-1", "--paced"])
    assert parse(LearnerConfig, ["--utd", "2", "--paced"]).utd == 2


def test_bench_learning_utd_is_the_learner_s_concept() -> None:
    auto = bench_learning.parse(["--device", "cpu"])
    assert auto.utd == f"{choose('follow', 'cpu').utd:g}"
    assert bench_learning.algorithm_kwargs(auto)["gradient_steps"] == choose("follow", "cpu").utd
    state = bench_learning.parse(["--task", "nav", "--obs", "state", "--device", "cpu"])
    assert state.utd == f"{choose('nav', 'cpu', images=False).utd:g}"
    assert bench_learning.parse(["--utd", "3"]).utd == "3"
    assert bench_learning.parse(["--utd", "continuous"]).utd == "continuous"
    for bad in ("0", "1.5", "many"):
        with pytest.raises(SystemExit):
            bench_learning.parse(["--utd", bad])


def _run(method: str, seed: int, static: float) -> bench_learning.RunResult:
    final = {"straight": 1.0, "static": static, "dynamic": 0.5, "estop": 1.0}
    detail = {s: {"success_rate": v, "whole_rate": v / 2} for s, v in final.items()}
    return bench_learning.RunResult(method, seed, final, detail, takeovers=[seed % 2] * 10)


def test_bench_learning_prints_each_seed_beside_the_mean_and_writes_it(capsys: pytest.CaptureFixture) -> None:
    args = bench_learning.parse(["--task", "nav", "--obs", "state", "--seeds", "3", "--device", "cpu"])
    results = [_run("pvp4real", s, v) for s, v in enumerate((0.6, 0.2, 0.1))] + [_run("bc_offline", 0, 0.4)]
    summary = bench_learning.summarize(results, "nav")
    assert [r["seed"] for r in summary["pvp4real"]["per_seed"]] == [0, 1, 2]
    assert [r["success"]["static"] for r in summary["pvp4real"]["per_seed"]] == [0.6, 0.2, 0.1]
    bench_learning.print_report(summary, args)
    lines = capsys.readouterr().out.splitlines()
    mean = next(i for i, line in enumerate(lines) if line.startswith("PVP4Real "))
    assert "0.30±0.22" in lines[mean]
    assert [[*line.split()[:2], line.split()[3]] for line in lines[mean + 1:mean + 4]] == [
        ["seed", "0", "0.60"], ["seed", "1", "0.20"], ["seed", "2", "0.10"]]
    bc = next(i for i, line in enumerate(lines) if line.startswith("BC offline"))
    assert "seed" not in lines[bc + 1]  # one seed: its mean row is the seed
    assert [r["whole"]["static"] for r in summary["pvp4real"]["per_seed"]] == [0.3, 0.1, 0.05]
    whole = next(i for i, line in enumerate(lines) if line.startswith("PVP4Real ") and i > mean)
    assert [line.split()[3] for line in lines[whole + 1:whole + 4]] == ["0.30", "0.10", "0.05"]
    seeds = [line for line in lines if line.strip().startswith("seed")]
    assert len(seeds) == 9  # three under each mean: per trial, whole corridors, takeovers
