"""A bounded on-disk spool of encoded Steps, kept while no learner listens (design §4.5, §7).

Records go into numbered segment files (`<n>.spool`, each record a 4-byte little-endian length and
the bytes); they come out oldest first, each exactly once. Past `max_bytes` the oldest segment is
dropped (counted). A spool folder left by a previous actor run is picked up and delivered too.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from pathlib import Path

SEGMENT_BYTES = 4 << 20
_LEN = struct.Struct("<I")


class Spool:
    """FIFO of byte records on disk; not thread-safe (one sender thread owns it)."""

    def __init__(self, folder: str | Path, max_bytes: int, segment_bytes: int = SEGMENT_BYTES) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.max_bytes = max_bytes
        self.segment_bytes = segment_bytes
        self.dropped = 0  # records lost to the bound
        self.delivered = 0
        self._segments = sorted(self.folder.glob("*.spool"), key=lambda p: int(p.stem))
        self._counts = {p: _count_records(p) for p in self._segments}
        self._next = int(self._segments[-1].stem) + 1 if self._segments else 0
        self._writing: Path | None = None

    def __len__(self) -> int:
        return sum(self._counts.values())

    @property
    def nbytes(self) -> int:
        return sum(p.stat().st_size for p in self._segments)

    def append(self, data: bytes) -> None:
        if self._writing is None or self._writing.stat().st_size >= self.segment_bytes:
            self._writing = self.folder / f"{self._next}.spool"
            self._next += 1
            self._segments.append(self._writing)
            self._counts[self._writing] = 0
        with open(self._writing, "ab") as f:
            f.write(_LEN.pack(len(data)) + data)
        self._counts[self._writing] += 1
        self._enforce_bound()

    def _enforce_bound(self) -> None:
        while len(self._segments) > 1 and self.nbytes > self.max_bytes:
            oldest = self._segments.pop(0)
            self.dropped += self._counts.pop(oldest)
            oldest.unlink(missing_ok=True)

    def drain(self, send: Callable[[bytes], None]) -> int:
        """Sends every record, oldest first, deleting each segment once it is sent; returns how many."""
        sent = 0
        while self._segments:
            segment = self._segments.pop(0)
            if segment == self._writing:
                self._writing = None
            for record in _read_records(segment):
                send(record)
                sent += 1
            self._counts.pop(segment, None)
            segment.unlink(missing_ok=True)
        self.delivered += sent
        return sent


def _read_records(path: Path) -> list[bytes]:
    data = path.read_bytes()
    records, pos = [], 0
    while pos + _LEN.size <= len(data):
        (n,) = _LEN.unpack_from(data, pos)
        if pos + _LEN.size + n > len(data):
            break  # a record cut short by a crash mid-write: nothing after it is whole
        records.append(data[pos + _LEN.size: pos + _LEN.size + n])
        pos += _LEN.size + n
    return records


def _count_records(path: Path) -> int:
    return len(_read_records(path)) if path.stat().st_size else 0

