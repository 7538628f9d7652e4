"""Key expressions: one place, concrete keys per robot and policy, wildcards for subscribers."""

from __future__ import annotations

import pytest

from pvp4real.common import topics


def test_keys_follow_the_design() -> None:
    assert topics.step("r0") == "pvp4real/robot/r0/step"
    assert topics.takeover("r0") == "pvp4real/robot/r0/takeover"
    assert topics.status("r0") == "pvp4real/robot/r0/status"
    assert topics.sim_state("r0") == "pvp4real/robot/r0/sim/state"
    assert topics.weights("default") == "pvp4real/policy/default/weights"
    assert topics.robot_alive("r0", "teleop") == "pvp4real/robot/r0/alive/teleop"
    assert topics.learner_alive("default") == "pvp4real/policy/default/alive/learner"
    assert topics.step("*") == "pvp4real/robot/*/step"


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "x y", "$z"])
def test_ids_cannot_escape_their_subtree(bad: str) -> None:
    with pytest.raises(ValueError, match="robot id"):
        topics.step(bad)


def test_robot_of_reads_the_id_back() -> None:
    assert topics.robot_of(topics.step("coco1")) == "coco1"
    assert topics.robot_of(topics.weights("default")) is None
