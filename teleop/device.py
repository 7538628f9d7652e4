"""The input-device interface: what the person (or the simulated human) wants, sampled on demand.

Devices register by name and are chosen by `TeleopConfig.device`; the simulated human registers
exactly like a gamepad. `poll(timeout)` returns as soon as an input event arrives (so an engage is
published at once, not at the next resend) or when `timeout` passes.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from pvp4real.teleop.config import TeleopConfig


class DeviceUnavailableError(RuntimeError):
    """The device cannot start here (missing extra, no such device); the message says which."""


@dataclass
class DeviceInput:
    """The device's state now: the deadman (engaged), the person's action, the e-stop latch."""

    engaged: bool = False
    action: np.ndarray = field(default_factory=lambda: np.zeros(2, np.float32))
    estop: bool = False
    connected: bool = True
    detail: str = ""  # for the display: raw stick values, why disconnected, ...
    sim_seq: int = -1  # the SimState seq this state answers (the simulated human); -1 from a person's device
    read_at: float = field(default_factory=time.monotonic)  # when the device was read (this process's monotonic clock)


class InputDevice(ABC):
    """An input device as the teleop client sees it."""

    name: ClassVar[str] = ""

    @abstractmethod
    def connect(self) -> None:
        """Opens the device; raises DeviceUnavailableError with a clear reason."""

    @abstractmethod
    def poll(self, timeout: float) -> DeviceInput:
        """Waits up to `timeout` s for an input event, then returns the current state.

        `read_at` is when the device was last read (its events drained, its state confirmed): the Takeover's
        `t`. A device that is unplugged or silent reports `connected=False` and `engaged=False`."""

    def close(self) -> None:  # noqa: B027 - most devices hold nothing to release
        """Releases the device."""


DeviceFactory = Callable[[TeleopConfig, Any], InputDevice]
DEVICES: dict[str, DeviceFactory] = {}


def register_device(name: str) -> Callable[[DeviceFactory], DeviceFactory]:
    """Class decorator: `@register_device("gamepad")` makes it selectable with `--device gamepad`."""

    def add(factory: DeviceFactory) -> DeviceFactory:
        DEVICES[name] = factory
        return factory

    return add


def make_device(cfg: TeleopConfig, session: Any = None) -> InputDevice:
    """The device named by `cfg.device` (the simulated human gets the teleop's Zenoh session)."""
    if cfg.device not in DEVICES:
        raise DeviceUnavailableError(f"device {cfg.device!r}: unknown (known: {', '.join(sorted(DEVICES)) or 'none'})")
    return DEVICES[cfg.device](cfg, session)
