"""Hand-started processes: progress lines, summaries at exit, the run folder's curves
and results, and the actor saying when no learner of its policy is alive. Real processes on loopback."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from tests.conftest import endpoint, free_port
from tests.system_helpers import interrupt, start, wait_for

pytestmark = pytest.mark.slow
WAIT_S = 180.0


def test_three_processes_by_hand_show_progress_and_leave_curves_and_results(tmp_path: Path) -> None:
    hub, run_dir = endpoint(free_port()), tmp_path / "run"
    logs = {name: tmp_path / f"{name}.log" for name in ("learner", "actor", "teleop")}
    learner = start(["learner", "--task", "follow", "--listen", hub, "--run-dir", str(run_dir), "--batch-size", "32",
                     "--device", "cpu"], logs["learner"])
    actor = start(["actor", "--task", "follow", "--robot", "r0", "--connect", hub, "--speedup", "4"], logs["actor"])
    teleop = start(["teleop", "--robot", "r0", "--device", "simulated", "--connect", hub], logs["teleop"])
    procs = [teleop, actor, learner]
    try:
        wait_for(lambda: re.search(r"r0: (policy|human|STOPPED)", logs["teleop"].read_text()), WAIT_S,
                 "the teleop to see the robot's Status")
        wait_for(lambda: re.search(r"step \d+ \(\d+\.\d/s\) .*weights v\d+ e\d{4}.*learner alive \| teleop alive",
                                   logs["actor"].read_text()), WAIT_S, "the actor's progress line")
        wait_for(lambda: re.search(r"r0 \d+ transitions, takeover \d+%, weights lag \d+ steps \| \d+ updates "
                                   r"\(\d+\.\d/s\) .*weights v\d+ e\d{4} \| device cpu", logs["learner"].read_text()),
                 WAIT_S, "the learner's line (per robot: transitions, takeover rate, weights lag)")
    finally:
        codes = [interrupt(p, 120.0) for p in procs]
    assert codes == [0, 0, 0], {n: p.read_text()[-2000:] for n, p in logs.items()}
    assert re.search(r"actor summary: \d+ steps in \d+ episodes", logs["actor"].read_text())
    assert "learner summary: " in logs["learner"].read_text()
    results = json.loads((run_dir / "results.json").read_text())
    assert results["task"] == "follow" and results["training"]["transitions"] > 0
    assert (run_dir / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for log in logs.values():
        assert "Traceback" not in log.read_text()


def test_an_actor_without_a_learner_says_so(tmp_path: Path) -> None:
    """150 ticks at 20 Hz take 7.5 s or more: at least one 5 s progress line by construction."""
    log = tmp_path / "actor.log"
    proc = start(["actor", "--policy", "nav-v2", "--max-steps", "150", "--speedup", "4"], log)
    assert proc.wait(WAIT_S) == 0, log.read_text()
    text = log.read_text()
    assert "no learner for policy 'nav-v2' is alive" in text and "learner NONE" in text
    assert re.search(r"actor summary: \d+ steps", text), text
