"""The actor's durable Step spool (design §4.5, §7): every Step waits here until the learner says it is durable.

Every encoded Step is appended here before it is sent, and leaves only when the learner's durable
watermark (`topics.durable(policy, robot)`) covers its delivery sequence number. So a learner that dies
at any instant loses nothing: what it had not made durable is sent again; what it had, it drops.

Delivery sequence numbers (`Step.seq` on the wire) are assigned at a Step's first transmission, in
order, one after the other, and persisted: consecutive per robot across actor restarts. Steps never sent
carry none, so dropping one of them (the bound) leaves no hole the learner would wait for.

On disk: numbered segment files (`<n>.spool`); each record is a header `<I length, q seq, B flags>`
and the bytes; `seq` = -1 until the Step is first sent, then written in place; flag EVICTED marks a
record dropped by the bound (in place too). The largest seq ever assigned also goes into `seq` when a
segment is deleted, and the highest watermark heard goes into `acked` (in place) before anything is
forgotten, so a restart neither reuses a seq nor sends a delivered Step again. A crash mid-append
leaves a cut record: it and anything after it in that segment are cut off at the next start. One actor
per folder (`lock`).

Bound: live bytes ≤ `max_bytes` and live records ≤ `max_records`. Past it, the oldest never-sent
novice-only Step goes first, then the oldest never-sent human Step (both counted); Steps sent but not yet
acknowledged are never dropped (at most `WINDOW` of them). Disk use stays under 2 × `max_bytes` plus one
segment (segments holding dropped records are compacted).
"""

from __future__ import annotations

import fcntl
import os
import struct
from collections import deque
from collections.abc import Iterator
from pathlib import Path

from pvp4real.common.files import write_bytes_atomic

SEGMENT_BYTES = 4 << 20
MAX_RECORDS = 500_000  # entries held in memory (about 100 bytes each): 28 h of Steps at 5 Hz
_HEADER = struct.Struct("<IqB")
HUMAN, EVICTED = 1, 2
UNSENT = -1


def default_spool_dir(robot: str) -> Path:
    """Per robot and stable across restarts: `$XDG_STATE_HOME/pvp4real/spool/<robot>` (else ~/.local/state)."""
    state = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(state) / "pvp4real" / "spool" / robot


class SpoolLockedError(RuntimeError):
    """Another actor holds this spool folder."""


class Entry:
    """One live record: where it is on disk and what it is."""

    __slots__ = ("human", "offset", "segment", "seq", "size")

    def __init__(self, segment: int, offset: int, size: int, seq: int, human: bool) -> None:
        self.segment, self.offset, self.size, self.seq, self.human = segment, offset, size, seq, human


class _Segment:
    __slots__ = ("dead", "fd", "live", "size")

    def __init__(self, fd: int, size: int) -> None:
        self.fd, self.size, self.live, self.dead = fd, size, 0, 0


