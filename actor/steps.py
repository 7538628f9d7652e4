"""Step delivery (design §4.5): live to the learner while one matches, into the on-disk spool otherwise.

The control loop only enqueues encoded Steps; this thread owns the publisher and the spool, so a slow
link or a missing learner never delays a tick. Order is kept: while the spool holds anything, it is
drained (oldest first) before a new Step goes out live, and each Step leaves exactly once.
"""

from __future__ import annotations

import queue
import threading
from typing import Any

from pvp4real.actor.spool import Spool

IDLE_WAIT_S = 0.05


class StepSender:
    """Owns the Step publisher and the spool; `submit` from the loop, `close` at exit."""

    def __init__(self, publisher: Any, spool: Spool) -> None:
        self.publisher = publisher
        self.spool = spool
        self.sent_live = 0
        self.spooled = 0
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
        if matching and len(self.spool):
            self.spool.drain(self.publisher.put)
        if not data:
            return
        if matching:
            self.publisher.put(data)
            self.sent_live += 1
        else:
            self.spool.append(data)
            self.spooled += 1

    def close(self, flush_timeout_s: float = 30.0) -> None:
        """Delivers what is queued (spooling it if no learner listens) and stops the thread."""
        self._queue.put(None)
        self._thread.join(flush_timeout_s)
