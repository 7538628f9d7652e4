"""The real entry points end to end: `pvp4real demo` starts learner, actor and teleop as processes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pvp4real.common.protocol import Step, decode
from pvp4real.common.recording import read_records
from pvp4real.learner.policy_file import load_policy


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_short_demo_writes_a_complete_run_folder(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    steps = 80
    proc = subprocess.run(
        [sys.executable, "-m", "pvp4real.common.cli", "demo", "--task", "follow", "--steps", str(steps),
         "--speedup", "5", "--batch-size", "32", "--eval-trials", "1", "--run-dir", str(run_dir), "--realtime"],
        capture_output=True, text=True, timeout=280)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "sub-task" in proc.stdout and "robot:" in proc.stdout  # the table, and progress while it ran
    assert "live view: ws://127.0.0.1:" in proc.stdout  # the demo serves the Foxglove view
    results = json.loads((run_dir / "results.json").read_text())
    assert results["paced"] is False and "free clock:" in proc.stdout  # --realtime: today's free-running robot
    assert "--paced" not in json.loads((run_dir / "commands.json").read_text())["actor"]
    training = results["training"]
    assert training["transitions"] >= steps - 10 and training["updates"] >= training["transitions"]
    assert training["gaps"] == 0 and training["duplicates"] == 0 and training["weights_version_at_robot"] >= 1
    assert set(results["eval"]) >= {"straight", "sudden_stop"}
    assert all(0.0 <= v <= 1.0 for v in results["eval"].values())
    # follow: one trial per episode, so each row's trials are its episodes; no whole-corridor figure
    assert all(row["trials"] == row["episodes"] == 1 and row["trial_unit"] == "episode"
               for row in results["eval_detail"].values())
    assert "eval_whole_corridor" not in results and results["eval_scoring"]
    for name in ("policy.zip", "checkpoint.json", "policy.weights", "curves.png", "demo.toml", "learner.toml",
                 "view.png"):
        assert (run_dir / name).is_file(), name
    recorded = list(read_records([run_dir / "record-0.mcap"], schema="Step"))
    assert len(recorded) >= steps
    act, spec = load_policy(run_dir / "policy.weights")
    assert spec["kind"] == "mlp" and act(np.zeros(25, np.float32)).shape == (2,)
    demo_header = next(line for line in proc.stdout.splitlines() if line.startswith("sub-task"))
    for policy in (run_dir / "policy.zip", run_dir, run_dir / "policy.weights"):  # the task comes from the run
        table = tmp_path / "eval.json"
        proc = subprocess.run([sys.executable, "-m", "pvp4real.common.cli", "eval", "--policy",
                               str(policy), "--trials", "1", "--json", str(table)], capture_output=True, text=True,
                              timeout=120)
        assert demo_header in proc.stdout.splitlines()  # one table format for eval and demo
        assert proc.returncode == 0, proc.stderr[-3000:]
        assert set(json.loads(table.read_text())["subtasks"]) == set(results["eval"])


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_two_robot_demo_feeds_one_learner_from_both_robots(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "pvp4real.common.cli", "demo", "--task", "follow", "--robots", "2", "--steps", "60",
         "--speedup", "5", "--batch-size", "16", "--eval-trials", "1", "--run-dir", str(run_dir)],
        capture_output=True, text=True, timeout=280)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "robots: r0" in proc.stdout and "sub-task" in proc.stdout  # per-robot progress, then the table
    results = json.loads((run_dir / "results.json").read_text())
    assert results["paced"] is True and "paced clock:" in proc.stdout  # the demo's default: paced by the learner
    assert results["human_late"] == 0 and results["speedup_achieved"] > 0
    robots = results["robots"]
    assert set(robots) == {"r0", "r1"} and results["n_robots"] == 2
    assert [robots[r]["seed"] for r in ("r0", "r1")] == [0, 1]  # different worlds
    for rid in ("r0", "r1"):
        assert robots[rid]["ticks"] == 30  # steps/N each
        assert 0 < robots[rid]["transitions"] <= 30 and 0.0 <= robots[rid]["takeover_rate"] <= 1.0
        assert robots[rid]["weights_lag_steps"] >= 0 and robots[rid]["weights_version_at_robot"] >= 1
    learner = json.loads((run_dir / "stats.json").read_text())
    from pvp4real.learner.settings import choose

    utd = choose("follow", learner["device"]).utd  # the demo's default: the learner's, by network and device
    assert results["utd"] == learner["utd"] == utd and learner["updates"] == int(utd * learner["fed"])
    buffers = learner["buffers"]  # every transition of both robots is in the learner's buffers
    assert buffers["human"] + buffers["novice"] == learner["fed"] == robots["r0"]["transitions"] + \
        robots["r1"]["transitions"] == results["training"]["transitions"]
    recorded = [decode(r.data, Step) for r in read_records([run_dir / "record-0.mcap"], schema="Step")]
    assert {s.robot for s in recorded} == {"r0", "r1"} and len(recorded) == learner["steps"]
    assert learner["steps"] == robots["r0"]["steps"] + robots["r1"]["steps"]
    commands = json.loads((run_dir / "commands.json").read_text())
    for rid in ("r0", "r1"):  # each robot has its own simulated human
        assert commands[f"teleop-{rid}"][-4:-2] == ["--robot", rid] and "simulated" in commands[f"teleop-{rid}"]
        assert (run_dir / f"actor-stats-{rid}.json").is_file() and (run_dir / f"teleop-{rid}.log").is_file()


def test_a_fleet_shares_the_steps_each_robot_with_its_own_world_and_simulated_human(tmp_path: Path) -> None:
    from pvp4real.common.config import ConfigError
    from pvp4real.learner.demo import DemoConfig, commands, fleet

    cfg = DemoConfig(steps=2002, robots=4, seed=7)
    robots = fleet(cfg)
    assert [r.id for r in robots] == ["r0", "r1", "r2", "r3"] and [r.seed for r in robots] == [7, 8, 9, 10]
    assert [r.steps for r in robots] == [501, 501, 500, 500] and sum(r.steps for r in robots) == cfg.steps
    argv = commands(cfg, tmp_path, 7447)
    assert set(argv) == {"learner", *(f"{kind}-r{i}" for kind in ("teleop", "actor") for i in range(4))}
    actor = argv["actor-r2"]
    assert actor[actor.index("--robot") + 1] == "r2" and actor[actor.index("--max-steps") + 1] == "500"
    assert actor[actor.index("--seed") + 1] == "9" and actor[actor.index("--spool-dir") + 1].endswith("spool-r2")
    teleop = argv["teleop-r2"]
    assert teleop[teleop.index("--robot") + 1] == "r2" and teleop[teleop.index("--device") + 1] == "simulated"
    assert [r.id for r in fleet(DemoConfig(steps=100))] == ["robot0"]  # one robot: named robot0, as a single actor is
    for bad, said in ((DemoConfig(robots=0), "robots: must be in"), (DemoConfig(robots=17), "robots: must be in"),
                      (DemoConfig(robots=4, steps=30), "steps: at least 10 per robot")):
        with pytest.raises(ConfigError, match=said):
            bad.validate()


def test_the_demo_s_utd_is_the_paced_learner_s_utd_and_the_free_running_one_s_bound(tmp_path: Path) -> None:
    from pvp4real.common.config import parse
    from pvp4real.learner.config import LearnerConfig
    from pvp4real.learner.demo import DemoConfig, commands
    from pvp4real.learner.settings import choose

    def learner(**given: object) -> LearnerConfig:
        argv = commands(DemoConfig(device="cpu", **given), tmp_path, 7447)["learner"]
        return parse(LearnerConfig, argv[argv.index("learner") + 1:])  # the learner's own parser takes it

    paced = learner(utd=3)
    assert (paced.paced, paced.utd) == (True, 3)
    auto = learner()
    assert (auto.paced, auto.utd) == (True, 0)  # the learner chooses, by network and device, and logs why
    free = learner(realtime=True)
    assert (free.paced, free.utd, free.utd_max) == (False, 0, choose("follow", "cpu").utd)
    assert learner(realtime=True, utd=0.05).utd_max == 0.05
