"""`--device keyboard`: drive from the terminal the teleop runs in (no window, no extra packages).

Keys: `w`/up forward, `s`/down back, `a`/left turn left, `d`/right turn right, `q`/`e` forward
while turning left/right; holding a drive key takes over, letting go hands back to the policy.
`space` latches the e-stop, `c` clears it.

A terminal reports key presses and the auto-repeats of a held key, never a key release. So a key
counts as held for `first_repeat_s` after its press (the terminal's repeat delay, 0.25-0.7 s on
common desktops) and for `release_s` after each repeat: no repeat within that is the release. Only
the most recently pressed key repeats, so one key drives at a time. A closed input (end of file)
counts as a device gone: released.
"""

from __future__ import annotations

import math
import os
import select
import sys
import termios
import time
import tty
from collections.abc import Callable

import numpy as np

from pvp4real.teleop.config import TeleopConfig
from pvp4real.teleop.device import DeviceInput, InputDevice, register_device
from pvp4real.teleop.mapping import EstopLatch

# (linear, angular) directions of each drive key; the scales come from [keyboard]
DRIVE_KEYS: dict[str, tuple[float, float]] = {
    "w": (1, 0), "s": (-1, 0), "a": (0, 1), "d": (0, -1), "q": (1, 1), "e": (1, -1),
    "\x1b[A": (1, 0), "\x1b[B": (-1, 0), "\x1b[D": (0, 1), "\x1b[C": (0, -1),
}
ESTOP_KEYS = (" ",)
CLEAR_KEYS = ("c",)
ARROWS = ("\x1b[A", "\x1b[B", "\x1b[C", "\x1b[D")


def split_keys(text: str) -> list[str]:
    """Terminal input → keys (arrow escape sequences kept whole, letters lower-cased)."""
    keys, i = [], 0
    while i < len(text):
        if text.startswith(ARROWS, i):
            keys.append(text[i:i + 3])
            i += 3
        else:
            keys.append(text[i].lower())
            i += 1
    return keys


@register_device("keyboard")
class TerminalKeyboard(InputDevice):
    """Reads keys from a file descriptor (stdin by default; tests hand it a pipe)."""

    name = "keyboard"

    def __init__(self, cfg: TeleopConfig, session: object = None, fd: int | None = None) -> None:
        self.cfg = cfg.keyboard
        self.fd = sys.stdin.fileno() if fd is None else fd
        self.estop = EstopLatch()
        self.key = ""  # the drive key held now ("" for none)
        self.held_until = -math.inf
        self.closed_input = False
        self.partial = ""
        self.saved_tty: list | None = None
        self.on_press: Callable[[str], None] | None = None  # every key pressed (an evaluation's buttons)

    def connect(self) -> None:
        if os.isatty(self.fd):
            # cbreak: keys arrive one by one without Enter and unechoed; Ctrl-C still interrupts
            self.saved_tty = termios.tcgetattr(self.fd)
            tty.setcbreak(self.fd)

    def poll(self, timeout: float) -> DeviceInput:
        wait = max(0.0, timeout)
        if self.key:  # wake up when a held key would count as released
            wait = min(wait, max(0.0, self.held_until - time.monotonic()))
        if not self.closed_input:
            ready, _, _ = select.select([self.fd], [], [], wait)
            if ready:
                self._read()
        else:
            time.sleep(wait)
        return self.state(time.monotonic())

    def _read(self) -> None:
        try:
            data = os.read(self.fd, 1024)
        except OSError:  # EIO: the terminal went away
            data = b""
        if not data:
            self.closed_input, self.key = True, ""
            return
        text = self.partial + data.decode("utf-8", errors="ignore")
        # an arrow's escape sequence split across two reads: keep its start for the next read
        cut = 2 if text.endswith("\x1b[") else int(text.endswith("\x1b"))
        text, self.partial = text[:len(text) - cut], text[len(text) - cut:]
        for key in split_keys(text):
            self.press(key, time.monotonic())

    def press(self, key: str, now: float) -> None:
        """One key press or auto-repeat."""
        if self.on_press is not None:
            self.on_press(key)
        if key in ESTOP_KEYS:
            self.estop.press_estop()
        elif key in CLEAR_KEYS:
            self.estop.press_clear()
        elif key in DRIVE_KEYS:
            repeat = key == self.key and now < self.held_until
            self.key = key
            self.held_until = now + (self.cfg.release_s if repeat else self.cfg.first_repeat_s)

    def state(self, now: float) -> DeviceInput:
        if self.key and now >= self.held_until:
            self.key = ""
        lin, ang = DRIVE_KEYS.get(self.key, (0, 0))
        action = np.array([lin * self.cfg.linear, ang * self.cfg.angular], np.float32)
        if self.closed_input:
            return DeviceInput(False, action, self.estop.latched, connected=False, detail="keyboard input closed",
                               read_at=now)
        detail = "e-stop latched: c clears" if self.estop.latched else f"key {self.key!r}"
        return DeviceInput(bool(self.key), action, self.estop.latched, connected=True, detail=detail, read_at=now)

    def close(self) -> None:
        if self.saved_tty is not None:
            termios.tcsetattr(self.fd, termios.TCSADRAIN, self.saved_tty)
            self.saved_tty = None
