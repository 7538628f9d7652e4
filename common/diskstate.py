"""Disk trouble as a state, not a crash loop: a full disk (ENOSPC, EDQUOT) or a read-only folder (EROFS).

`DiskState(logger, folder, consequence)`: `failed(exc)` takes an OSError; disk trouble turns the state on
(said in one line the first time: which folder, why, what it costs) and returns True; any other error
returns False (the caller raises it). `ok()` after a write that worked ends the trouble (one line again), but
only with hysteresis: no write has failed for `settle_s` and the folder has `headroom_bytes` free. A disk
with a page to spare lets a small write through between failures; without hysteresis each such write would
end the trouble and the next failure begin it again, two lines a Step. So a disk that stays full (less than
the headroom free) writes two lines however long it lasts, and any trouble, however it flaps, at most two
lines per `settle_s`. `due()` says whether a write should be tried: always unless the last write failed,
else once per `retry_s`.
"""

from __future__ import annotations

import errno
import logging
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path

TROUBLE = (errno.ENOSPC, errno.EDQUOT, errno.EROFS)
RETRY_S = 1.0
SETTLE_S = 5.0  # trouble ends only after this long without a failed write
HEADROOM_BYTES = 16 << 20  # and only with this much free: a few checkpoint sets (about 4 MB each for follow)


class DiskState:
    """Whether writes to one folder work; thread-safe."""

    def __init__(self, logger: logging.Logger, folder: str | Path, consequence: str, retry_s: float = RETRY_S,
                 settle_s: float = SETTLE_S, headroom_bytes: int = HEADROOM_BYTES,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.logger, self.folder, self.consequence, self.retry_s = logger, Path(folder), consequence, retry_s
        self.settle_s, self.headroom_bytes, self.clock = settle_s, headroom_bytes, clock
        self.trouble = ""  # the reason while writes fail ("" when they work)
        self.errors = 0  # writes that failed for lack of space or a read-only folder
        self.episodes = 0  # times the trouble began
        self._failed_at = -float("inf")
        self._lock = threading.Lock()

    def failed(self, exc: BaseException) -> bool:
        """True if `exc` is disk trouble (the state is then on); False for anything else."""
        if not isinstance(exc, OSError) or exc.errno not in TROUBLE:
            return False
        with self._lock:
            self.errors += 1
            self._failed_at = self.clock()
            began = not self.trouble
            self.trouble = os.strerror(exc.errno or 0)
        if began:
            self.episodes += 1
            self.logger.error("cannot write %s (%s): %s; goes on by itself once it can be written", self.folder,
                              self.trouble, self.consequence)
        return True

    def ok(self) -> None:
        """A write worked: the trouble ends if it has settled and there is headroom."""
        if not self.trouble or not self._settled():
            return
        with self._lock:
            was, self.trouble = self.trouble, ""
        if was:
            self.logger.warning("%s can be written again (after %d failed writes): back to normal", self.folder,
                                self.errors)

    def due(self) -> bool:
        return not self.trouble or self.clock() - self._failed_at >= self.retry_s

    def _settled(self) -> bool:
        if self.clock() - self._failed_at < self.settle_s:
            return False
        try:
            st = os.statvfs(self.folder)
        except OSError:  # cannot tell: the writes that worked for settle_s decide
            return True
        return st.f_bavail * st.f_frsize >= self.headroom_bytes
