"""The sub-task evaluation, `pvp4real eval`, `pvp4real sim-render` and `pvp4real bench sim`."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

import pvp4real.common.sim  # noqa: F401  (registers the envs)
from pvp4real.bench import sim as bench
from pvp4real.common.sim import render
from pvp4real.common.sim.evaluate import EXPERT, SUBTASKS, RandomPolicy, eval_seed, evaluate, format_table
from pvp4real.learner import evaluate as eval_cli


def test_expert_succeeds_and_random_fails_on_follow() -> None:
    expert = evaluate(EXPERT, "follow", "go2", trials=3)
    assert set(expert["subtasks"]) == set(SUBTASKS["follow"])
    for row in expert["subtasks"].values():
        assert row["success_rate"] == 1.0 and row["trials"] == 3 and row["reasons"] == {"success": 3}
    random = evaluate(RandomPolicy(0), "follow", "coco", trials=3, subtasks=["sharp_turn", "left_curve"])
    assert all(r["success_rate"] == 0.0 for r in random["subtasks"].values())
    assert "sharp_turn" in format_table(random)


@pytest.mark.slow
def test_nav_scores_per_obstacle_and_expert_passes_all() -> None:
    expert = evaluate(EXPERT, "nav", trials=1, name="expert")
    assert expert["policy"] == "expert"
    assert all(r["success_rate"] == 1.0 for r in expert["subtasks"].values())
    creep = evaluate(lambda obs: np.array([0.6, 0.0], np.float32), "nav", trials=2, subtasks=["static"])
    row = creep["subtasks"]["static"]
    # each corridor ends at its first box: one failed trial a corridor, two corridors for two trials
    assert row["success_rate"] == 0.0 and row["reasons"] == {"collision": 2} and row["episodes"] == 2


def test_eval_seeds_are_fixed_and_distinct() -> None:
    seeds = {eval_seed(t, s, i) for t, subs in SUBTASKS.items() for s in subs for i in range(20)}
    assert len(seeds) == 20 * sum(len(s) for s in SUBTASKS.values())
    assert eval_seed("nav", "static", 3) == eval_seed("nav", "static", 3)


def test_eval_cli_writes_the_table_json(tmp_path, capsys) -> None:
    out = tmp_path / "eval.json"
    assert eval_cli.cli(["--task", "follow", "--policy", "straight", "--trials", "2", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert (data["task"], data["embodiment"], data["policy"]) == ("follow", "coco", "straight")
    assert set(data["subtasks"]) == set(SUBTASKS["follow"])
    assert data["subtasks"]["sharp_turn"]["reasons"] == {"lost": 2}
    assert "sub-task" in capsys.readouterr().out
    assert eval_cli.cli(["--task", "follow", "--policy", str(tmp_path / "missing.zip")]) == 2


def test_eval_cli_loads_a_saved_sb3_model(tmp_path) -> None:
    env = gym.make("Pvp4Real/Follow-v0")
    model = eval_cli.model_class()("MlpPolicy", env, buffer_size=64, batch_size=8, seed=0)
    path = tmp_path / "policy.zip"
    model.save(path)
    out = tmp_path / "eval.json"
    assert eval_cli.cli(["--task", "follow", "--checkpoint", str(path), "--trials", "1", "--subtasks", "straight",
                         "--json", str(out)]) == 0
    row = json.loads(out.read_text())["subtasks"]["straight"]
    assert row["trials"] == 1 and sum(row["reasons"].values()) == 1


@pytest.mark.slow
@pytest.mark.parametrize("task", ["nav", "follow"])
def test_sim_render_writes_a_png(tmp_path, task: str) -> None:
    out = tmp_path / f"{task}.png"
    assert render.cli(["--task", task, "--out", str(out)]) == 0
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000


@pytest.mark.slow
def test_bench_sim_runs_and_writes_json(tmp_path) -> None:
    out = tmp_path / "bench.json"
    # the takeover table on 20 steps and one seed (the default, 1000 x 3 per policy and task, is the bench's own)
    assert bench.cli(["--frames", "10", "--steps", "20", "--takeover-steps", "20", "--takeover-seeds", "1",
                      "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    env = {row["task"]: row for row in data["rows"] if row["what"] == "env"}
    assert data["benchmark"] == "sim" and data["figures"]["render"]["median_ms"] > 0 and env["nav"]["steps"] == 20
    assert env["follow"]["steps_per_s"] > 0
    takeovers = [row for row in data["rows"] if row["what"] == "takeovers"]
    for task in ("nav", "follow"):
        assert {row["policy"] for row in takeovers if row["task"] == task} == set(bench.REFERENCES)
    assert all(0.0 <= row["takeover_rate"] <= 1.0 for row in takeovers), takeovers
