"""Which robots have an actor alive, for the teleop's display: a wrong `--robot` is said, not guessed at.

Watches every actor's liveliness token (`pvp4real/robot/*/alive/actor`): a teleop whose robot id has no
actor shows "no actor for robot0 (actors alive: r0)" instead of waiting for a Status that never comes.
"""

from __future__ import annotations

import time
from typing import Any

from pvp4real.common import topics, transport

SETTLE_S = 1.0


class ActorWatch:
    """The robot ids with an actor alive now (their liveliness tokens, including those declared before us)."""

    def __init__(self, session: Any, settle_s: float = SETTLE_S) -> None:
        self.watch = transport.LivelinessWatch(session, topics.robot_alive(topics.ANY, "actor"))
        self.settle_at = time.monotonic() + settle_s

    def robots(self) -> list[str] | None:
        """The ids alive; None in the first `settle_s` (the tokens declared before us are still arriving)."""
        alive = sorted(r for r in (topics.robot_of(key) for key in self.watch.alive()) if r is not None)
        return alive if alive or time.monotonic() >= self.settle_at else None

    def close(self) -> None:
        self.watch.close()


def presence_text(robot: str, alive: list[str] | None) -> str:
    """"" when `robot` has an actor (or nothing is watched), else what is wrong and which ids are alive."""
    if alive is None or robot in alive:
        return ""
    if not alive:
        return f"no actor alive: is robot {robot}'s actor started and on this network?"
    return f"no actor for {robot} (actors alive: {', '.join(alive)}): check --robot"
