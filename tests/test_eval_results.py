"""The scored trials of a live evaluation: kept across restarts, refused for other settings or another policy."""

from __future__ import annotations

from pathlib import Path

import pytest

from pvp4real.common import topics
from pvp4real.common.config import UserError
from pvp4real.common.protocol import Status, encode
from pvp4real.common.recording import Recorder
from pvp4real.teleop.eval_config import EvalLiveConfig
from pvp4real.teleop.eval_live import RobotLink
from pvp4real.teleop.eval_results import Results, Trial
from tests.system_helpers import wait_for


def cfg(**fields: object) -> EvalLiveConfig:
    return EvalLiveConfig(**{"robot": "r0", "task": "follow", "trials": 2, "subtasks": ["straight", "sudden_stop"],
                             **fields})


def trial(subtask: str, n: int, outcome: str, reason: str, takeovers: int = 0) -> Trial:
    return Trial(subtask, n, outcome, reason, float(outcome == "success"), takeovers, 12.5, 60, 1000 + n, "abc")


def test_a_restarted_session_goes_on_from_the_first_trial_not_scored(tmp_path: Path) -> None:
    results = Results(cfg(), tmp_path)
    results.check_policy("run/policy.weights", "abc")
    assert results.next_trial() == ("straight", 0)
    results.add(trial("straight", 0, "success", "success"))
    results.add(trial("straight", 1, "failure", "takeover", takeovers=1))
    again = Results(cfg(), tmp_path)
    again.check_policy("run/policy.weights", "abc")
    assert again.resumed == 2 and again.next_trial() == ("sudden_stop", 0)
    row = again.summary()["subtasks"]["straight"]
    assert row["success_rate"] == 0.5 and row["reasons"] == {"success": 1, "takeover": 1} and row["takeovers"] == 1
    table = again.table()
    assert "straight" in table and "1.00" in table and "S 12.5  T 12.5" in table  # the paper's 1.00 beside 0.50
    assert not again.document()["complete"]


def test_resuming_with_other_settings_or_another_policy_is_refused(tmp_path: Path) -> None:
    results = Results(cfg(), tmp_path)
    results.check_policy("run/policy.weights", "abc")
    results.add(trial("straight", 0, "success", "success"))
    with pytest.raises(UserError, match="trials"):
        Results(cfg(trials=5), tmp_path)
    with pytest.raises(UserError, match="the robot runs def"):
        Results(cfg(), tmp_path).check_policy("other/policy.weights", "def")
    (tmp_path / "results.json").write_text("{ not json")
    with pytest.raises(UserError, match="cannot resume"):
        Results(cfg(), tmp_path)


def test_the_session_drops_a_malformed_status_counted_and_records_the_good_one(hub: str, sessions,
                                                                               tmp_path: Path) -> None:
    laptop, robot = sessions(listen=[hub]), sessions(connect=[hub])
    recorder = Recorder(tmp_path / "session.mcap")
    link = RobotLink(laptop, "r1", recorder)
    pub = robot.declare_publisher(topics.status("r1"))
    wait_for(lambda: pub.matching_status.matching, 10, "the session's subscription")
    pub.put(b"\x93not a Status")
    pub.put(encode(Status(robot="r1", t=1.0, seq=1)))
    wait_for(lambda: link.status is not None, 10, "the good Status")
    assert link.bad == 1 and link.status.seq == 1
    link.close()
    recorder.close()
