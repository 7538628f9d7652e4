"""docs/same_run.py: two runs' recorded Steps compared field by field (the paced clock's check)."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
from pathlib import Path

import numpy as np

from pvp4real.common import topics
from pvp4real.common.protocol import Step, encode
from pvp4real.common.recording import Recorder

SCRIPT = Path(__file__).resolve().parents[1] / "docs" / "same_run.py"


def _script():
    spec = importlib.util.spec_from_file_location("same_run", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _steps(boot: str, t0: float) -> list[Step]:
    """Two episodes of nav Steps; `boot` and `t0` stand for what differs between two runs of one seed."""
    rng = np.random.default_rng(3)
    out = []
    for seq, (episode, index) in enumerate([(0, 0), (0, 1), (0, 2), (1, 0), (1, 1)], start=1):
        human = index == 1
        out.append(Step(robot="robot0", t=t0 + seq, seq=seq, episode=f"robot0-{boot}-{episode:05d}", index=index,
                        a_n=rng.uniform(-1, 1, 2).astype(np.float32),
                        a_h=np.array([0.5, -0.25], np.float32) if human else None, intervened=human,
                        takeover_start=human, weights_version=sum(map(ord, boot)) << 24 | seq, tick_ms=t0,
                        teleop=f"vm-{boot}" if human else "", takeover_seq=seq if human else -1,
                        rgb=rng.integers(0, 256, (84, 84, 3), dtype=np.uint8),
                        depth=rng.uniform(0.2, 8.0, (84, 84)).astype(np.float32)))
    return out


def _record(run_dir: Path, steps: list[Step], forged: int = 0) -> Path:
    with Recorder(run_dir / "record-0.mcap") as recorder:
        for step in steps:
            recorder.write(topics.step("robot0"), "Step", encode(step))
    (run_dir / "stats.json").write_text(json.dumps({"labels": {"forged": {"robot0": forged} if forged else {}}}))
    return run_dir


def test_runs_that_differ_only_in_clock_and_identity_are_identical(tmp_path: Path, capsys) -> None:
    same_run = _script()
    a = _record(tmp_path / "a", _steps("aaaa", 100.0))
    b = _record(tmp_path / "b", _steps("bbbb", 900.0))
    assert same_run.main([str(a), str(b)]) == 0
    assert "identical: all 5 Steps" in capsys.readouterr().out


def test_the_first_difference_is_named_and_the_refused_labels_counted(tmp_path: Path, capsys) -> None:
    same_run = _script()
    steps = _steps("bbbb", 100.0)
    steps[1] = dataclasses.replace(steps[1], intervened=False, takeover_start=False, a_h=None, teleop="",
                                   takeover_seq=-1)  # what the learner stores when it refuses a label
    a = _record(tmp_path / "a", _steps("aaaa", 100.0))
    b = _record(tmp_path / "b", steps, forged=1)
    assert same_run.main([str(a), str(b)]) == 1
    out = capsys.readouterr().out
    assert "0 human labels refused" in out and "1 human labels refused" in out
    assert "first at Step 1: intervened, takeover_start, a_h" in out


def test_a_shifted_episode_boundary_or_a_missing_step_is_a_difference(tmp_path: Path) -> None:
    same_run = _script()
    a, b = _steps("aaaa", 0.0), _steps("bbbb", 0.0)
    b[2] = dataclasses.replace(b[2], episode=b[3].episode)  # the second episode starts a Step early
    assert [i for i, _ in same_run.differences(a, b)] == [2]
    assert same_run.differences(a, a[:-1]) == [(4, ["count"])]
