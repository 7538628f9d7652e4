"""The fake robot's motor register: one velocity command in shared memory, plus a log of every write.

The guard process writes it (`write`), the fake robot's simulator reads it when it steps (`read`). A
file in /dev/shm (or the temp folder) mapped by both processes; a sequence lock makes each read see one
whole command. Layout (little-endian): seq u64 | t f64 | linear f64 | angular f64 | written u64, then a
ring of LOG_ENTRIES (t, linear, angular) f64 triples: the instant (monotonic, system-wide) each command
reached the register, which tests and benchmarks measure.
"""

from __future__ import annotations

import mmap
import os
import struct
import tempfile
import time
from pathlib import Path

HEADER = struct.Struct("<QdddQ")
ENTRY = struct.Struct("<ddd")
LOG_ENTRIES = 100_000
SIZE = HEADER.size + ENTRY.size * LOG_ENTRIES


def _folder() -> str:
    return "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else tempfile.gettempdir()


class MotorRegister:
    """`MotorRegister.create()` in the process that owns the robot (the fake driver), `attach(path)` elsewhere."""

    def __init__(self, path: str, owner: bool) -> None:
        self.path, self.owner = path, owner
        self._file = open(path, "r+b")  # noqa: SIM115 - kept open for the mapping's lifetime
        self._map = mmap.mmap(self._file.fileno(), SIZE)

    @classmethod
    def create(cls) -> MotorRegister:
        fd, path = tempfile.mkstemp(prefix="pvp4real-motor-", dir=_folder())
        os.ftruncate(fd, SIZE)
        os.close(fd)
        return cls(path, owner=True)

    @classmethod
    def attach(cls, path: str) -> MotorRegister:
        return cls(path, owner=False)

    def write(self, linear: float, angular: float) -> float:
        """Stores a command (one writer at a time); returns the instant it was stored."""
        seq, _, _, _, written = HEADER.unpack_from(self._map, 0)
        now = time.monotonic()
        HEADER.pack_into(self._map, 0, seq + 1, now, linear, angular, written)  # odd: being written
        ENTRY.pack_into(self._map, HEADER.size + ENTRY.size * (written % LOG_ENTRIES), now, linear, angular)
        HEADER.pack_into(self._map, 0, seq + 2, now, linear, angular, written + 1)
        return now

    def read(self) -> tuple[float, float, float]:
        """(t, linear, angular) of the newest command; t is -inf before the first one."""
        while True:
            seq, t, linear, angular, _ = HEADER.unpack_from(self._map, 0)
            if seq % 2 == 0 and HEADER.unpack_from(self._map, 0)[0] == seq:
                return (t if seq else -float("inf")), linear, angular
            time.sleep(0)

    def log(self, last: int = LOG_ENTRIES) -> list[tuple[float, float, float]]:
        """The newest `last` commands, oldest first."""
        written = HEADER.unpack_from(self._map, 0)[4]
        n = min(written, last, LOG_ENTRIES)
        return [ENTRY.unpack_from(self._map, HEADER.size + ENTRY.size * (i % LOG_ENTRIES))
                for i in range(written - n, written)]

    def close(self) -> None:
        if self._map.closed:
            return
        self._map.close()
        self._file.close()
        if self.owner:
            Path(self.path).unlink(missing_ok=True)
