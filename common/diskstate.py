"""Disk trouble as a state, not a crash loop: a full disk (ENOSPC, EDQUOT) or a read-only folder (EROFS).

`DiskState(logger, folder, consequence)`: `failed(exc)` takes an OSError; disk trouble turns the state on
(said in one line the first time: which folder, why, what it costs) and returns True; any other error
returns False (the caller raises it). `ok()` after a write that worked turns it off (one line again).
`due()` says whether an expensive write (a checkpoint) should be tried: always while the disk is fine,
else once per `retry_s`. So a disk full for hours writes two lines, and retries cost little.
"""

from __future__ import annotations

import errno
import logging
import os
import threading
import time
from pathlib import Path

TROUBLE = (errno.ENOSPC, errno.EDQUOT, errno.EROFS)
RETRY_S = 1.0


class DiskState:
    """Whether writes to one folder work; thread-safe."""

    def __init__(self, logger: logging.Logger, folder: str | Path, consequence: str, retry_s: float = RETRY_S) -> None:
        self.logger, self.folder, self.consequence, self.retry_s = logger, Path(folder), consequence, retry_s
        self.trouble = ""  # the reason while writes fail ("" when they work)
        self.errors = 0  # writes that failed for lack of space or a read-only folder
        self.episodes = 0  # times the trouble began
        self._tried_at = -float("inf")
        self._lock = threading.Lock()

    def failed(self, exc: BaseException) -> bool:
        """True if `exc` is disk trouble (the state is then on); False for anything else."""
        if not isinstance(exc, OSError) or exc.errno not in TROUBLE:
            return False
        with self._lock:
            self.errors += 1
            self._tried_at = time.monotonic()
            began = not self.trouble
            self.trouble = os.strerror(exc.errno or 0)
        if began:
            self.episodes += 1
            self.logger.error("cannot write %s (%s): %s; goes on by itself once it can be written", self.folder,
                              self.trouble, self.consequence)
        return True

    def ok(self) -> None:
        if not self.trouble:
            return
        with self._lock:
            was, self.trouble = self.trouble, ""
        if was:
            self.logger.warning("%s can be written again (after %d failed writes): back to normal", self.folder,
                                self.errors)

    def due(self) -> bool:
        return not self.trouble or time.monotonic() - self._tried_at >= self.retry_s
