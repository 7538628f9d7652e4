"""`pvp4real eval --live` end to end: a frozen saved policy on a fake-robot actor, and the scored session.

Real processes on real Zenoh sessions: the actor (`--weights RUN --frozen`, no learner), the session scored
through a scripted joystick (a FIFO of js_event records, as the kernel gives them) or by the fake world
itself, and `pvp4real eval` of the same policy for comparison.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from pvp4real.common.recording import read_records
from pvp4real.teleop.config import JoystickConfig
from pvp4real.teleop.eval_config import ControlsConfig
from pvp4real.teleop.joystick import JS_EVENT_AXIS, JS_EVENT_BUTTON, js_event
from tests.policy_helpers import file_hash
from tests.system_helpers import CLI, interrupt, read_json, start, wait_for

pytestmark = pytest.mark.slow
WAIT_S = 120.0
PRESS_EVERY_S = 1.0  # a press the session ignored (robot not held yet) is repeated this often
JS, CONTROLS = JoystickConfig(), ControlsConfig()


@pytest.fixture
def frozen_actor(trained_run: Path, hub: str, tmp_path: Path) -> Iterator[subprocess.Popen]:
    """The saved policy on a fresh fake-robot actor, listening at `hub`; no learner anywhere."""
    log = tmp_path / "actor.log"
    proc = start(["actor", "--task", "follow", "--robot", "r0", "--weights", str(trained_run), "--frozen",
                  "--listen", hub, "--speedup", "4", "--spool-dir", str(tmp_path / "spool")], log)
    yield proc
    assert interrupt(proc) == 0, log.read_text()[-3000:]


class ScriptedPad:
    """A joystick FIFO: the kernel's records for a pad at rest, then the presses the script makes."""

    def __init__(self, path: Path) -> None:
        os.mkfifo(path)
        self.path = path
        self.fd = os.open(path, os.O_RDWR)  # never blocks; the session opens its end later
        self.rest()

    def rest(self) -> None:
        """What the kernel sends on open: every button up, the sticks centred (a reader starts from these)."""
        records = [js_event(JS_EVENT_BUTTON, n, 0, init=True) for n in range(11)]
        records += [js_event(JS_EVENT_AXIS, n, 0, init=True) for n in range(6)]
        os.write(self.fd, b"".join(records))

    def press(self, button: int) -> None:
        os.write(self.fd, js_event(JS_EVENT_BUTTON, button, 1) + js_event(JS_EVENT_BUTTON, button, 0))

    def hold(self, button: int, down: bool) -> None:
        os.write(self.fd, js_event(JS_EVENT_BUTTON, button, int(down)))

    def close(self) -> None:
        os.close(self.fd)


def session(hub: str, results: Path, log: Path, *extra: str) -> subprocess.Popen:
    return start(["eval", "--live", "--robot", "r0", "--task", "follow", "--connect", hub,
                  "--results-dir", str(results), *extra], log)


def press_until(pad: ScriptedPad, button: int, log: Path, line: str) -> None:
    """Presses `button` until the session's output shows `line` (it ignores a start while the robot moves)."""
    def pressed() -> bool:
        if line in log.read_text():
            return True
        pad.press(button)
        return False

    wait_for(pressed, WAIT_S, f"{line!r} after pressing {button}", poll=PRESS_EVERY_S)


def wait_line(log: Path, line: str) -> None:
    wait_for(lambda: line in log.read_text(), WAIT_S, repr(line))


def test_a_joystick_scored_session_gives_the_scripted_outcomes_and_resumes_after_a_kill(
        frozen_actor: subprocess.Popen, trained_run: Path, hub: str, tmp_path: Path) -> None:
    pad, results = ScriptedPad(tmp_path / "js0"), tmp_path / "eval"
    args = ("--device", "joystick", "--joystick.path", str(pad.path), "--trials", "3", "--subtasks", "straight")
    first_log = tmp_path / "session1.log"
    first = session(hub, results, first_log, *args)
    try:
        press_until(pad, CONTROLS.joystick_start, first_log, "straight trial 1: running")
        press_until(pad, CONTROLS.joystick_success, first_log, "straight trial 1: success")
        press_until(pad, CONTROLS.joystick_start, first_log, "straight trial 2: running")
        pad.hold(JS.deadman, True)  # the person takes over mid-trial: a failure
        wait_line(first_log, "straight trial 2: failure (takeover")
        pad.hold(JS.deadman, False)
        press_until(pad, CONTROLS.joystick_start, first_log, "straight trial 3: running")
        first.send_signal(signal.SIGKILL)  # killed mid-trial: the scored trials must survive
        first.wait(WAIT_S)
        pad.rest()
        second_log = tmp_path / "session2.log"
        second = session(hub, results, second_log, *args)
        wait_line(second_log, "resuming")
        press_until(pad, CONTROLS.joystick_start, second_log, "straight trial 3: running")
        press_until(pad, CONTROLS.joystick_failure, second_log, "straight trial 3: failure")
        assert second.wait(WAIT_S) == 0, second_log.read_text()
    finally:
        for proc in (first, locals().get("second")):
            if proc is not None and proc.poll() is None:
                proc.kill()
        pad.close()
    doc = read_json(results / "results.json")
    assert [(t["trial"], t["outcome"], t["reason"], t["takeovers"]) for t in doc["trials"]] == [
        (0, "success", "success", 0), (1, "failure", "takeover", 1), (2, "failure", "failure", 0)]
    assert doc["complete"] and doc["policy"]["hash"] == file_hash(trained_run / "policy.weights")
    row = doc["summary"]["subtasks"]["straight"]
    assert row["success_rate"] == pytest.approx(1 / 3) and row["takeovers"] == 1
    output = second_log.read_text()
    assert "resuming" in output and "2 trials scored" in output
    assert "straight" in output and "S " in output and "T " in output and "paper" in output  # the table
    records = sorted(results.glob("session-*.mcap"))
    assert len(records) == 2
    scored = [json.loads(r.data) for r in read_records([records[1]], schema="Trial")]
    assert [t["trial"] for t in scored] == [2]


def test_the_world_scored_session_agrees_with_eval_of_the_same_policy(
        frozen_actor: subprocess.Popen, trained_run: Path, hub: str, tmp_path: Path) -> None:
    subtasks, trials = "straight,sudden_stop", "3"
    log, results = tmp_path / "session.log", tmp_path / "eval"
    proc = session(hub, results, log, "--score", "world", "--trials", trials, "--subtasks", subtasks)
    assert proc.wait(WAIT_S * 3) == 0, log.read_text()
    table = tmp_path / "eval.json"
    argv = ["eval", "--policy", str(trained_run), "--trials", trials, "--subtasks", subtasks, "--json", str(table)]
    offline = subprocess.run([*CLI, *argv], capture_output=True, text=True, timeout=WAIT_S)
    assert offline.returncode == 0, offline.stderr
    live = read_json(results / "results.json")["summary"]["subtasks"]
    expected = json.loads(table.read_text())["subtasks"]
    for name, row in expected.items():
        for key in ("success_rate", "trials", "reasons", "episodes_succeeded", "mean_steps"):
            assert live[name][key] == row[key], (name, key, live[name], row)
    schemas = {r.schema for r in read_records(sorted(results.glob("session-*.mcap")))}
    assert {"Scene", "SceneEnd", "Status", "Takeover", "Trial"} <= schemas
