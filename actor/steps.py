"""Step delivery (design §4.5): live to the learner while one matches, into the on-disk spool otherwise.

The control loop only enqueues encoded Steps; this thread owns the publisher and the spool, so a slow
link or a missing learner never delays a tick. Order is kept: while the spool holds anything, it is
drained (oldest first) before a new Step goes out live.

A learner that dies takes with it the Steps it had received but not yet recorded, and those sent to it
before its loss was noticed. So when the learner stops matching, the Steps sent live in the last
`RESEND_WINDOW_S` go back into the spool (in order, ahead of the new ones): the next learner gets them
again and drops the ones it already has by (episode, index). No Step is lost; none is used twice.
"""

from __future__ import annotations

import queue
import threading
import time
from collections import deque
from typing import Any

from pvp4real.actor.spool import Spool

IDLE_WAIT_S = 0.05
RESEND_WINDOW_S = 2.0
RECENT_MAX = 1024


class StepSender:
    """Owns the Step publisher and the spool; `submit` from the loop, `close` at exit."""

    def __init__(self, publisher: Any, spool: Spool) -> None:
        self.publisher = publisher
        self.spool = spool
        self.sent_live = 0
        self.spooled = 0
        self.resent = 0  # Steps sent live, then spooled again because the learner vanished
        self._recent: deque[tuple[float, bytes]] = deque(maxlen=RECENT_MAX)
        self._was_matching = False
        self._queue: queue.Queue[bytes | None] = queue.Queue()
        self._thread = threading.Thread(target=self._run, name="step-sender", daemon=True)
        self._thread.start()

    def submit(self, data: bytes) -> None:
        self._queue.put(data)

    @property
    def pending(self) -> int:
        """Steps not yet delivered: queued plus spooled."""
        return self._queue.qsize() + len(self.spool)

    def _matching(self) -> bool:
        return bool(self.publisher.matching_status.matching)

    def _run(self) -> None:
        while True:
            try:
                data = self._queue.get(timeout=IDLE_WAIT_S)
            except queue.Empty:
                data = b""
            if data is None:
                return
            self._deliver(data)

    def _deliver(self, data: bytes) -> None:
        matching = self._matching()
        if self._was_matching and not matching:
            self._respool_recent()
        self._was_matching = matching
        if matching and len(self.spool):
            self.spool.drain(self._put)
        if not data:
            return
        if matching:
            self._put(data)
            self.sent_live += 1
        else:
            self.spool.append(data)
            self.spooled += 1

    def _put(self, data: bytes) -> None:
        self.publisher.put(data)
        self._recent.append((time.monotonic(), data))

    def _respool_recent(self) -> None:
        horizon = time.monotonic() - RESEND_WINDOW_S
        for sent_at, data in self._recent:
            if sent_at >= horizon:
                self.spool.append(data)
                self.resent += 1
        self._recent.clear()

    def close(self, flush_timeout_s: float = 30.0) -> None:
        """Delivers what is queued (spooling it if no learner listens) and stops the thread."""
        self._queue.put(None)
        self._thread.join(flush_timeout_s)