class Spool:
    """Durable FIFO of Steps with delivery sequence numbers; not thread-safe (the Step sender owns it)."""

    def __init__(self, folder: str | Path, max_bytes: int, segment_bytes: int = SEGMENT_BYTES,
                 max_records: int = MAX_RECORDS) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self._lock_file = _lock(self.folder)
        self.max_bytes, self.segment_bytes, self.max_records = max_bytes, segment_bytes, max_records
        self.dropped = 0  # never-sent novice Steps dropped by the bound
        self.dropped_human = 0  # never-sent human Steps dropped by the bound (after every novice one)
        self.delivered = 0  # Steps acknowledged durable by a learner
        self.replayed = 0  # live records found at start (left by a previous run)
        self.inflight: deque[Entry] = deque()  # sent, not yet acknowledged (seq order)
        self._novice: deque[Entry] = deque()  # never sent, novice-only (creation order)
        self._human: deque[Entry] = deque()  # never sent, with a human action (creation order)
        self._segments: dict[int, _Segment] = {}
        self._live_bytes = 0
        self.next_seq = 1
        self.acked = 0  # the highest watermark heard (persisted in `acked`, in place)
        self._acked_fd = os.open(self.folder / "acked", os.O_RDWR | os.O_CREAT, 0o644)
        self._load()

    # ------------------------------------------------------------------ state
    def __len__(self) -> int:
        """Steps not yet acknowledged (sent or not)."""
        return len(self.inflight) + len(self._novice) + len(self._human)

    @property
    def unsent(self) -> int:
        return len(self._novice) + len(self._human)

    @property
    def nbytes(self) -> int:
        return sum(s.size for s in self._segments.values())

    # ------------------------------------------------------------------ append / send / acknowledge
    def append(self, data: bytes, human: bool = False) -> None:
        """Stores one Step (flushed to the OS before this returns), then enforces the bound."""
        number = self._writable_segment()
        seg = self._segments[number]
        header = _HEADER.pack(len(data), UNSENT, HUMAN if human else 0)
        os.pwrite(seg.fd, header + data, seg.size)
        (self._human if human else self._novice).append(Entry(number, seg.size, len(data), UNSENT, human))
        seg.size += _HEADER.size + len(data)
        seg.live += 1
        self._live_bytes += len(data)
        self._enforce_bound()

    def next_to_send(self) -> Entry | None:
        """The oldest never-sent Step, given its delivery seq (persisted) and moved in flight."""
        heads = [q for q in (self._novice, self._human) if q]
        if not heads:
            return None
        entry = min(heads, key=lambda q: (q[0].segment, q[0].offset)).popleft()  # creation order
        entry.seq = self.next_seq
        self.next_seq += 1
        os.pwrite(self._segments[entry.segment].fd, entry.seq.to_bytes(8, "little", signed=True), entry.offset + 4)
        self.inflight.append(entry)
        return entry

    def read(self, entry: Entry) -> bytes:
        return os.pread(self._segments[entry.segment].fd, entry.size, entry.offset + _HEADER.size)

    def acknowledge(self, watermark: int) -> int:
        """Forgets every Step whose seq ≤ `watermark` (the learner has it durably); returns how many."""
        done = 0
        if watermark > self.acked:
            self.acked = watermark
            os.pwrite(self._acked_fd, watermark.to_bytes(8, "little", signed=True), 0)  # before any record goes
        while self.inflight and self.inflight[0].seq <= watermark:
            self._release(self.inflight.popleft())
            done += 1
        self.delivered += done
        if not len(self):
            self.next_seq = max(self.next_seq, watermark + 1)  # a learner that knows more than this folder
        self._delete_dead_segments()
        return done

    # ------------------------------------------------------------------ bound
    def _enforce_bound(self) -> None:
        while (self._live_bytes > self.max_bytes or len(self) > self.max_records) and self.unsent:
            if self._novice:
                victim = self._novice.popleft()
                self.dropped += 1
            else:
                victim = self._human.popleft()
                self.dropped_human += 1
            os.pwrite(self._segments[victim.segment].fd, bytes([EVICTED | (HUMAN if victim.human else 0)]),
                      victim.offset + 12)
            self._release(victim)
        self._delete_dead_segments()
        if self.nbytes > 2 * self.max_bytes + self.segment_bytes:
            self._compact()

    def _release(self, entry: Entry) -> None:
        seg = self._segments[entry.segment]
        seg.live -= 1
        seg.dead += _HEADER.size + entry.size
        self._live_bytes -= entry.size

    def _delete_dead_segments(self) -> None:
        newest = max(self._segments, default=-1)
        for number in [n for n, s in self._segments.items() if s.live == 0 and n != newest]:
            self._persist_next_seq()  # before a segment holding assigned seqs goes
            os.close(self._segments.pop(number).fd)
            self._path(number).unlink(missing_ok=True)

    def _compact(self) -> None:
        """Rewrites the segment with the most dropped bytes with its live records only (atomic rename)."""
        number = max((n for n in self._segments if n != max(self._segments)), key=lambda n: self._segments[n].dead,
                     default=None)
        if number is None or self._segments[number].dead == 0:
            return
        entries = [e for e in (*self.inflight, *self._novice, *self._human) if e.segment == number]
        old = self._segments[number]
        tmp = self.folder / f"{number}.spool.tmp"
        fd = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o644)
        offset = 0
        for entry in sorted(entries, key=lambda e: e.offset):
            record = os.pread(old.fd, _HEADER.size + entry.size, entry.offset)
            os.pwrite(fd, record, offset)
            entry.offset = offset
            offset += len(record)
        os.fsync(fd)
        os.replace(tmp, self._path(number))
        os.close(old.fd)
        new = _Segment(fd, offset)
        new.live = len(entries)
        self._segments[number] = new

    # ------------------------------------------------------------------ files
    def _path(self, number: int) -> Path:
        return self.folder / f"{number}.spool"

    def _writable_segment(self) -> int:
        newest = max(self._segments, default=-1)
        if newest < 0 or self._segments[newest].size >= self.segment_bytes:
            newest += 1
            fd = os.open(self._path(newest), os.O_RDWR | os.O_CREAT, 0o644)
            self._segments[newest] = _Segment(fd, 0)
        return newest

    def _persist_next_seq(self) -> None:
        write_bytes_atomic(self.folder / "seq", str(self.next_seq).encode())

    def _load(self) -> None:
        """Picks up what a previous run left: in-flight Steps keep their seq, the rest waits to be sent."""
        try:
            self.next_seq = max(1, int((self.folder / "seq").read_text()))
        except (OSError, ValueError):
            self.next_seq = 1
        raw = os.pread(self._acked_fd, 8, 0)
        self.acked = int.from_bytes(raw, "little", signed=True) if len(raw) == 8 else 0
        self.next_seq = max(self.next_seq, self.acked + 1)
        for path in sorted(self.folder.glob("*.spool"), key=lambda p: int(p.stem)):
            number = int(path.stem)
            fd = os.open(path, os.O_RDWR)
            seg = _Segment(fd, 0)
            self._segments[number] = seg
            for offset, size, seq, flags in _scan(fd):
                seg.size = offset + _HEADER.size + size
                if flags & EVICTED or (seq != UNSENT and seq <= self.acked):  # dropped, or delivered
                    seg.dead += _HEADER.size + size
                    continue
                entry = Entry(number, offset, size, seq, bool(flags & HUMAN))
                queue = self.inflight if seq != UNSENT else self._human if entry.human else self._novice
                queue.append(entry)
                self.next_seq = max(self.next_seq, seq + 1)
                seg.live += 1
                self._live_bytes += size
            os.ftruncate(fd, seg.size)  # a record cut by a crash: nothing after it is whole
        self.replayed = len(self)
        self._delete_dead_segments()

    def close(self) -> None:
        for seg in self._segments.values():
            os.close(seg.fd)
        self._segments.clear()
        os.close(self._acked_fd)
        self._lock_file.close()


def _scan(fd: int) -> Iterator[tuple[int, int, int, int]]:
    """(offset, size, seq, flags) of every whole record of a segment file."""
    end = os.fstat(fd).st_size
    offset = 0
    while offset + _HEADER.size <= end:
        size, seq, flags = _HEADER.unpack(os.pread(fd, _HEADER.size, offset))
        if offset + _HEADER.size + size > end:
            return
        yield offset, size, seq, flags
        offset += _HEADER.size + size


def _lock(folder: Path) -> object:
    f = open(folder / "lock", "w")  # noqa: SIM115 - held for the spool's life
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        f.close()
        raise SpoolLockedError(f"spool {folder} is in use by another actor (one actor per robot and folder)") from exc
    return f
