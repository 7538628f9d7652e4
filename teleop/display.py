"""The person's terminal display: one line, refreshed in place (plain ANSI, no curses).

    YOU      lin +0.42 ang -0.10 [sent engaged] | robot: human   w v12  takeover  18%   5.0 Hz  steps 340 | ...

Modes: `policy` (the robot drives itself), `YOU` (deadman held), `STOPPED` (e-stop latched, press
clear), `RELEASED` (the device is unplugged or silent: your takeover does not count).
"""

from __future__ import annotations

import math
import shutil
import sys
from typing import Any, TextIO

from pvp4real.common.config import TeleopConfig
from pvp4real.common.protocol import Takeover
from pvp4real.teleop.device import DeviceInput

CLEAR_LINE = "\r\x1b[2K"
STATUS_STALE_S = 2.0


def mode_of(state: DeviceInput) -> str:
    """What the person's side is doing: stopped beats released beats you beats policy."""
    if state.estop:
        return "STOPPED"
    if not state.connected:
        return "RELEASED"
    return "YOU" if state.engaged else "policy"


def robot_part(robot: Any, now: float) -> str:
    """Robot Status for the display (a `client.RobotView`)."""
    status = robot.status
    if status is None:
        return "robot: no status yet"
    mode = f"{status.mode} ({status.reason})" if status.reason and status.mode == "stopped" else status.mode
    return (f"robot: {mode:7} w v{status.weights_version}  takeover {100 * status.takeover_rate:3.0f}%  "
            f"{status.tick_hz:4.1f} Hz  steps {status.steps}")


def link_part(robot: Any, now: float) -> str:
    """Link health without comparing clocks: how long ago Status came, and its delay above the best seen."""
    age = robot.age(now)
    if not math.isfinite(age):
        return "link: -"
    stale = "  NO STATUS" if age > STATUS_STALE_S else ""
    return f"link +{1000 * robot.jitter_s:.0f} ms, status {age:.1f} s ago{stale}"


def render(state: DeviceInput, takeover: Takeover | None, robot: Any, now: float) -> str:
    """The one status line."""
    lin, ang = float(state.action[0]), float(state.action[1])
    mode = mode_of(state)
    why = f" ({state.detail})" if state.detail and mode in ("RELEASED", "STOPPED") else ""
    sent = "sent released" if takeover is None or not (takeover.engaged or takeover.estop) else (
        "sent e-stop" if takeover.estop else "sent engaged")
    return (f"{mode + why:8} lin {lin:+.2f} ang {ang:+.2f} [{sent}] | {robot_part(robot, now)} | "
            f"{link_part(robot, now)}")


class TerminalDisplay:
    """Rewrites one terminal line in place; on a mode change the old line is kept in the scrollback.

    Not a terminal (a log file, a pipe): one full line per mode change, nothing in between."""

    def __init__(self, cfg: TeleopConfig, out: TextIO | None = None) -> None:
        self.out = out or sys.stderr
        self.cfg = cfg
        self.last_mode = ""
        self.tty = self.out.isatty()

    def update(self, state: DeviceInput, takeover: Takeover | None, robot: Any, now: float) -> None:
        line = render(state, takeover, robot, now)
        mode = mode_of(state)
        changed, had_line = mode != self.last_mode, bool(self.last_mode)
        self.last_mode = mode
        if self.tty:
            width = shutil.get_terminal_size().columns - 1  # a wrapped line cannot be redrawn in place
            self.out.write(("\n" if changed and had_line else "") + CLEAR_LINE + line[:width])
        elif changed:
            self.out.write(line + "\n")
        self.out.flush()

    def close(self) -> None:
        if self.tty:
            self.out.write("\n")
            self.out.flush()


class DeviceLog:
    """`--dry-run`'s display: one line whenever the device's mode changes (plugged, unplugged, e-stop)."""

    def __init__(self, out: TextIO | None = None) -> None:
        self.out = out or sys.stdout
        self.last = ""

    def update(self, state: DeviceInput, takeover: Takeover | None, robot: Any, now: float) -> None:
        mode = mode_of(state)
        if mode != self.last:
            self.last = mode
            self.out.write(f"device: {mode} ({state.detail})\n")
            self.out.flush()

    def close(self) -> None:
        pass
