"""The paced learner's Trained marks: per robot, the highest Step seq whose transitions are all trained.

A Step's transition (from its predecessor to it) is built by `Ingest` when the Step is taken; a Step that
starts an episode or a run after a gap builds none, and a terminal Step closes its episode's last one. So
once a Step is taken, every transition it and all Steps before it will ever build exists. The drain thread
notes, after each Step of a robot, that robot's durable watermark W (all its Steps numbered <= W are
recorded and taken) beside `made`, the transitions built so far (all robots). Once the training thread has
fed `made` transitions and made the updates they are owed, every transition of Steps <= W is trained: W is
the robot's Trained seq. The count is over all robots, so a mark may wait for another robot's earlier
transitions (trained first anyway: the ready queue is first in, first out), never the other way round.
"""

from __future__ import annotations

import collections
import threading
import time
from typing import Any

from pvp4real.common import topics
from pvp4real.common.protocol import Trained, encode
from pvp4real.learner.acks import DURABLE

TRAINED_REPEAT_S = 1.0  # each robot's newest mark again this often (a lost sample, a late actor)
MAX_PENDING = 10_000  # notes kept per robot; the oldest go first (a later note covers an earlier one)


class TrainedMarks:
    """Drain thread: `taken(robot, watermark, made)`; training thread: `trained(fed)` → the marks that moved."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._pending: dict[str, collections.deque[tuple[int, int]]] = {}
        self._marks: dict[str, int] = {}

    def taken(self, robot: str, watermark: int, made: int) -> None:
        """Every Step of `robot` numbered <= `watermark` is taken; their transitions are among the first `made`."""
        with self._lock:
            self._pending.setdefault(robot, collections.deque(maxlen=MAX_PENDING)).append((watermark, made))

    def trained(self, fed: int) -> dict[str, int]:
        """The robots whose Trained seq moved now that the first `fed` transitions are trained, and their seqs."""
        moved: dict[str, int] = {}
        with self._lock:
            for robot, notes in self._pending.items():
                while notes and notes[0][1] <= fed:
                    seq = notes.popleft()[0]
                    if self._marks.get(robot) != seq:  # a lower seq too: the robot numbers from 1 again
                        self._marks[robot] = moved[robot] = seq
        return moved

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._marks)


class TrainedBroadcast:
    """The weights thread's side: each new mark once its weights are out, every robot's newest one again each
    TRAINED_REPEAT_S, and the newest to a query. A free-running learner queues none, so it sends none."""

    def __init__(self, session: Any, policy: str) -> None:
        self.session, self.policy = session, policy
        self._last: dict[str, Trained] = {}  # each robot's newest mark published
        self._repeated_at = 0.0

    def send(self, marks: dict[str, Trained]) -> None:
        self._last.update(marks)
        if time.monotonic() - self._repeated_at >= TRAINED_REPEAT_S:
            marks, self._repeated_at = dict(self._last), time.monotonic()
        for robot, mark in marks.items():
            self.session.put(topics.trained(self.policy, robot), encode(mark),
                             congestion_control=DURABLE.congestion, priority=DURABLE.priority)

    def answer(self, query: Any) -> None:
        wanted = str(query.key_expr).rsplit("/", 1)[-1]
        for robot, mark in list(self._last.items()):
            if wanted in (topics.ANY, robot):
                query.reply(topics.trained(self.policy, robot), encode(mark))
