"""From raw pad controls to what the person wants: deadman, stick shaping, the e-stop latch.

Shared by the SDL gamepad and the Linux joystick devices, which differ only in how controls are
named (SDL names vs kernel numbers). Sticks are normalised to [-1, 1] before they get here.

Shaping of one axis: invert if asked, zero inside the deadzone, rescale the rest so it starts from 0
at the deadzone's edge (no jump), apply the expo curve `(1 - e)·m + e·m³` (finer control near the
centre, full range kept), multiply by the scale.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Hashable
from dataclasses import dataclass

import numpy as np

from pvp4real.teleop.config import GamepadConfig
from pvp4real.teleop.device import DeviceInput


def shape_axis(x: float, deadzone: float, expo: float, scale: float, invert: bool = False) -> float:
    """One stick axis in [-1, 1] → the action component (see the module doc)."""
    x = -x if invert else x
    magnitude = min(abs(x), 1.0)
    if not math.isfinite(x) or magnitude <= deadzone:
        return 0.0
    m = (magnitude - deadzone) / (1.0 - deadzone)
    m = (1.0 - expo) * m + expo * m**3
    return math.copysign(m * scale, x)


@dataclass(frozen=True)
class Bindings:
    """Which control does what, in the device's own names (SDL strings or kernel numbers)."""

    deadman: Hashable
    estop: Hashable
    clear: Hashable
    linear_axis: Hashable
    angular_axis: Hashable


class EstopLatch:
    """Set by the e-stop control, cleared only by the clear control; survives unplugging the device."""

    def __init__(self) -> None:
        self.latched = False

    def press_estop(self) -> None:
        self.latched = True

    def press_clear(self) -> None:
        self.latched = False


class PadMapper:
    """Holds a pad's button and axis state and turns it into a DeviceInput."""

    def __init__(self, cfg: GamepadConfig, bindings: Bindings) -> None:
        self.cfg, self.bindings = cfg, bindings
        self.estop = EstopLatch()
        self.buttons: dict[Hashable, bool] = {}
        self.axes: dict[Hashable, float] = {}
        self.connected = False
        self.why = "no device yet"
        self.last_event = -math.inf
        self.on_press: Callable[[Hashable], None] | None = None  # every button press (an evaluation's buttons)

    def plugged(self, detail: str = "") -> None:
        """The device is (again) there: its controls start from rest until it reports them."""
        self.buttons.clear()
        self.axes.clear()
        self.connected, self.why = True, detail
        self.last_event = time.monotonic()

    def unplugged(self, why: str) -> None:
        self.buttons.clear()
        self.axes.clear()
        self.connected, self.why = False, why

    def button(self, control: Hashable, pressed: bool) -> None:
        self.last_event = time.monotonic()
        was = self.buttons.get(control, False)
        self.buttons[control] = pressed
        if pressed and not was:
            if self.on_press is not None:
                self.on_press(control)
            if control == self.bindings.estop:
                self.estop.press_estop()
            elif control == self.bindings.clear:
                self.estop.press_clear()

    def axis(self, control: Hashable, value: float) -> None:
        self.last_event = time.monotonic()
        self.axes[control] = float(np.clip(value, -1.0, 1.0))

    def action(self) -> np.ndarray:
        cfg, b = self.cfg, self.bindings
        lin = shape_axis(self.axes.get(b.linear_axis, 0.0), cfg.deadzone, cfg.expo, cfg.linear_scale, cfg.invert_linear)
        ang = shape_axis(self.axes.get(b.angular_axis, 0.0), cfg.deadzone, cfg.expo, cfg.angular_scale,
                         cfg.invert_angular)
        return np.array([lin, ang], np.float32)

    def silent_for(self, now: float) -> float:
        return now - self.last_event

    def state(self, now: float | None = None) -> DeviceInput:
        """The person's intent now: released when unplugged or silent longer than `silent_s`."""
        now = time.monotonic() if now is None else now
        connected, why = self.connected, self.why
        if connected and self.cfg.silent_s > 0 and self.silent_for(now) > self.cfg.silent_s:
            connected, why = False, f"silent for {self.silent_for(now):.1f} s"
        engaged = connected and self.buttons.get(self.bindings.deadman, False)
        detail = why if not connected else self.raw_detail()
        if self.estop.latched:
            detail = f"e-stop latched: {self.bindings.clear} clears" + ("" if connected else f"; {why}")
        return DeviceInput(engaged=engaged, action=self.action(), estop=self.estop.latched,
                           connected=connected, detail=detail)

    def raw_detail(self) -> str:
        b = self.bindings
        name = f"{self.why}: " if self.why else ""  # the pad's name once plugged
        return (f"{name}raw lin {self.axes.get(b.linear_axis, 0.0):+.2f} ang {self.axes.get(b.angular_axis, 0.0):+.2f}"
                f" deadman {'down' if self.buttons.get(b.deadman) else 'up'}")
