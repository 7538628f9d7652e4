"""Rate-limited logging: a failure that repeats is logged once in full, then counted.

`RateLimitedLog(logger, every_s)`: the first occurrence of a failure (`key`) is logged as given; later
ones within `every_s` are only counted, and the next occurrence after that writes one summary line
("... again N times in the last S s") and opens a new window. So one failure repeating for T seconds
writes at most 1 + T / `every_s` lines (60 s at the default 5 s: 13), whatever its rate. `flush()`
writes the pending summaries (a process about to exit, a failure that stopped).

`failure_key(exc)` names an exception by its type and the line that raised it, so the same failure
with a changing message (an offset, a count) is still one key.
"""

from __future__ import annotations

import logging
import threading
import time
import traceback
from collections.abc import Hashable

EVERY_S = 5.0
MAX_KEYS = 256  # distinct failures remembered; the oldest is forgotten past it (logged in full again)


class _Window:
    __slots__ = ("opened", "suppressed", "total")

    def __init__(self, now: float) -> None:
        self.opened, self.suppressed, self.total = now, 0, 1


class RateLimitedLog:
    """Logs each distinct failure once per `every_s`, counting the repeats in between; thread-safe."""

    def __init__(self, logger: logging.Logger, every_s: float = EVERY_S) -> None:
        self.logger, self.every_s = logger, every_s
        self._windows: dict[Hashable, _Window] = {}
        self._lock = threading.Lock()
        self.suppressed = 0  # occurrences counted, not logged (all keys)

    def log(self, level: int, key: Hashable, msg: str, *args: object, exc_info: bool = False) -> bool:
        """Logs `msg % args` if `key` is new or its window has passed; returns whether it wrote a line."""
        now = time.monotonic()
        with self._lock:
            window = self._windows.get(key)
            if window is None:
                self._remember(key, now)
            else:
                window.total += 1
                if now - window.opened < self.every_s:
                    window.suppressed += 1
                    self.suppressed += 1
                    return False
                repeats, span = window.suppressed, now - window.opened
                window.opened, window.suppressed = now, 0
        if window is not None and repeats:
            self.logger.log(level, msg + " (again %d times in the last %.0f s; %d in all)", *args, repeats, span,
                            window.total)
        else:
            self.logger.log(level, msg, *args, exc_info=exc_info)
        return True

    def warning(self, key: Hashable, msg: str, *args: object) -> bool:
        return self.log(logging.WARNING, key, msg, *args)

    def error(self, key: Hashable, msg: str, *args: object, exc_info: bool = False) -> bool:
        return self.log(logging.ERROR, key, msg, *args, exc_info=exc_info)

    def exception(self, exc: BaseException, msg: str, *args: object) -> bool:
        """An unexpected exception: its traceback the first time, then one summary line per window."""
        return self.log(logging.ERROR, failure_key(exc), msg + ": %s: %s", *args, type(exc).__name__, exc,
                        exc_info=True)

    def count(self, key: Hashable) -> int:
        """How often `key` occurred (logged or counted); 0 if never or forgotten."""
        with self._lock:
            window = self._windows.get(key)
            return window.total if window is not None else 0

    def flush(self) -> None:
        """Writes one summary line for every failure with repeats not yet reported."""
        with self._lock:
            pending = [(key, w.suppressed, w.total) for key, w in self._windows.items() if w.suppressed]
            for key, *_ in pending:
                self._windows[key].suppressed = 0
        for key, repeats, total in pending:
            self.logger.warning("%s: again %d times (%d in all)", _describe(key), repeats, total)

    def _remember(self, key: Hashable, now: float) -> None:
        if len(self._windows) >= MAX_KEYS:
            del self._windows[next(iter(self._windows))]
        self._windows[key] = _Window(now)


def failure_key(exc: BaseException) -> tuple[str, str, int]:
    """(exception type, file, line) of where it was raised: one key for one failure, whatever its message."""
    frames = traceback.extract_tb(exc.__traceback__) if exc.__traceback__ is not None else []
    where = frames[-1] if frames else None
    return (type(exc).__name__, where.filename if where else "", where.lineno or 0 if where else 0)


def _describe(key: Hashable) -> str:
    if isinstance(key, tuple) and len(key) == 3:
        return f"{key[0]} at {key[1]}:{key[2]}"
    return str(key)
