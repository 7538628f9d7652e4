"""The person's terminal display: modes, robot Status and link health in one line that fits the terminal."""

from __future__ import annotations

import io
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zenoh

from pvp4real.common import topics, transport
from pvp4real.common.protocol import Status, encode
from pvp4real.teleop.client import RobotView, takeover_of
from pvp4real.teleop.config import TeleopConfig
from pvp4real.teleop.device import DeviceInput
from pvp4real.teleop.display import TerminalDisplay, render
from pvp4real.teleop.peers import ActorWatch, presence_text
from tests.conftest import endpoint, free_port
from tests.system_helpers import interrupt, start, wait_for

WORST_DETAIL = "gamepad unplugged (Xbox Wireless Controller, 8BitDo Ultimate 2.4G)"


def view_with_status(now: float, **fields) -> RobotView:
    robot = RobotView()
    status = Status(robot="r0", t=100.0, **{"mode": "human", "weights_version": 12, "takeover_rate": 0.18,
                                            "tick_hz": 5.0, "steps": 340, **fields})
    robot.take(encode(status), now - 0.2)
    return robot


def test_the_wide_line_shows_everything_in_plain_words() -> None:
    now = 50.0
    state = DeviceInput(engaged=True, action=np.array([0.42, -0.1], np.float32))
    line = render(state, takeover_of(state, TeleopConfig(robot="r0"), 0), view_with_status(now), now, 160, "r0")
    assert line.startswith("YOU")
    for part in ("lin +0.42 ang -0.10", "sending takeover", "r0: human driving", "policy v12", "takeover 18%",
                 "5.0 Hz", "step 340", "status 0.2 s ago", "link delay +0 ms"):
        assert part in line, (part, line)
    assert "w v" not in line and "link +" not in line


@pytest.mark.parametrize("mode", ["agent", "human", "stopped"])
def test_at_80_columns_the_takeover_rate_steps_and_link_stay(mode: str) -> None:
    now, width = 50.0, 79  # an 80-column terminal: one column spare, a wrapped line cannot be redrawn
    robot = view_with_status(now, mode=mode, steps=1_234_567, takeover_rate=1.0, weights_version=123_456,
                             reason="takeover stale (> 0.30 s)" if mode == "stopped" else "")
    for state in (DeviceInput(engaged=True, action=np.array([-1.0, -1.0], np.float32)),
                  DeviceInput(connected=False, detail=WORST_DETAIL), DeviceInput(estop=True, detail=WORST_DETAIL)):
        line = render(state, None, robot, now, width, "coco1")
        assert len(line) <= width, (len(line), line)
        for part in ("takeover 100%", "step 1234567", "coco1: ", "status 0.2 s ago"):
            assert part in line, (part, line)
        assert len(render(state, None, robot, now, width, "a-very-long-robot-name-" * 3)) <= width


def test_modes_say_why_the_person_does_not_drive() -> None:
    robot, now = RobotView(), 1.0
    gone = DeviceInput(engaged=False, connected=False, detail="gamepad unplugged (Xbox)")
    assert render(gone, None, robot, now).startswith("RELEASED (gamepad unplugged (Xbox))")
    stopped = DeviceInput(estop=True, detail="e-stop latched: start clears")
    assert render(stopped, None, robot, now).startswith("STOPPED (e-stop latched")
    assert render(DeviceInput(), None, robot, now).startswith("policy")
    assert "r0: no status yet" in render(DeviceInput(), None, robot, now, robot_id="r0")


def test_a_robot_gone_quiet_is_flagged() -> None:
    robot = view_with_status(10.0)
    assert "NO STATUS for 5 s" in render(DeviceInput(), None, robot, 15.0, 79)


def test_a_malformed_status_is_counted_and_ignored() -> None:
    robot = RobotView()
    robot.take(b"\x93garbage", 1.0)
    assert robot.bad == 1 and robot.status is None


def test_off_a_terminal_one_line_per_mode_change() -> None:
    out = io.StringIO()
    display = TerminalDisplay(TeleopConfig(), out)
    for state in (DeviceInput(), DeviceInput(), DeviceInput(engaged=True), DeviceInput(engaged=True), DeviceInput()):
        display.update(state, None, RobotView(), 0.0)
    assert [line.split()[0] for line in out.getvalue().splitlines()] == ["policy", "YOU", "policy"]


