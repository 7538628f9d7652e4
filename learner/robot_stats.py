"""Per-robot figures of the learner's report (`report()["robots"]`): a fleet's view per robot.

For each robot the learner has heard from: its Steps and transitions received, its takeover rate (over all
its non-terminal Steps, and over its last 500), the weights version its newest Step used, and its weights
lag in Steps.

Weights lag (Steps). Let v be the version robot r's newest Step says it acted with, and w the first
version this learner published after v (the smallest published version > v). The lag is the number of
r's Steps that reached the learner since w was published: Steps the robot made (or that were still in
flight) while a newer policy than theirs already existed. 0 while r's newest Step uses the newest
published version. Versions only go up at a robot, so every one of those Steps used a version < w.
Measured at the learner's arrival clock, so it includes delivery delay (at 5 Hz and 0.2 s publishing,
about 1-2 Steps when all is well). Bounds: a robot first heard after the newest publication counts from
its first Step; at most `MAX_BEHIND` publications are remembered per robot (past that the lag is a lower
bound). `weights_lag_versions` is the published counter minus v's counter (same epoch), else -1.
"""

from __future__ import annotations

import collections
import dataclasses
import threading
from typing import Any

WINDOW = 500  # Steps of the recent takeover rate (the last 500)
MAX_BEHIND = 4096  # publications remembered per robot that it has not caught up with (at 0.2 s: ~14 min)
COUNTER_MASK = (1 << 24) - 1  # Weights.version = epoch · 2^24 + counter (learner/publication.py)


@dataclasses.dataclass
class _Robot:
    steps: int = 0
    transitions: int = 0
    labelled: int = 0  # non-terminal Steps (they carry a takeover flag)
    takeovers: int = 0
    version: int = -1  # the version the newest Step used
    recent: collections.deque = dataclasses.field(default_factory=lambda: collections.deque(maxlen=WINDOW))
    # (version, this robot's Steps when it was published), for published versions above `version`
    newer: collections.deque = dataclasses.field(default_factory=lambda: collections.deque(maxlen=MAX_BEHIND))


class RobotStats:
    """Thread-safe: `step` from the drain thread, `published` from the weights thread, `report` from any."""

    def __init__(self) -> None:
        self._robots: dict[str, _Robot] = {}
        self._lock = threading.Lock()
        self.latest = -1  # newest version published

    def step(self, robot: str, version: int, intervened: bool, done: bool, transition: bool) -> None:
        """One Step taken from `robot` (after dedup), acted with weights `version`; `transition`: it made one."""
        with self._lock:
            r = self._robots.get(robot)
            if r is None:
                r = self._robots[robot] = _Robot()
                if self.latest > version:  # heard first after a newer publication: behind from this Step on
                    r.newer.append((self.latest, 0))
            r.steps += 1
            r.transitions += bool(transition)
            if not done:
                r.labelled += 1
                r.takeovers += bool(intervened)
                r.recent.append(bool(intervened))
            r.version = max(r.version, version)
            while r.newer and r.newer[0][0] <= r.version:
                r.newer.popleft()

    def published(self, version: int) -> None:
        """The learner published `version`: every robot acting with an older one is behind from now on."""
        with self._lock:
            self.latest = max(self.latest, version)
            for r in self._robots.values():
                if version > r.version:
                    r.newer.append((version, r.steps))

    def report(self) -> dict[str, dict[str, Any]]:
        with self._lock:
            return {robot: self._figures(r) for robot, r in sorted(self._robots.items())}

    def _figures(self, r: _Robot) -> dict[str, Any]:
        same_epoch = r.version >= 0 and self.latest >> 24 == r.version >> 24
        return {"steps": r.steps, "transitions": r.transitions,
                "takeover_rate": round(r.takeovers / r.labelled, 4) if r.labelled else 0.0,
                "takeover_rate_last_500": round(sum(r.recent) / len(r.recent), 4) if r.recent else 0.0,
                "weights_version": r.version,
                "weights_lag_steps": r.steps - r.newer[0][1] if r.newer else 0,
                "weights_lag_versions": (self.latest & COUNTER_MASK) - (r.version & COUNTER_MASK) if same_epoch
                else -1}
