"""A live evaluation session counts the paper's trials: one verdict per hazard met in nav's static and dynamic
sub-tasks, scored by a person's buttons or by the fake world (in process, over real Zenoh sessions)."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest

from pvp4real.actor.drivers.scenes import Scenes
from pvp4real.common import topics
from pvp4real.common.protocol import Scene, Status, decode, encode
from pvp4real.common.recording import Recorder
from pvp4real.common.sim.evaluate import STRAIGHT_ACTION, eval_seed, evaluate, straight_policy
from pvp4real.teleop.device import DeviceInput
from pvp4real.teleop.eval_config import EvalLiveConfig
from pvp4real.teleop.eval_live import RobotLink, Scorer
from pvp4real.teleop.eval_results import Results
from tests.system_helpers import wait_for

HASH = "abc"


class Session:
    """The scoring side (RobotLink, Results, Scorer) and the robot's Status publisher, on two Zenoh sessions."""

    def __init__(self, laptop, robot, folder: Path, **fields: object) -> None:
        self.cfg = EvalLiveConfig(**{"robot": "r0", "task": "nav", **fields})
        self.recorder = Recorder(folder / "session.mcap")
        self.link = RobotLink(laptop, "r0", self.recorder)
        self.results = Results(self.cfg, folder)
        self.results.check_policy("run/policy.weights", HASH)
        self.lines: list[str] = []
        self.done = threading.Event()
        self.scorer = Scorer(self.cfg, self.results, self.link, self.recorder, self.lines.append, self.done)
        self.scenes: list[Scene] = []
        self._scene_sub = robot.declare_subscriber(topics.sim_scene("r0"),
                                                   lambda s: self.scenes.append(decode(s.payload.to_bytes(), Scene)))
        self.status_pub = robot.declare_publisher(topics.status("r0"))
        self.seq = 0
        wait_for(lambda: self.status_pub.matching_status.matching, 10, "the session's Status subscription")

    def status(self, mode: str) -> None:
        """The robot says it is in `mode`; returns once the session has it."""
        self.seq += 1
        self.status_pub.put(encode(Status(robot="r0", t=float(self.seq), seq=self.seq, mode=mode, frozen=True,
                                          policy_hash=HASH, steps=10 * self.seq, episode=f"e{self.seq}")))
        wait_for(lambda: self.link.status is not None and self.link.status.seq == self.seq, 10, f"Status {mode}")

    def press(self, *buttons: str) -> None:
        for button in buttons:
            self.scorer.press(button)
            self.scorer.step(DeviceInput(), 0.0)

    def start_corridor(self) -> None:
        self.status("stopped")
        self.press("start")
        self.status("agent")
        self.scorer.step(DeviceInput(), 0.0)
        assert self.scorer.phase == "running", self.lines[-3:]

    def close(self) -> None:
        self._scene_sub.undeclare()
        self.status_pub.undeclare()
        self.link.close()
        self.recorder.close()


def test_a_person_scores_one_verdict_per_hazard_and_a_failure_ends_the_corridor(hub, sessions, tmp_path) -> None:
    live = Session(sessions(listen=[hub]), sessions(connect=[hub]), tmp_path, subtasks=["static"], trials=5)
    try:
        live.start_corridor()
        live.press("start")  # nothing scored in this corridor yet: ignored
        assert live.scorer.phase == "running" and "start ignored" in live.lines[-1]
        live.press("success", "success", "failure")  # two boxes passed, the third hit: the corridor ends
        assert live.scorer.phase == "setup"
        live.start_corridor()
        live.press("success", "start")  # one box passed, then the person ends the corridor
        assert live.scorer.phase == "setup" and "corridor 2 ended: 1 trials scored" in live.lines[-1]
        live.start_corridor()
        live.press("success")  # the fifth trial: the sub-task is done, whatever the corridor still holds
        wait_for(lambda: len(live.scenes) == 3, 10, "the three Scenes")
        assert live.done.is_set()
    finally:
        live.close()
    assert [s.episode_seed for s in live.scenes] == [eval_seed("nav", "static", c) for c in range(3)]
    scored = [(t.trial, t.corridor, t.hazard, t.outcome) for t in live.results.trials]
    assert scored == [(0, 0, 0, "success"), (1, 0, 1, "success"), (2, 0, 2, "failure"), (3, 1, 0, "success"),
                      (4, 2, 0, "success")]
    again = Results(live.cfg, tmp_path)  # results.json as written
    row = again.summary()["subtasks"]["static"]
    assert (row["trials"], row["episodes"], row["trial_unit"]) == (5, 3, "hazard")
    assert row["success_rate"] == pytest.approx(4 / 5) and row["whole_rate"] == pytest.approx(2 / 3)
    assert row["reasons"] == {"failure": 1, "success": 4} and again.next_trial() is None
    table = again.table()
    assert "S " in table and "  |  " in table and "corridor" in table.splitlines()[1]
    assert "passes an obstacle without collision" in " ".join(table.split())


