"""The paced learner's Trained marks (issue 13): per robot, the highest Step seq whose transitions are all trained.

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
