"""`bench learning`'s per-hazard count of nav's static and dynamic trials (the paper's: one obstacle met)."""

from __future__ import annotations

import pytest

from pvp4real.bench.learning import RunResult, per_hazard, summarize, trial_rates


def row(*episodes: tuple[float, str]) -> dict:
    return {"scores": [s for s, _ in episodes], "outcomes": [o for _, o in episodes]}


def test_a_corridor_whose_first_obstacle_is_hit_is_one_failed_trial_not_three() -> None:
    assert per_hazard(row((0.0, "collision"))) == 0.0
    # 3 passed + 1 passed then a failure at the second (2 trials): 4 of 5 hazards met were passed
    assert per_hazard(row((1.0, "success"), (1 / 3, "collision"))) == pytest.approx(4 / 5)
    # a stall after all three hazards were passed fails none of them
    assert per_hazard(row((1.0, "stuck"))) == 1.0


def test_the_summary_keeps_both_the_per_trial_and_the_corridor_figures() -> None:
    detail = {"straight": {"success_rate": 1.0}, "static": {"success_rate": 1 / 3, **row((1 / 3, "collision"))},
              "dynamic": {"success_rate": 1.0, **row((1.0, "success"))}, "estop": {"success_rate": 0.0}}
    run = RunResult("pvp4real", 0, {k: v["success_rate"] for k, v in detail.items()}, detail)
    assert trial_rates(run) == {"straight": 1.0, "static": 0.5, "dynamic": 1.0, "estop": 0.0}
    summary = summarize([run], "nav")["pvp4real"]
    assert summary["trial_mean"]["static"] == 0.5 and summary["success_mean"]["static"] == pytest.approx(1 / 3)
    assert summary["seed_ids"] == [0]
