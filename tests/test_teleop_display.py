"""The person's terminal display: modes, robot Status and link health in one line."""

from __future__ import annotations

import io

import numpy as np

from pvp4real.common.config import TeleopConfig
from pvp4real.common.protocol import Status, encode
from pvp4real.teleop.client import RobotView, takeover_of
from pvp4real.teleop.device import DeviceInput
from pvp4real.teleop.display import TerminalDisplay, render


def view_with_status(now: float) -> RobotView:
    robot = RobotView()
    status = Status(robot="r0", t=100.0, mode="human", weights_version=12, takeover_rate=0.18, tick_hz=5.0, steps=340)
    robot.take(encode(status), now - 0.2)
    return robot


def test_the_line_shows_mode_sticks_robot_status_and_link() -> None:
    now = 50.0
    state = DeviceInput(engaged=True, action=np.array([0.42, -0.1], np.float32))
    line = render(state, takeover_of(state, TeleopConfig(robot="r0"), 0), view_with_status(now), now)
    assert line.startswith("YOU")
    for part in ("lin +0.42", "ang -0.10", "sent engaged", "w v12", "takeover  18%", "5.0 Hz", "steps 340",
                 "status 0.2 s ago"):
        assert part in line, (part, line)


def test_modes_say_why_the_person_does_not_drive() -> None:
    robot, now = RobotView(), 1.0
    gone = DeviceInput(engaged=False, connected=False, detail="gamepad unplugged (Xbox)")
    assert render(gone, None, robot, now).startswith("RELEASED (gamepad unplugged (Xbox))")
    stopped = DeviceInput(estop=True, detail="e-stop latched: start clears")
    assert render(stopped, None, robot, now).startswith("STOPPED (e-stop latched")
    assert render(DeviceInput(), None, robot, now).startswith("policy")
    assert "no status yet" in render(DeviceInput(), None, robot, now)


def test_a_robot_gone_quiet_is_flagged() -> None:
    robot = view_with_status(10.0)
    assert "NO STATUS" in render(DeviceInput(), None, robot, 15.0)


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


def test_a_stopped_robot_says_why() -> None:
    robot = RobotView()
    robot.take(encode(Status(robot="r0", mode="stopped", reason="takeover stale (> 0.30 s)")), 1.0)
    assert "robot: stopped (takeover stale (> 0.30 s))" in render(DeviceInput(), None, robot, 1.0)
