"""Arbitration and safety: immediate engage, freshness deadline, liveliness loss, NaN guard, e-stop."""

from __future__ import annotations

import numpy as np

from pvp4real.actor.arbiter import Arbiter
from pvp4real.actor.driver import Frame, RobotDriver, VelocityLimits
from pvp4real.common.protocol import Takeover


class RecordingRobot(RobotDriver):
    """A robot whose only hardware is a list of the velocities it was sent."""

    name = "recording"

    def __init__(self) -> None:
        self.limits = VelocityLimits(2.0, 1.0)
        self.sent: list[tuple[float, float]] = []

    def connect(self) -> None:
        pass

    def read(self) -> Frame:
        return {"box": np.zeros(5, np.float32)}

    def send_velocity(self, linear_mps: float, angular_rps: float) -> None:
        self.sent.append((linear_mps, angular_rps))


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def takeover(engaged: bool, a_h: tuple[float, float] = (0.5, -0.5), estop: bool = False) -> Takeover:
    return Takeover(engaged=engaged, a_h=np.array(a_h if engaged else (0, 0), np.float32), estop=estop)


def make() -> tuple[Arbiter, RecordingRobot, Clock, list[tuple[str, str]]]:
    robot, clock, modes = RecordingRobot(), Clock(), []
    arbiter = Arbiter(robot, deadline_s=0.3, clock=clock, on_mode=lambda m, r: modes.append((m, r)))
    return arbiter, robot, clock, modes


def test_policy_action_is_clamped_and_mapped_to_velocity() -> None:
    arbiter, robot, _, _ = make()
    arbiter.tick(np.array([0.5, 3.0], np.float32))
    assert robot.sent[-1] == (1.0, 1.0) and arbiter.mode == "agent"


def test_engage_is_applied_at_once_not_at_the_next_tick() -> None:
    arbiter, robot, _, modes = make()
    arbiter.tick(np.array([0.1, 0.0], np.float32))
    arbiter.on_takeover(takeover(True, (0.5, -0.5)))
    assert robot.sent[-1] == (1.0, -0.5) and arbiter.mode == "human" and modes[-1][0] == "human"
    period = arbiter.end_period()
    assert period.mode == "human" and np.allclose(period.a_h, [0.5, -0.5])
    arbiter.on_takeover(takeover(False))  # release: back to this tick's policy action at once
    assert np.allclose(robot.sent[-1], (0.2, 0.0)) and arbiter.mode == "agent" and arbiter.end_period().a_h is None


def test_stale_takeover_stops_and_stays_stopped_until_a_fresh_one() -> None:
    arbiter, robot, clock, modes = make()
    arbiter.on_takeover(takeover(True))
    clock.now += 0.2
    arbiter.check()
    assert arbiter.mode == "human"
    clock.now += 0.2
    arbiter.check()
    assert arbiter.mode == "stopped" and robot.sent[-1] == (0.0, 0.0) and "stale" in modes[-1][1]
    for _ in range(3):
        arbiter.tick(np.array([0.9, 0.9], np.float32))
        assert robot.sent[-1] == (0.0, 0.0) and arbiter.end_period().mode == "stopped"
    arbiter.on_takeover(takeover(False))
    arbiter.tick(np.array([0.5, 0.0], np.float32))
    assert arbiter.mode == "agent" and robot.sent[-1] == (1.0, 0.0)


def test_a_tick_also_enforces_the_deadline() -> None:
    arbiter, robot, clock, _ = make()
    arbiter.on_takeover(takeover(True))
    clock.now += 0.31
    arbiter.tick(np.array([0.5, 0.0], np.float32))
    assert arbiter.mode == "stopped" and robot.sent[-1] == (0.0, 0.0)


def test_teleop_liveliness_loss_stops_an_engaged_robot_only() -> None:
    arbiter, robot, _, _ = make()
    arbiter.tick(np.array([0.5, 0.0], np.float32))
    arbiter.on_teleop_gone()
    assert arbiter.mode == "agent"
    arbiter.on_takeover(takeover(True))
    arbiter.on_teleop_gone()
    assert arbiter.mode == "stopped" and robot.sent[-1] == (0.0, 0.0) and "teleop" in arbiter.reason


def test_nan_policy_output_gives_zero_velocity_for_that_tick_and_is_counted() -> None:
    arbiter, robot, _, _ = make()
    arbiter.tick(np.array([np.nan, 0.2], np.float32))
    assert robot.sent[-1] == (0.0, 0.0) and arbiter.mode == "stopped" and arbiter.stats.nan_actions == 1
    arbiter.tick(np.array([0.5, 0.0], np.float32))
    assert robot.sent[-1] == (1.0, 0.0) and arbiter.mode == "agent"


def test_estop_latches_until_a_takeover_without_it() -> None:
    arbiter, robot, _, _ = make()
    arbiter.on_takeover(takeover(False, estop=True))
    arbiter.tick(np.array([0.5, 0.0], np.float32))
    assert arbiter.mode == "stopped" and robot.sent[-1] == (0.0, 0.0)
    arbiter.on_takeover(takeover(False))
    arbiter.tick(np.array([0.5, 0.0], np.float32))
    assert arbiter.mode == "agent"
