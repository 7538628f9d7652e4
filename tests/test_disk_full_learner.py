"""The learner's run folder on a small real filesystem (tmpfs) that fills up for a while, with real processes:
the learner says so in one line and stops acknowledging, the robot keeps its Steps in its spool, and once
the ballast is deleted everything flows again by itself: no Step lost, none twice, no restart."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest

from pvp4real.common.config import NetConfig
from pvp4real.common.transport import open_session
from tests.disk_helpers import fill, small_tmpfs
from tests.system_helpers import StatusWatch, interrupt, read_json, recorded_steps, start, wait_for
from tests.test_delivery import actor_argv, actor_steps, learner_argv, teleop_argv

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]


def test_a_full_run_folder_stops_acknowledgements_until_space_returns(hub: str, tmp_path: Path) -> None:
    with small_tmpfs(tmp_path / "fs", 64) as fs, open_session(NetConfig(listen=[hub])) as session:
        run_dir, spool, log = fs / "run", tmp_path / "spool", tmp_path / "learner.log"
        status = StatusWatch(session)
        teleop = start(teleop_argv(hub), tmp_path / "teleop.log")
        learner = start(learner_argv(hub, run_dir, net="--connect"), log)
        actor = start(actor_argv(hub, tmp_path, 0, spool), tmp_path / "actor-0.log")
        procs = [teleop, learner, actor]
        try:
            wait_for(lambda: len(recorded_steps(run_dir)) >= 20, 120, "a first delivery")
            ballast = fill(fs)
            wait_for(lambda: "cannot write" in log.read_text(), 60, "the learner to say its folder is full")
            # unacknowledged Steps pile up in the spool (a small Step may still fit in the last page of the
            # record file: tmpfs allocates whole pages, so no exact count of what was recorded is asserted here)
            held = status.wait(lambda s: s.spooled >= 40, 90, "Steps kept in the spool while the disk is full")
            status.wait(lambda s: s.steps >= held.steps + 20 and s.spooled >= held.spooled + 15, 60,
                        "more Steps kept while the disk is full")
            ballast.unlink()
            status.wait(lambda s: s.spooled <= 3, 90, "the spool drained once there is space")
            # the trouble ends (one line) once no write has failed for a while and there is headroom
            wait_for(lambda: "can be written again" in log.read_text(), 60, "the learner to say it can write again")
            assert learner.poll() is None  # no restart
            assert interrupt(actor) == 0
            expected = {(s.episode, s.index) for s in actor_steps(tmp_path)}
            wait_for(lambda: expected <= {(s.episode, s.index) for s in recorded_steps(run_dir)}, 60,
                     "every Step at the learner")
            assert interrupt(learner, 120) == 0
        finally:
            for proc in procs:
                if proc.poll() is None:
                    proc.kill()
            interrupt(teleop)
            status.close()
        got = Counter((s.episode, s.index) for s in recorded_steps(run_dir))
        stats = read_json(run_dir / "stats.json")
    assert max(got.values()) == 1 and set(got) == expected  # none lost, none twice
    text = log.read_text()
    assert text.count("cannot write") == 1 and "can be written again" in text
    assert stats["disk_errors"] > 0 and stats["disk_trouble"] == ""
    trouble_lines = [line for line in text.splitlines() if " ERROR " in line or " WARNING " in line]
    assert len(trouble_lines) <= 30, trouble_lines[-10:]
    print(f"{len(got)} Steps once each; {stats['disk_errors']} failed writes, {len(trouble_lines)} log lines")
