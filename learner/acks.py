"""Acknowledgement: each robot's durable watermark, published once the records it covers are on disk.

The drain thread moves a watermark when it records a Step (or a `Durable` marker) and calls `due()` after
every Step it takes: a moved watermark goes out at once when nothing else waits, else at most
MARK_EVERY_S later (one fsync for the batch), and every watermark again each MARK_REPEAT_S (a lost sample,
an actor that just came back). A returning actor also asks (`answer`).
"""

from __future__ import annotations

import time
from typing import Any

import zenoh

from pvp4real.common import topics, transport
from pvp4real.common.protocol import Message, encode
from pvp4real.common.recording import Recorder
from pvp4real.learner.delivery import RobotInbox, Watermarks

MARK_EVERY_S = 0.02  # under a steady stream, watermarks go out at least this often (batched fsync)
MARK_REPEAT_S = 1.0  # every watermark again this often (a lost one, an actor that just came back)
DURABLE = transport.StreamQoS(zenoh.Priority.DATA, zenoh.CongestionControl.DROP)


class Acknowledger:
    """Publishes watermarks on `topics.durable(policy, robot)` after an fsync of the record; answers queries."""

    def __init__(self, session: Any, policy: str, marks: Watermarks, inbox: RobotInbox, recorder: Recorder) -> None:
        self.session, self.policy, self.marks, self.inbox, self.recorder = session, policy, marks, inbox, recorder
        self._sent_at = 0.0
        self._repeated_at = 0.0

    def record_durable(self, robot: str, seq: int) -> None:
        """The watermark moves to `seq` without a new Step recorded: a `Durable` record says so (--resume)."""
        mark = encode(Message(robot=robot, t=time.monotonic(), seq=seq))
        self.recorder.write(topics.durable(self.policy, robot), "Durable", mark)
        self.marks.advance(robot, seq)

    def due(self) -> None:
        """A moved watermark goes out at once when nothing else waits, else at most MARK_EVERY_S later."""
        if not self.inbox.qsize() or time.monotonic() - self._sent_at >= MARK_EVERY_S:
            self.publish(time.monotonic() - self._repeated_at >= MARK_REPEAT_S)

    def publish(self, repeat: bool) -> None:
        """Each robot's watermark that moved (all of them when `repeat`), once the record is on disk."""
        changed = self.marks.take_changed()
        if repeat:
            changed = self.marks.snapshot()
            self._repeated_at = time.monotonic()
        if not changed:
            return
        self.recorder.sync()
        for robot, seq in changed.items():
            self.session.put(topics.durable(self.policy, robot), self._mark(robot, seq),
                             congestion_control=DURABLE.congestion, priority=DURABLE.priority)
        self._sent_at = time.monotonic()

    def answer(self, query: Any) -> None:
        wanted = str(query.key_expr).rsplit("/", 1)[-1]
        for robot, seq in self.marks.snapshot().items():
            if wanted in (topics.ANY, robot):
                query.reply(topics.durable(self.policy, robot), self._mark(robot, seq))

    @staticmethod
    def _mark(robot: str, seq: int) -> bytes:
        return encode(Message(robot=robot, t=time.monotonic(), seq=seq))
