"""The learner's side of acknowledged Step delivery (docs/contracts.md): per-robot inboxes and watermarks.

`RobotInbox`: the Zenoh Step callback puts payloads into one bounded FIFO per robot (`MAX_QUEUED` Steps,
`MAX_QUEUED_BYTES`), and the drain thread takes them round robin, so one robot's flood can neither evict
nor starve another robot's Steps. A full queue drops the newest (counted): the actor still holds it in
its spool and sends it again, since the watermark does not cover it. At most `MAX_ROBOTS` robots.

`Watermarks`: per robot, the highest delivery seq made durable (recorded and flushed) with every seq
before it. Steps of one robot are taken in seq order only (go-back-N): `seq == W + 1` is next; a lower seq
is a duplicate (a re-send) unless its (episode, index) is new to the learner, which only happens when the
actor lost its spool folder and numbers from 1 again (then the watermark restarts there: counted as a
reset); a higher seq is ahead of a missing one and is dropped (counted), the actor re-sends in order.
A robot never seen before starts at whatever seq comes first (the oldest its spool holds).
"""

from __future__ import annotations

import threading
from collections import deque
from typing import Literal

MAX_QUEUED = 512  # Steps per robot; more than the actor's send window (actor.steps.WINDOW)
MAX_QUEUED_BYTES = 256 << 20
MAX_ROBOTS = 256

Verdict = Literal["new", "duplicate", "covered", "ahead", "reset"]


class RobotInbox:
    """Bounded per-robot FIFOs filled by a Zenoh callback (never blocks) and drained round robin."""

    def __init__(self, max_queued: int = MAX_QUEUED, max_bytes: int = MAX_QUEUED_BYTES,
                 max_robots: int = MAX_ROBOTS) -> None:
        self.max_queued, self.max_bytes, self.max_robots = max_queued, max_bytes, max_robots
        self._queues: dict[str, deque[tuple[str, bytes, float]]] = {}
        self._bytes: dict[str, int] = {}
        self._order: deque[str] = deque()  # robots with something queued, in turn
        self._cond = threading.Condition()
        self._closed = False
        self.dropped: dict[str, int] = {}  # robot -> Steps dropped because its queue was full
        self.dropped_robots = 0  # Steps of robots beyond MAX_ROBOTS

    def put(self, robot: str, key: str, data: bytes, stamp: float) -> bool:
        with self._cond:
            q = self._queues.get(robot)
            if q is None:
                if len(self._queues) >= self.max_robots:
                    self.dropped_robots += 1
                    return False
                q = self._queues[robot] = deque()
                self._bytes[robot] = 0
            if len(q) >= self.max_queued or self._bytes[robot] + len(data) > self.max_bytes:
                self.dropped[robot] = self.dropped.get(robot, 0) + 1
                return False
            if not q:
                self._order.append(robot)
            q.append((key, data, stamp))
            self._bytes[robot] += len(data)
            self._cond.notify()
            return True

    def get(self, timeout: float) -> tuple[str, str, bytes, float] | None:
        """The next (robot, key, payload, arrival stamp), one robot after the other; None on timeout or close."""
        with self._cond:
            if not self._order and not self._closed:
                self._cond.wait(timeout)
            if not self._order:
                return None
            robot = self._order.popleft()
            q = self._queues[robot]
            key, data, stamp = q.popleft()
            self._bytes[robot] -= len(data)
            if q:
                self._order.append(robot)
            return robot, key, data, stamp

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        return self._closed

    def qsize(self) -> int:
        with self._cond:
            return sum(len(q) for q in self._queues.values())

    def sizes(self) -> dict[str, int]:
        with self._cond:
            return {r: len(q) for r, q in self._queues.items()}


class Watermarks:
    """Per-robot durable watermarks; `classify` decides, `advance` moves one once its Step is durable."""

    def __init__(self) -> None:
        self._marks: dict[str, int] = {}
        self._lock = threading.Lock()
        self.changed: set[str] = set()  # robots whose watermark moved since the last `take_changed`
        self.ahead: dict[str, int] = {}
        self.resets: dict[str, int] = {}

    def get(self, robot: str) -> int | None:
        with self._lock:
            return self._marks.get(robot)

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._marks)

    def classify(self, robot: str, seq: int, known: bool) -> Verdict:
        """What to do with a Step of `robot` numbered `seq`; `known`: the learner already has its (episode, index).

        new / reset: record it, then `advance`; covered: a Step already held, but next in seq: `advance`
        (after a durable marker) without recording; duplicate / ahead: drop."""
        mark = self.get(robot)
        if mark is None or seq == mark + 1:
            return "covered" if known else "new"
        if seq <= mark:
            if known:
                return "duplicate"
            self.resets[robot] = self.resets.get(robot, 0) + 1
            return "reset"
        self.ahead[robot] = self.ahead.get(robot, 0) + 1
        return "ahead"

    def advance(self, robot: str, seq: int) -> None:
        with self._lock:
            if self._marks.get(robot) != seq:
                self._marks[robot] = seq
                self.changed.add(robot)

    def forget(self) -> None:
        """Every robot's next Step is taken as its first again (records lost to damage: the marks may be low)."""
        with self._lock:
            self._marks.clear()
            self.changed.clear()

    def take_changed(self) -> dict[str, int]:
        with self._lock:
            changed = {r: self._marks[r] for r in self.changed}
            self.changed.clear()
            return changed
