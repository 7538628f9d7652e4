"""The teleop's config: `TeleopConfig` with its device sections `[gamepad]`, `[joystick]`, `[keyboard]`."""

from __future__ import annotations

import dataclasses
from typing import Literal

from pvp4real.common.config import ConfigError, NetConfig, Section, check_id, option

SDL_BUTTONS = ("a", "b", "x", "y", "back", "guide", "start", "leftstick", "rightstick", "leftshoulder",
               "rightshoulder", "dpup", "dpdown", "dpleft", "dpright")
SDL_AXES = ("leftx", "lefty", "rightx", "righty", "lefttrigger", "righttrigger")


def check_sdl(name: str, value: str, names: tuple[str, ...], kind: str) -> None:
    """An SDL GameController button or axis name, else a ConfigError listing them."""
    if value not in names:
        raise ConfigError(f"{name}: {value!r} is not an SDL {kind} ({', '.join(names)})")


@dataclasses.dataclass
class GamepadConfig(Section):
    """[gamepad]: buttons and axes by SDL GameController name (Xbox, PlayStation, 8BitDo alike) and stick shaping.

    The shaping (deadzone, expo, scales, inversion, silent_s) also applies to the `joystick` device."""

    deadman: str = option("rightshoulder", "hold this button to take over (SDL name: a, b, x, y, leftshoulder, ...)")
    estop: str = option("b", "press to latch the e-stop: the robot stops and stays stopped until cleared")
    clear: str = option("start", "press to clear a latched e-stop")
    linear_axis: str = option("lefty", "axis driving linear velocity (leftx, lefty, rightx, righty, ...trigger)")
    angular_axis: str = option("rightx", "axis driving angular velocity")
    invert_linear: bool = option(True, "sticks read negative when pushed up: invert so up drives forward")
    invert_angular: bool = option(True, "sticks read positive to the right: invert so right turns clockwise")
    deadzone: float = option(0.1, "stick travel (0-1) read as zero; the rest is rescaled to start from 0",
                             ge=0, lt=0.95)
    expo: float = option(0.3, "expo curve: 0 linear, 1 cubic (finer control near the centre)", ge=0, le=1)
    linear_scale: float = option(1.0, "full stick gives this normalised linear action", gt=0, le=1)
    angular_scale: float = option(1.0, "full stick gives this normalised angular action", gt=0, le=1)
    silent_s: float = option(0.0, "a device silent this long counts as released (0: off; a pad held still is silent)",
                             ge=0)
    index: int = option(0, "which controller, when several are plugged in")

    def rules(self) -> None:
        for name in ("deadman", "estop", "clear"):
            check_sdl(f"gamepad.{name}", getattr(self, name), SDL_BUTTONS, "button")
        for name in ("linear_axis", "angular_axis"):
            check_sdl(f"gamepad.{name}", getattr(self, name), SDL_AXES, "axis")


@dataclasses.dataclass
class JoystickConfig(Section):
    """[joystick]: the Linux /dev/input/js* fallback, by button and axis number (Xbox layout by default)."""

    path: str = option("/dev/input/js0", "joystick device file (a FIFO of js_event records works too)")
    deadman: int = option(5, "deadman button number (5: right bumper on Xbox and PlayStation pads)", ge=0, le=255)
    estop: int = option(1, "e-stop button number (1: B / circle)", ge=0, le=255)
    clear: int = option(7, "clear button number (7: Xbox start; PlayStation options is 9)", ge=0, le=255)
    linear_axis: int = option(1, "axis number of linear velocity (1: left stick Y)", ge=0, le=255)
    angular_axis: int = option(3, "axis number of angular velocity (3: right stick X)", ge=0, le=255)


@dataclasses.dataclass
class KeyboardConfig(Section):
    """[keyboard]: a terminal; hold w/a/s/d (or arrows) to drive, space latches the e-stop, c clears it."""

    linear: float = option(0.5, "normalised linear action while w/s is held", gt=0, le=1)
    angular: float = option(0.5, "normalised angular action while a/d is held", gt=0, le=1)
    first_repeat_s: float = option(0.7, "a key counts as held this long after its press (the terminal's repeat delay)")
    release_s: float = option(0.15, "... and this long after each repeat: no repeat within it is a release", gt=0)

    def rules(self) -> None:
        if self.release_s > self.first_repeat_s:
            raise ConfigError(f"keyboard.release_s: must be <= first_repeat_s ({self.first_repeat_s}), "
                              f"got {self.release_s}")


@dataclasses.dataclass
class TeleopConfig(NetConfig):
    """pvp4real teleop: turns an input device (or the simulated human) into Takeover messages."""

    robot: str = option("robot0", "robot id to take over")
    teleop_id: str = option("", "this teleop's identity in Takeovers and its liveliness token (empty: "
                                "<hostname>-<pid>-<4 hex>)")
    device: Literal["gamepad", "joystick", "keyboard", "simulated"] = option(
        "keyboard", "input device (simulated: the paper's simulated human, for the fake robot)")
    rate_hz: float = option(20.0, "Takeover messages per second (>= 20 while running: the actor's deadline)", ge=20)
    takeover_deadline_s: float = option(0.3, "a device reading older than this is never sent engaged (the "
                                        "actor's --takeover-deadline-s)", gt=0)
    dry_run: bool = option(False, "print what would be sent instead of publishing it")
    sigma_steer: float = option(0.14, "simulated human: expert's std on steering (normalised)", gt=0)
    sigma_throttle: float = option(0.46, "simulated human: expert's std on throttle (normalised)", gt=0)
    epsilon: float = option(0.05, "simulated human: take over when the novice action's density < this")
    record: str = option("", "MCAP file recording what this process sends and receives (empty: none)")
    gamepad: GamepadConfig = option(GamepadConfig(), "gamepad mapping and stick shaping")
    joystick: JoystickConfig = option(JoystickConfig(), "Linux joystick device and its button/axis numbers")
    keyboard: KeyboardConfig = option(KeyboardConfig(), "terminal keyboard driving")

    def rules(self) -> None:
        super().rules()
        self.check_reachable_peer("teleop")
        if self.teleop_id and (len(self.teleop_id) > 64 or any(c in self.teleop_id for c in "/*$?#@ ")):
            raise ConfigError(f"teleop_id: at most 64 characters, without '/', '*', '$', '?', '#', '@' or spaces, "
                              f"got {self.teleop_id!r}")
        check_id("robot", self.robot)
