"""Zenoh-side inputs of the actor: "newest wins" mailboxes filled by callbacks that never block.

A callback only stores the payload bytes and sets an event; a thread of ours decodes and acts. A
decoder error is counted per key and logged (at most once a second per key), never raised.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from typing import Any

import zenoh

log = logging.getLogger("pvp4real.actor")
HISTORY = 20_000  # samples kept of each timing series (a robot runs for days)


def history() -> collections.deque:
    """A bounded series of timings (engage latency, jitter, ...)."""
    return collections.deque(maxlen=HISTORY)


class Latest:
    """Holds the newest payload of one subscription; `take(timeout)` waits for one and empties the box."""

    def __init__(self) -> None:
        self._data: bytes | None = None
        self._lock = threading.Lock()
        self._event = threading.Event()
        self.received = 0

    def __call__(self, sample: zenoh.Sample) -> None:  # the Zenoh callback: store and signal, nothing more
        data = sample.payload.to_bytes()
        with self._lock:
            self._data = data
            self.received += 1
        self._event.set()

    def put(self, data: bytes) -> None:
        with self._lock:
            self._data = data
        self._event.set()

    def take(self, timeout: float) -> bytes | None:
        if not self._event.wait(timeout):
            return None
        with self._lock:
            data, self._data = self._data, None
            self._event.clear()
        return data


class BadMessages:
    """Counts malformed messages per stream and logs why, rate-limited."""

    def __init__(self, logger: logging.Logger = log, every_s: float = 1.0) -> None:
        self.counts: collections.Counter[str] = collections.Counter()
        self._last_log: dict[str, float] = {}
        self._logger = logger
        self._every_s = every_s
        self._lock = threading.Lock()

    def add(self, stream: str, reason: Any) -> None:
        now = time.monotonic()
        with self._lock:
            self.counts[stream] += 1
            due = now - self._last_log.get(stream, -1e9) >= self._every_s
            if due:
                self._last_log[stream] = now
        if due:
            self._logger.warning("dropped a malformed %s message (%d so far): %s", stream, self.counts[stream], reason)
