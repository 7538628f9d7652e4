"""Trials as the paper counts them: in nav's static and dynamic sub-tasks one trial per hazard met, on the real
corridor simulator; the whole-corridor score beside it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pvp4real.common.sim import evaluate as ev
from pvp4real.common.sim import make_sim
from pvp4real.common.sim.camera import Look
from pvp4real.common.sim.nav import hazard_verdicts
from pvp4real.common.sim.nav_world import MID_Y, NavWorld

QUIET = {"v_noise": 0.0, "w_noise": 0.0, "wobble_w": 0.0}


def three_box_corridor(first_in_lane: bool) -> NavWorld:
    """Boxes in the three hazard zones (x = 5, 10, 15 m); the first across the centre line, or by the wall,
    where a robot driving straight down the middle passes it."""
    first = (4.8, MID_Y - 0.3, 5.2, MID_Y + 0.3) if first_in_lane else (4.8, 0.0, 5.2, 0.4)
    boxes = np.array([first, (9.8, MID_Y - 0.3, 10.2, MID_Y + 0.3), (14.8, MID_Y - 0.3, 15.2, MID_Y + 0.3)])
    return NavWorld(boxes=boxes, box_height=np.full(3, 1.0), box_colour=np.full((3, 3), 0.5),
                    bins=np.zeros((0, 4)), bin_colour=np.zeros((0, 3)), walkers=[], recesses=[],
                    hazards=[(0, "box"), (1, "box"), (2, "box")], start=(0.5, MID_Y, 0.0),
                    look=Look.random(np.random.default_rng(0)))


def drive_straight(world: NavWorld):
    sim = make_sim("nav", seed=0, scenario="static", **QUIET)
    sim.camera = False
    sim.load_world(world)
    while not sim.done:
        sim.step(np.array([0.6, 0.0]))
    return sim


def test_a_corridor_whose_first_obstacle_is_hit_is_one_failed_trial_not_three() -> None:
    sim = drive_straight(three_box_corridor(first_in_lane=True))
    assert sim.outcome == "collision" and sim.robot.x < 5.0
    assert sim.hazard_verdicts() == ["collision"]  # the two boxes never reached are no trials
    passed_one = drive_straight(three_box_corridor(first_in_lane=False))
    assert passed_one.outcome == "collision" and 9.0 < passed_one.robot.x < 10.0
    assert passed_one.hazard_verdicts() == ["success", "collision"]


def test_the_verdicts_of_a_corridor() -> None:
    assert hazard_verdicts(3, 0, "collision") == ["collision"]
    assert hazard_verdicts(3, 2, "stuck") == ["success", "success", "stuck"]
    assert hazard_verdicts(3, 3, "success") == ["success"] * 3
    assert hazard_verdicts(3, 3, "collision") == ["success"] * 3  # hit something past the last hazard
    assert hazard_verdicts(3, 1, None) == ["success"]  # the hazard ahead of an episode still running
    assert ev.per_hazard("nav", "static") and ev.per_hazard("nav", "dynamic")
    assert not ev.per_hazard("nav", "estop") and not ev.per_hazard("follow", "straight")


@pytest.mark.slow
def test_a_sub_task_runs_corridors_until_its_trials_are_scored() -> None:
    blind = ev.evaluate(ev.straight_policy, "nav", trials=20, subtasks=["static", "dynamic", "estop"], obs="state")
    static = blind["subtasks"]["static"]
    # every corridor ends at its first box: 20 corridors for 20 trials, each one failed trial
    assert (static["trials"], static["episodes"], static["reasons"]) == (20, 20, {"collision": 20})
    assert static["success_rate"] == 0.0 and static["trial_unit"] == "hazard"
    dynamic = blind["subtasks"]["dynamic"]
    assert dynamic["trials"] == 20 and sum(dynamic["reasons"].values()) == 20
    assert 7 <= dynamic["episodes"] < 20  # a corridor holds 1 to 3 trials; this policy passes some people
    assert dynamic["success_rate"] == pytest.approx(dynamic["reasons"].get("success", 0) / 20)
    estop = blind["subtasks"]["estop"]
    assert (estop["trials"], estop["episodes"], estop["trial_unit"]) == (20, 20, "episode")
    expert = ev.evaluate(ev.EXPERT, "nav", trials=20, subtasks=["static"], obs="state")["subtasks"]["static"]
    # three boxes a corridor: 7 corridors give 21 verdicts, of which the first 20 are the trials
    assert (expert["trials"], expert["episodes"], expert["reasons"]) == (20, 7, {"success": 20})
    assert expert["success_rate"] == 1.0 and expert["whole_rate"] == 1.0


def test_the_table_prints_the_stricter_corridor_column_and_the_papers_sentence() -> None:
    # corridors of three boxes: two passed whole, three ending at their second box, eight stalled at their first
    verdicts = [(1.0, "success")] * 6 + [(1.0, "success"), (0.0, "collision")] * 3 + [(0.0, "stuck")] * 8
    ends = {"success": 2, "collision": 3, "stuck": 8}
    row = ev.trial_row(verdicts[:20], ends, [150] * 13, "hazard")
    assert (row["trials"], row["episodes"]) == (20, 13)
    assert row["success_rate"] == pytest.approx(9 / 20) and row["whole_rate"] == pytest.approx(2 / 13)
    table = ev.format_table({"task": "nav", "embodiment": "coco", "policy": "p", "subtasks": {"static": row}})
    header, line = table.splitlines()[1:3]
    assert header.split()[:6] == ["sub-task", "success", "paper", "trials", "corridor", "corridors"]
    assert line.split()[:6] == ["static", "0.45", "0.85", "20", "0.15", "13"]
    assert " ".join(ev.PAPER_TRIAL.split()) in " ".join(table.split())
    assert "fraction of the corridors run that reached the end with every hazard passed" in " ".join(table.split())


def test_bench_learning_refuses_to_resume_a_file_of_whole_corridor_trials(tmp_path) -> None:
    from pvp4real.bench import learning as bench_learning
    from pvp4real.bench.common import write_json
    from pvp4real.common.config import UserError

    args = bench_learning.parse(["--task", "nav", "--obs", "state", "--device", "cpu", "--json",
                                 str(tmp_path / "old.json"), "--resume"])
    old_row = {"success_rate": 0.33, "trials": 20, "reasons": {"collision": 20}, "episodes_succeeded": 0,
               "mean_steps": 40.0}  # a corridor scored as the fraction of its hazards passed
    run = bench_learning.RunResult("pvp4real", 0, {"static": 0.33}, {"static": old_row})
    write_json(args.json, "learning", args, [dataclasses.asdict(run)], partial=True)
    with pytest.raises(UserError, match="scored a corridor as one trial"):
        bench_learning.finished_runs(args)
