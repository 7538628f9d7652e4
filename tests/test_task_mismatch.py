"""A learner and an actor of different tasks (or architectures) say so in those words, on
both sides. The message builders, the actor's holder (counted, logged once per learner start, held in the
warning), and a real `pvp4real learner --task nav` with a real `pvp4real actor --task follow`."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from pvp4real.actor.weights import PolicyHolder, initial_spec, spec_mismatch
from pvp4real.common import policy_net
from pvp4real.common.protocol import Status, Step, Weights, decode
from pvp4real.common.recording import read_records
from pvp4real.learner.ingest import task_mismatch
from tests.conftest import endpoint, free_port
from tests.messages import examples
from tests.system_helpers import interrupt, read_json, start, wait_for

NAV_FOR_FOLLOW = ("task mismatch: the learner's policy 'default' takes nav observations (84x84x20 RGB-D), this "
                  "actor runs task follow (25 box floats): start both with the same --task")
FOLLOW_FOR_NAV = ("task mismatch: robot r0 sends follow Steps (a box), this learner trains nav (RGB-D): start "
                  "both with the same --task")


def weights(version: int, spec: dict, policy: str = "default") -> Weights:
    params = {k: v.numpy().copy() for k, v in policy_net.build_policy(spec).state_dict().items()}
    return Weights(t=time.monotonic(), policy=policy, version=version, spec=spec,
                   spec_hash=policy_net.spec_hash(spec), params=params)


def test_the_actor_names_a_task_mismatch_from_the_spec_observation_shape() -> None:
    assert spec_mismatch(initial_spec("nav"), "follow", "default") == NAV_FOR_FOLLOW
    assert spec_mismatch(initial_spec("follow"), "nav", "p1") == (
        "task mismatch: the learner's policy 'p1' takes follow observations (25 box floats), this actor runs "
        "task nav (84x84x20 RGB-D): start both with the same --task")
    assert spec_mismatch(initial_spec("follow"), "follow", "default") is None
    assert spec_mismatch(initial_spec("nav"), "nav", "default") is None


def test_other_spec_differences_are_an_architecture_mismatch_naming_the_first() -> None:
    assert spec_mismatch(policy_net.mlp_spec(30), "follow", "default") == (
        "architecture mismatch: the learner's policy 'default' takes observations of shape 30, this actor's task "
        "follow gives 25 box floats")
    assert spec_mismatch(policy_net.mlp_spec(25, act_dim=3), "follow", "default") == (
        "architecture mismatch: the learner's policy 'default' outputs 3 actions, this actor drives 2 "
        "(throttle, steer)")
    in_use = initial_spec("follow")
    assert spec_mismatch(policy_net.mlp_spec(25, hidden=(64, 64)), "follow", "default", in_use) == (
        "architecture mismatch: the learner's policy 'default' differs from the one in use in hidden [64, 64] "
        "(in use: [256, 256]): restart the actor to take a new architecture")
    assert spec_mismatch(initial_spec("follow"), "follow", "default", in_use) is None


def test_a_mismatch_is_counted_logged_once_per_learner_held_until_weights_fit() -> None:
    holder = PolicyHolder("follow")
    epoch = 1_700_000_000 << 24
    first = weights(epoch + 1, initial_spec("nav"))
    assert not holder.offer(first)
    assert holder.stats.last_reason == f"weights v1 e{(epoch >> 24) % 10_000:04d} refused: {NAV_FOR_FOLLOW}"
    holder.stats.last_reason = ""  # what the weights thread does once it logged it
    for version in (epoch + 2, epoch + 3):  # the same learner publishing on: counted, not logged again
        assert not holder.offer(weights(version, initial_spec("nav")))
        assert holder.stats.last_reason == ""
    assert holder.weights_refused == 3 and holder.stats.mismatches == 3 and holder.version == -1
    assert holder.warning(now=time.monotonic() + 3600.0) == NAV_FOR_FOLLOW  # held: the mismatch lasts
    restarted = (epoch + (5 << 24)) + 1  # a learner started again (a new epoch): said again
    assert not holder.offer(weights(restarted, initial_spec("nav")))
    assert NAV_FOR_FOLLOW in holder.stats.last_reason
    assert holder.offer(weights(restarted + 1, initial_spec("follow")))
    assert holder.warning(now=time.monotonic() + 61.0) == ""  # weights that fit end the warning
    assert not holder.offer(weights(restarted + 2, policy_net.mlp_spec(25, hidden=(64, 64))))
    assert holder.warning().startswith("architecture mismatch: the learner's policy 'default' differs from the "
                                       "one in use in hidden [64, 64]")


def test_the_learner_names_a_step_of_the_other_task() -> None:
    nav, box = examples()["Step"], examples()["StepBox"]
    assert task_mismatch("nav", box) == FOLLOW_FOR_NAV
    assert task_mismatch("follow", nav) == (
        "task mismatch: robot r0 sends nav Steps (RGB-D), this learner trains follow (a box): start both with "
        "the same --task")
    assert task_mismatch("nav", nav) is None and task_mismatch("follow", box) is None
    frameless = Step(robot="r0", t=1.0, a_n=np.zeros(2, np.float32))
    assert task_mismatch("nav", frameless) is None and task_mismatch("follow", frameless) is None  # malformed


@pytest.mark.slow
def test_a_nav_learner_and_a_follow_actor_say_task_mismatch_on_both_sides(tmp_path: Path) -> None:
    """Real processes on loopback: the actor waits for the learner, drives 60 ticks (unattended) and exits."""
    hub, run_dir, record = endpoint(free_port()), tmp_path / "run", tmp_path / "actor.mcap"
    logs = {name: tmp_path / f"{name}.log" for name in ("learner", "actor")}
    learner = start(["learner", "--task", "nav", "--listen", hub, "--run-dir", str(run_dir), "--device", "cpu"],
                    logs["learner"])
    try:  # the learner's first line comes once it serves: the actor's Steps then find its subscriber
        wait_for(lambda: "learner: task nav" in logs["learner"].read_text(), 120.0, "the learner to start")
        actor = start(["actor", "--task", "follow", "--driver", "fake", "--unattended", "--robot", "r0",
                       "--connect", hub, "--spool-dir", str(tmp_path / "spool"), "--max-steps", "60",
                       "--speedup", "4", "--record", str(record)], logs["actor"])
        assert actor.wait(180.0) == 0, logs["actor"].read_text()[-3000:]
        wait_for(lambda: read_json(run_dir / "stats.json").get("task_mismatch", {}).get("r0"), 60.0,
                 "the learner to count the actor's Steps as a task mismatch")
    finally:
        code = interrupt(learner, 120.0)
    texts = {name: log.read_text() for name, log in logs.items()}
    assert code == 0, texts["learner"][-3000:]
    assert texts["learner"].count(FOLLOW_FOR_NAV) == 1, texts["learner"][-3000:]  # once, then counted quietly
    stats = read_json(run_dir / "stats.json")
    assert stats["task_mismatch"]["r0"] >= 1 and stats["recorded"] == 0 and stats["steps"] == 0
    assert "malformed" not in texts["learner"]
    assert NAV_FOR_FOLLOW in texts["actor"], texts["actor"][-3000:]
    warnings = [decode(r.data, Status).warning for r in read_records([record], schema="Status")]
    assert any(NAV_FOR_FOLLOW in w for w in warnings), warnings[-3:]
    for text in texts.values():
        assert "Traceback" not in text
