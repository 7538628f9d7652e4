"""The robot-driver interface: a driver reads sensors, takes velocity commands and can stop.

A driver is split in two (docs/contracts.md, "The safety path"): its sensor side is this class, in the actor; its
command side is built in the guard process from `command_spec()` (`actor/commanders.py`), and only the guard
drives the robot. `send_velocity` / `stop` here remain for the actor's own last word (the guard died: stop).

Drivers register by name and are chosen by `ActorConfig.driver`; the fake robot registers exactly
like a real one. A driver whose hardware or optional extra is missing raises `DriverUnavailableError`
from `connect()` with a message naming what is missing (the actor prints it, no traceback).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from pvp4real.actor.config import ActorConfig

Frame = dict[str, np.ndarray]  # "rgb" uint8 HxWx3, "depth" float32 HxW metres, and/or "box" float32[5]


class DriverUnavailableError(RuntimeError):
    """The driver cannot start here (missing extra, device or connection); the message says which."""


@dataclass(frozen=True)
class VelocityLimits:
    """What [-1, 1] maps to on this robot."""

    linear_mps: float
    angular_rps: float

    def to_velocity(self, action: np.ndarray) -> tuple[float, float]:
        a = np.clip(action, -1.0, 1.0)
        return float(a[0]) * self.linear_mps, float(a[1]) * self.angular_rps


class RobotDriver(ABC):
    """A robot as the actor sees it: a handful of methods, called from the control loop's thread."""

    name: ClassVar[str] = ""
    limits: VelocityLimits

    @abstractmethod
    def connect(self) -> None:
        """Opens the hardware or connection; raises DriverUnavailableError with a clear reason."""

    @abstractmethod
    def read(self) -> Frame:
        """The newest sensor frame (never blocks longer than a fraction of a tick)."""

    @abstractmethod
    def send_velocity(self, linear_mps: float, angular_rps: float) -> None:
        """Commands a velocity; the robot keeps it until the next command or stop()."""

    def command_spec(self) -> Any:
        """What the guard builds this driver's command side from (`commanders.CommandSpec`)."""
        raise DriverUnavailableError(f"driver {self.name!r}: no command side for the guard (command_spec)")

    def stop(self) -> None:
        """Zero velocity now (the safe state)."""
        self.send_velocity(0.0, 0.0)

    def velocity(self, action: np.ndarray) -> tuple[float, float]:
        """A normalised action in [-1, 1]² as (linear m/s, angular rad/s) for this robot."""
        return self.limits.to_velocity(action)

    def episode_outcome(self) -> str | None:
        """Why the current episode ended (None while it runs); only a simulated robot ends episodes."""
        return None

    def start_episode(self) -> None:  # noqa: B027 - a real robot has no episodes to reset
        """Begins a new episode (the fake robot resets its world; the next read() is its first frame)."""

    def on_policy_action(self, a_n: np.ndarray, episode: str, index: int) -> None:  # noqa: B027
        """Called each tick with the policy's action (the fake robot publishes SimState for the simulated human)."""

    def close(self) -> None:
        """Stops the robot and releases the hardware."""
        self.stop()


DriverFactory = Callable[[ActorConfig, Any], RobotDriver]
DRIVERS: dict[str, DriverFactory] = {}


def register_driver(name: str) -> Callable[[DriverFactory], DriverFactory]:
    """Class decorator: `@register_driver("fake")` makes it selectable with `--driver fake`."""

    def add(factory: DriverFactory) -> DriverFactory:
        DRIVERS[name] = factory
        return factory

    return add


def make_driver(cfg: ActorConfig, session: Any = None) -> RobotDriver:
    """The driver named by `cfg.driver` (drivers that talk over Zenoh get the actor's session)."""
    if cfg.driver not in DRIVERS:
        raise DriverUnavailableError(f"driver {cfg.driver!r}: unknown (known: {', '.join(sorted(DRIVERS)) or 'none'})")
    return DRIVERS[cfg.driver](cfg, session)
