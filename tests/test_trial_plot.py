"""Nav trials from above (common.sim.trial_plot): replayed from the evaluation's seeds, drawn to a PNG."""

from __future__ import annotations

import numpy as np
import pytest

from pvp4real.common.sim.evaluate import EXPERT, evaluate, straight_policy
from pvp4real.common.sim.trial_plot import draw, pick, replay


@pytest.mark.slow
def test_a_replayed_trial_is_the_one_the_evaluation_scored(tmp_path) -> None:
    row = evaluate(straight_policy, "nav", trials=2, subtasks=["static"], obs="state")["subtasks"]["static"]
    trials = [replay(straight_policy, "static", t) for t in range(2)]
    assert [t.outcome for t in trials] == row["outcomes"]
    assert [float(np.mean(t.passed)) for t in trials] == row["scores"]
    for t in trials:
        assert len(t.actions) == len(t.expert_actions) == len(t.xy) - 1
        assert (t.actions[:, 1] == 0.0).all()  # straight ahead, whatever the expert would do
        assert t.expert_xy[-1, 0] > t.xy[-1, 0]  # the expert drives past where driving straight stops
    png = draw(pick(trials), tmp_path / "trials.png", "straight policy")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_the_expert_replays_its_own_path() -> None:
    t = replay(EXPERT, "static", 0)
    assert t.outcome == "success" and all(t.passed)
    np.testing.assert_allclose(t.xy, t.expert_xy)
    np.testing.assert_allclose(t.actions, t.expert_actions)