def test_an_older_results_file_of_whole_corridor_trials_is_refused_for_static(tmp_path) -> None:
    import json

    from pvp4real.common.config import UserError

    old = {"settings": {"task": "nav", "embodiment": "coco", "robot": "r0", "score": "person", "trials": 20,
                        "subtasks": ["static"]}, "policy": {"source": "p", "hash": HASH},
           "trials": [{"subtask": "static", "trial": 0, "outcome": "failure", "reason": "failure", "score": 0.33,
                       "takeovers": 0, "duration_s": 9.0, "steps": 40, "seed": 1, "policy_hash": HASH, "at": 0.0}]}
    (tmp_path / "results.json").write_text(json.dumps(old))
    with pytest.raises(UserError, match="scored a whole corridor as one trial"):
        Results(EvalLiveConfig(robot="r0", task="nav", subtasks=["static"]), tmp_path)
    old["settings"] |= {"task": "follow", "subtasks": ["straight"]}
    old["trials"][0] |= {"subtask": "straight", "score": 0.0}
    (tmp_path / "results.json").write_text(json.dumps(old))
    follow = Results(EvalLiveConfig(robot="r0", task="follow", subtasks=["straight"]), tmp_path)
    assert follow.resumed == 1 and follow.next_corridor("straight") == 1  # one trial a corridor: the same meaning


@pytest.mark.slow
def test_the_world_scores_one_verdict_per_hazard_as_eval_does(hub, sessions, tmp_path) -> None:
    laptop, robot = sessions(listen=[hub]), sessions(connect=[hub])
    live = Session(laptop, robot, tmp_path, subtasks=["dynamic"], trials=5, score="world")
    scenes = Scenes(robot, "r0", "nav", "coco")
    try:
        live.status("agent")
        for _ in range(10):  # corridors until the session has its five trials
            live.scorer.step(DeviceInput(), 0.0)
            if live.done.is_set():
                break
            wait_for(scenes.poll, 10, "the session's Scene")
            world = scenes.start()
            world.camera = False  # frames draw on their own generator: the episode is the same without them
            while not world.done:
                world.step(np.array(STRAIGHT_ACTION))
            scenes.finish(world, f"e{len(live.scenes)}")
            request = live.scorer.running.request
            wait_for(lambda r=request: r in live.link.ends, 10, f"the SceneEnd of {request}")
            live.scorer.step(DeviceInput(), 0.0)
    finally:
        scenes.close()
        live.close()
    assert live.done.is_set()
    row = live.results.summary()["subtasks"]["dynamic"]
    expected = evaluate(straight_policy, "nav", trials=5, subtasks=["dynamic"], obs="state")["subtasks"]["dynamic"]
    for key in ("success_rate", "trials", "reasons", "episodes", "episodes_succeeded", "whole_rate", "mean_steps"):
        assert row[key] == expected[key], (key, row, expected)
    assert row["episodes"] < row["trials"]  # some corridors held more than one trial
