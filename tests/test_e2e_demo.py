"""The real entry points end to end: `pvp4real demo` starts learner, actor and teleop as processes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pvp4real.common.recording import read_records
from pvp4real.learner.policy_file import load_policy


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_short_demo_writes_a_complete_run_folder(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    steps = 80
    proc = subprocess.run(
        [sys.executable, "-m", "pvp4real.common.cli", "demo", "--task", "follow", "--steps", str(steps),
         "--speedup", "5", "--batch-size", "32", "--eval-trials", "1", "--run-dir", str(run_dir)],
        capture_output=True, text=True, timeout=280)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "sub-task" in proc.stdout and "robot:" in proc.stdout  # the table, and progress while it ran
    assert "live view: ws://127.0.0.1:" in proc.stdout  # the demo serves the Foxglove view (issue 16)
    results = json.loads((run_dir / "results.json").read_text())
    training = results["training"]
    assert training["transitions"] >= steps - 10 and training["updates"] >= training["transitions"]
    assert training["gaps"] == 0 and training["duplicates"] == 0 and training["weights_version_at_robot"] >= 1
    assert set(results["eval"]) >= {"straight", "sudden_stop"}
    assert all(0.0 <= v <= 1.0 for v in results["eval"].values())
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
