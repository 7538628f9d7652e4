"""The config of `pvp4real eval --live`: `EvalLiveConfig` (a teleop's) with the trial buttons `[controls]`."""

from __future__ import annotations

import dataclasses
from typing import Literal

from pvp4real.common.config import ConfigError, Section, option
from pvp4real.teleop.config import SDL_BUTTONS, TeleopConfig, check_sdl

DRIVE_KEYS = "wasdqec "  # driving, the e-stop (space) and its clear (c): a trial key must be none of them


@dataclasses.dataclass
class ControlsConfig(Section):
    """[controls]: the evaluation session's buttons, beside the teleop's deadman, e-stop and clear."""

    gamepad_start: str = option("y", "gamepad: start the trial once the scene is set (SDL name)")
    gamepad_success: str = option("a", "gamepad: the trial succeeded")
    gamepad_failure: str = option("x", "gamepad: the trial failed")
    joystick_start: int = option(3, "joystick: start button number (3: Y / triangle)")
    joystick_success: int = option(0, "joystick: success button number (0: A / cross)")
    joystick_failure: int = option(2, "joystick: failure button number (2: X / square)")
    key_start: str = option("g", "keyboard: start key")
    key_success: str = option("y", "keyboard: success key")
    key_failure: str = option("n", "keyboard: failure key")

    def rules(self) -> None:
        pad = (self.gamepad_start, self.gamepad_success, self.gamepad_failure)
        for name, value in zip(("gamepad_start", "gamepad_success", "gamepad_failure"), pad, strict=True):
            check_sdl(f"controls.{name}", value, SDL_BUTTONS, "button")
        keys = (self.key_start, self.key_success, self.key_failure)
        if any(len(k) != 1 or k in DRIVE_KEYS for k in keys):
            raise ConfigError("controls.key_start/key_success/key_failure: one key each, not a drive key "
                              "(w a s d q e), space or c")
        joystick = (self.joystick_start, self.joystick_success, self.joystick_failure)
        for group in (pad, keys, joystick):
            if len(set(group)) != 3:
                raise ConfigError(f"controls: start, success and failure need three different controls, got {group}")


@dataclasses.dataclass
class EvalLiveConfig(TeleopConfig):
    """pvp4real eval --live: scored trials of the robot's frozen policy, the paper's protocol on a robot."""

    live: bool = option(False, "a live session on a robot (this config); without it, eval scores on the fake robot")
    device: Literal["gamepad", "joystick", "keyboard", "simulated"] = option(
        "gamepad", "the person's pad (takeovers and the trial buttons); unused with --score world")
    task: Literal["nav", "follow"] = option("follow", "the robot's task: which sub-tasks are run")
    embodiment: Literal["coco", "go2"] = option("coco", "the robot: which column of the paper's figures is shown")
    trials: int = option(20, "trials per sub-task (the paper: 20; nav static and dynamic: hazards met)", ge=1)
    subtasks: list[str] = option([], "sub-tasks to run, in order (empty: all of the task's)")
    score: Literal["person", "world"] = option("person", "who scores each trial: the person's buttons, or (fake "
                                               "robot only) the fake world's own outcome")
    results_dir: str = option("", "folder of results.json and the session's MCAP records; an existing one is "
                                  "resumed (empty: evals/<robot>-<task>)")
    wait_actor_s: float = option(30.0, "give up when no Status of the robot arrives within this long", ge=0.1)
    controls: ControlsConfig = option(ControlsConfig(), "the trial buttons: start, success, failure")

    def rules(self) -> None:
        super().rules()
        from pvp4real.common.sim.evaluate import SUBTASKS

        for name in self.subtasks:
            if name not in SUBTASKS[self.task]:
                raise ConfigError(f"subtasks: {name!r} is not a sub-task of {self.task} "
                                  f"({', '.join(SUBTASKS[self.task])})")
        if self.score == "person" and self.device == "simulated":
            raise ConfigError("device: a person scores with a gamepad, joystick or keyboard (or use --score world)")
        pad = {self.gamepad.deadman, self.gamepad.estop, self.gamepad.clear}
        js = {self.joystick.deadman, self.joystick.estop, self.joystick.clear}
        c = self.controls
        if pad & {c.gamepad_start, c.gamepad_success, c.gamepad_failure} or \
                js & {c.joystick_start, c.joystick_success, c.joystick_failure}:
            raise ConfigError("controls: a trial button is also the deadman, e-stop or clear button: pick another")