def test_a_stopped_robot_says_why_and_a_warning_shows() -> None:
    robot = RobotView()
    robot.take(encode(Status(robot="r0", mode="stopped", reason="takeover stale (> 0.30 s)")), 1.0)
    assert "r0: STOPPED (takeover stale (> 0.30 s))" in render(DeviceInput(), None, robot, 1.0, robot_id="r0")
    warned = view_with_status(5.0, warning="weights refused: task nav, this robot runs follow")
    assert "warning: weights refused" in render(DeviceInput(), None, warned, 5.0, 79, "r0")


def test_presence_names_the_ids_alive() -> None:
    assert presence_text("robot0", ["r0", "r1"]) == "no actor for robot0 (actors alive: r0, r1): check --robot"
    assert presence_text("robot0", []).startswith("no actor alive")
    assert presence_text("r0", ["r0"]) == "" and presence_text("r0", None) == ""


def test_the_display_says_when_no_actor_of_its_robot_is_alive(sessions: Callable[..., zenoh.Session],
                                                              hub: str) -> None:
    """Real liveliness: an actor's token for r1 (and later r0) while the teleop drives r0."""
    robot_side, teleop_side = sessions(listen=[hub]), sessions(connect=[hub])
    other = transport.declare_token(robot_side, topics.robot_alive("r1", "actor"))
    actors = ActorWatch(teleop_side)
    out = io.StringIO()
    display = TerminalDisplay(TeleopConfig(robot="r0"), out, actors=actors)
    wait_for(lambda: actors.robots() == ["r1"], 30, "r1's actor token")
    display.update(DeviceInput(), None, RobotView(), 0.0)
    assert "no actor for r0 (actors alive: r1): check --robot" in out.getvalue()
    own = transport.declare_token(robot_side, topics.robot_alive("r0", "actor"))
    wait_for(lambda: actors.robots() == ["r0", "r1"], 30, "r0's actor token")
    display.update(DeviceInput(), None, RobotView(), 0.1)
    assert out.getvalue().splitlines()[-1].endswith("| r0: no status yet")
    own.undeclare()
    other.undeclare()
    actors.close()


@pytest.mark.slow
def test_teleop_and_actor_with_different_ids_say_so(tmp_path: Path) -> None:
    """The README's old mistake, as real processes: actor --robot r0, teleop without --robot (robot0)."""
    port = free_port()
    actor_log, teleop_log = tmp_path / "actor.log", tmp_path / "teleop.log"
    actor = start(["actor", "--robot", "r0", "--listen", endpoint(port), "--speedup", "4"], actor_log)
    teleop = start(["teleop", "--device", "simulated", "--connect", endpoint(port)], teleop_log)
    try:
        wait_for(lambda: "no actor for robot0 (actors alive: r0)" in teleop_log.read_text(), 120,
                 f"the teleop to name the mismatch: {teleop_log.read_text()}")
    finally:
        codes = interrupt(teleop), interrupt(actor)
    assert codes == (0, 0) and "Traceback" not in teleop_log.read_text() + actor_log.read_text()


def test_the_line_says_which_policy_drives_a_frozen_saved_one_or_a_learning_one() -> None:
    now = 50.0
    state = DeviceInput()
    sent = takeover_of(state, TeleopConfig(robot="r0"), 0)
    frozen = view_with_status(now, mode="agent", frozen=True, policy_hash="7a443a61b521bb00",
                              policy_source="runs/a/policy.weights")
    assert "policy frozen 7a443a61" in render(state, sent, frozen, now, 160, "r0")
    saved = view_with_status(now, mode="agent", policy_hash="7a443a61b521bb00", policy_source="runs/a/policy.weights")
    assert "from 7a443a61 learning" in render(state, sent, saved, now, 160, "r0")
    learner = view_with_status(now, mode="agent", policy_source="learner")
    assert "policy v12" in render(state, sent, learner, now, 160, "r0")
