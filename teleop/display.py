"""The person's terminal display: one line, refreshed in place (plain ANSI, no curses).

At 80 columns (what matters first; the rest is dropped to fit):

    YOU | coco1: human | takeover 18% | step 340 | policy v12 | status 0.2 s ago

A wider terminal also shows the sticks, what is being sent, the robot's control rate and
the link's delay above the best seen (no clock comparison needed). Your side: `policy` (the robot drives
itself), `YOU` (deadman held), `STOPPED` (e-stop latched, press clear), `RELEASED` (the device is unplugged
or silent: your takeover does not count). A robot id with no actor alive says so, with the ids that are.
"""

from __future__ import annotations

import math
import shutil
import sys
import typing
from typing import Any, TextIO

from pvp4real.common.protocol import Takeover, weights_label
from pvp4real.teleop.config import TeleopConfig
from pvp4real.teleop.device import DeviceInput
from pvp4real.teleop.peers import presence_text

CLEAR_LINE = "\r\x1b[2K"
STATUS_STALE_S = 2.0
WIDE = 120  # from this width on, the robot's mode is said in full words
SEP = " | "
ROBOT_MODES = {"agent": "policy", "human": "human", "stopped": "STOPPED"}
ROBOT_MODES_WIDE = {"agent": "policy driving", "human": "human driving", "stopped": "STOPPED"}


class Part(typing.NamedTuple):
    """One piece of the line: `drop` 0 always stays (higher numbers are dropped first to fit); `tail` is
    cut, then left out, before anything is dropped."""

    drop: int
    head: str
    tail: str = ""
    keep: int = 0  # at least this much of the tail counts when deciding what to drop


def mode_of(state: DeviceInput) -> str:
    """What the person's side is doing: stopped beats released beats you beats policy."""
    if state.estop:
        return "STOPPED"
    if not state.connected:
        return "RELEASED"
    return "YOU" if state.engaged else "policy"


def sent_text(takeover: Takeover | None) -> str:
    if takeover is None or not (takeover.engaged or takeover.estop):
        return "sending release"
    return "sending e-stop" if takeover.estop else "sending takeover"


def policy_text(status: Any) -> str:
    """Which policy drives: a saved one frozen (its hash), or the version in use and whether it learns."""
    if status.frozen:
        return f"policy frozen {status.policy_hash[:8]}"
    if status.weights_version < 0:
        return "no weights yet"
    if status.policy_source in ("", "learner"):  # a learner's weights: learning is the normal case
        return f"policy {weights_label(status.weights_version)}"
    return f"policy {weights_label(status.weights_version)} from {status.policy_hash[:8]} learning"


def robot_parts(robot_id: str, robot: Any, presence: str, wide: bool) -> list[Part]:
    """The robot's side: its mode, takeover rate and step count stay; version and rate go first."""
    status = robot.status
    if presence:
        return [Part(0, presence)]
    if status is None:
        return [Part(0, f"{robot_id}: no status yet")]
    mode = (ROBOT_MODES_WIDE if wide else ROBOT_MODES).get(status.mode, status.mode)
    why = f" ({status.reason})" if status.reason and status.mode == "stopped" else ""
    version = policy_text(status)
    warned = bool(status.warning)  # a warning the person must read goes before the step count and the link
    parts = [Part(0, f"{robot_id}: {mode}", why), Part(0, f"takeover {100 * status.takeover_rate:.0f}%"),
             Part(3 if warned else 0, f"step {status.steps}"), Part(6, version), Part(8, f"{status.tick_hz:.1f} Hz")]
    if warned:
        parts.insert(1, Part(0, "warning:", f" {status.warning}", keep=min(len(status.warning) + 1, 32)))
    return parts


def link_parts(robot: Any, now: float) -> list[Part]:
    """How long ago Status came, and its delay above the best seen (plain words, no clock comparison)."""
    age = robot.age(now)
    if not math.isfinite(age):
        return []
    if age > STATUS_STALE_S:
        return [Part(0, f"NO STATUS for {age:.0f} s")]
    warned = robot.status is not None and bool(robot.status.warning)
    return [Part(2 if warned else 0, f"status {age:.1f} s ago"), Part(9, f"link delay +{1000 * robot.jitter_s:.0f} ms")]


def fit(parts: list[Part], width: int) -> str:
    """The line at most `width` long: the parts that must stay, then the most important others that fit (in
    their places); the tails are cut to what is left."""
    def needs(chosen: list[int]) -> int:
        return len(SEP.join(parts[i].head for i in chosen)) + sum(parts[i].keep for i in chosen)

    chosen = [i for i, p in enumerate(parts) if p.drop == 0]
    for i in sorted((i for i, p in enumerate(parts) if p.drop), key=lambda i: parts[i].drop):
        if needs(sorted([*chosen, i])) <= width:  # the most important optional parts that still fit
            chosen = sorted([*chosen, i])
    kept = [parts[i] for i in chosen]
    spare = width - len(SEP.join(p.head for p in kept))
    texts = []
    for part in kept:
        tail = part.tail if len(part.tail) <= spare else (part.tail[:spare - 3] + "..." if spare >= 12 else "")
        spare -= len(tail)
        texts.append(part.head + tail)
    line = SEP.join(texts)
    return line if len(line) <= width else line[:max(width - 3, 0)] + "..."


def render(state: DeviceInput, takeover: Takeover | None, robot: Any, now: float, width: int = 200,
           robot_id: str = "robot", presence: str = "") -> str:
    """The one status line, at most `width` characters."""
    lin, ang = float(state.action[0]), float(state.action[1])
    mode = mode_of(state)
    why = f" ({state.detail})" if state.detail and mode in ("RELEASED", "STOPPED") else ""
    parts = [Part(0, mode, why), Part(7, sent_text(takeover)), Part(5, f"lin {lin:+.2f} ang {ang:+.2f}"),
             *robot_parts(robot_id, robot, presence, width >= WIDE), *link_parts(robot, now)]
    return fit(parts, width)


class TerminalDisplay:
    """Rewrites one terminal line in place; on a mode change the old line is kept in the scrollback.

    Not a terminal (a log file, a pipe): one full line per change of mode or of the robot's presence.
    With `session`, it watches which robots have an actor alive (`peers.ActorWatch`)."""

    def __init__(self, cfg: TeleopConfig, out: TextIO | None = None, session: Any = None,
                 actors: Any = None) -> None:
        from pvp4real.teleop.peers import ActorWatch

        self.out = out or sys.stderr
        self.cfg = cfg
        self.last_key: tuple[str, str] | None = None
        self.tty = self.out.isatty()
        self.actors = actors if actors is not None else (ActorWatch(session) if session is not None else None)
        self._own_actors = actors is None and self.actors is not None

    def presence(self) -> str:
        return presence_text(self.cfg.robot, self.actors.robots() if self.actors is not None else None)

    def update(self, state: DeviceInput, takeover: Takeover | None, robot: Any, now: float) -> None:
        presence = self.presence()
        key = (mode_of(state), presence)
        changed, had_line = key != self.last_key, self.last_key is not None
        self.last_key = key
        if self.tty:
            width = shutil.get_terminal_size().columns - 1  # a wrapped line cannot be redrawn in place
            line = render(state, takeover, robot, now, width, self.cfg.robot, presence)
            self.out.write(("\n" if changed and had_line else "") + CLEAR_LINE + line)
        elif changed:
            self.out.write(render(state, takeover, robot, now, 200, self.cfg.robot, presence) + "\n")
        self.out.flush()

    def close(self) -> None:
        if self._own_actors:
            self.actors.close()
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
