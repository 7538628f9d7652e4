"""The actor's durable Step spool: every Step waits here until the learner says it is durable.

Every encoded Step is appended here before it is sent, and leaves only when the learner's durable
watermark (`topics.durable(policy, robot)`) covers its delivery sequence number. So a learner that dies
at any instant loses nothing: what it had not made durable is sent again; what it had, it drops.

Delivery sequence numbers (`Step.seq` on the wire) are assigned at a Step's first transmission, in
order, one after the other, and persisted: consecutive per robot across actor restarts. Steps never sent
carry none, so dropping one of them (the bound) leaves no hole the learner would wait for.

On disk: numbered segment files (`<n>.spool`); each record is a head `<4s magic, I length, I crc32(data),
I crc32(head)>`, a slot `<q seq, B flags, I crc32(seq, flags)>` and the bytes. The head and the data never
change; the slot is rewritten in place (`seq` = -1 until the Step is first sent; flag EVICTED marks a
record dropped by the bound or quarantined). `seq` holds the next seq to assign and `acked` the highest
watermark heard (both `<q value, I crc32>`, in place) before anything is forgotten, so a restart neither
reuses a seq nor sends a delivered Step again. One actor per folder (`lock`).

Damage (every record is checked when the spool is opened and again whenever it is read): a record whose
head, slot or data fails its checksum, or bytes that are no record at all (a length garbled, a record cut
by a crash mid-append), are copied to `quarantine/<segment>.<offset>.bad`, counted (`damaged`,
`damaged_bytes`), logged once, and marked dropped; reading goes on at the next intact head (found by its
magic and checksum). Cost: the Steps in those bytes, nothing else. A damaged Step that had been sent
keeps its seq as a `lost` entry: the sender sends the learner a lost notice for that seq instead of the
Step, so the learner's watermark moves past it and every later Step is delivered. Every seq between the
acknowledged one and the next to assign that has no intact record is such a lost entry (found again at
every start, so nothing about it needs to be written).

Bound: live bytes ≤ `max_bytes` and live records ≤ `max_records`. Past it, the oldest never-sent
novice-only Step goes first, then the oldest never-sent human Step (both counted); Steps sent but not yet
acknowledged are never dropped (at most `MAX_INFLIGHT` of them). Disk use stays under 2 × `max_bytes` plus
two segments (segments holding dropped records are compacted; `reserve` holds one segment's worth). A full
disk (or a read-only folder) applies the same order: an append that finds no room gives up the reserve,
drops never-sent Steps (oldest novice first, human last) until a segment's worth lies dead, deletes or
compacts those segments, takes the reserve again and tries once more; if that fails too, the new Step
itself is dropped (counted the same way). Once there is room, appends simply work again.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import logging
import os
import struct
import zlib
from collections import deque
from collections.abc import Iterator
from pathlib import Path

from pvp4real.common.files import write_bytes_atomic
from pvp4real.common.ratelog import RateLimitedLog

log = logging.getLogger("pvp4real.actor")
SEGMENT_BYTES = 4 << 20
MAX_RECORDS = 500_000  # entries held in memory (about 100 bytes each): 28 h of Steps at 5 Hz
MAX_INFLIGHT = 128  # Steps sent and not yet acknowledged, at most (the sender's window)
MAGIC = b"PVSp"
_HEAD = struct.Struct("<4sIII")
_SLOT_VALUE = struct.Struct("<qB")
_SLOT = struct.Struct("<qBI")
HEADER_SIZE = _HEAD.size + _SLOT.size
_COUNTER = struct.Struct("<qI")
HUMAN, EVICTED, DAMAGED = 1, 2, 4
UNSENT = -1
DISK_FULL = (errno.ENOSPC, errno.EDQUOT, errno.EROFS)
RESERVE = "reserve"  # one segment's worth of disk, given up on a full disk to compact


def default_spool_dir(robot: str) -> Path:
    """Per robot and stable across restarts: `$XDG_STATE_HOME/pvp4real/spool/<robot>` (else ~/.local/state)."""
    state = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(state) / "pvp4real" / "spool" / robot


class SpoolLockedError(RuntimeError):
    """Another actor holds this spool folder."""


class SpoolUnwritableError(RuntimeError):
    """The spool folder cannot be written at all when the spool opens (read-only, or a full disk)."""


class DamagedRecordError(RuntimeError):
    """A record failed its checksum when read (quarantined by the spool before this is raised)."""


class Entry:
    """One live record: where it is on disk and what it is; `lost`: a sent Step whose record was damaged."""

    __slots__ = ("human", "lost", "offset", "segment", "seq", "size")

    def __init__(self, segment: int, offset: int, size: int, seq: int, human: bool, lost: bool = False) -> None:
        self.segment, self.offset, self.size, self.seq, self.human = segment, offset, size, seq, human
        self.lost = lost


class _Segment:
    __slots__ = ("dead", "fd", "live", "size")

    def __init__(self, fd: int, size: int) -> None:
        self.fd, self.size, self.live, self.dead = fd, size, 0, 0


def pack_record(data: bytes, seq: int = UNSENT, flags: int = 0) -> bytes:
    """One record as it lies on disk (head, slot, data)."""
    return _head(len(data), zlib.crc32(data)) + _slot(seq, flags) + data


def _head(size: int, data_crc: int) -> bytes:
    part = MAGIC + struct.pack("<II", size, data_crc)
    return part + struct.pack("<I", zlib.crc32(part))


def _slot(seq: int, flags: int) -> bytes:
    value = _SLOT_VALUE.pack(seq, flags)
    return value + struct.pack("<I", zlib.crc32(value))


class Spool:
    """Durable FIFO of Steps with delivery sequence numbers; not thread-safe (the Step sender owns it)."""

    def __init__(self, folder: str | Path, max_bytes: int, segment_bytes: int = SEGMENT_BYTES,
                 max_records: int = MAX_RECORDS) -> None:
        self.folder = Path(folder)
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            self._lock_file = _lock(self.folder)
        except OSError as exc:
            if exc.errno not in DISK_FULL:
                raise
            raise SpoolUnwritableError(f"spool {self.folder}: {exc.strerror}: the actor keeps every Step there "
                                       "until a learner has it; give --spool-dir on a writable disk") from None
        self.max_bytes, self.segment_bytes, self.max_records = max_bytes, segment_bytes, max_records
        self.dropped = 0  # never-sent novice Steps dropped by the bound (or a full disk)
        self.dropped_human = 0  # never-sent human Steps dropped by the bound (after every novice one)
        self.delivered = 0  # Steps acknowledged durable by a learner
        self.replayed = 0  # live records found at start (left by a previous run)
        self.damaged = 0  # damaged records (or runs of unreadable bytes) quarantined
        self.damaged_bytes = 0
        self.lost_sent = 0  # of them, Steps that had been sent (the learner gets a lost notice)
        self.disk_full = False  # the last append found no space (or a read-only folder)
        self.log = RateLimitedLog(log)
        self.inflight: deque[Entry] = deque()  # sent, not yet acknowledged (seq order)
        self._novice: deque[Entry] = deque()  # never sent, novice-only (creation order)
        self._human: deque[Entry] = deque()  # never sent, with a human action (creation order)
        self._segments: dict[int, _Segment] = {}
        self._live_bytes = 0
        self.next_seq = 1
        self.acked = 0  # the highest watermark heard (persisted in `acked`, in place)
        self._acked_fd = os.open(self.folder / "acked", os.O_RDWR | os.O_CREAT, 0o644)
        self._seq_fd = os.open(self.folder / "seq", os.O_RDWR | os.O_CREAT, 0o644)
        self._load()
        self._take_reserve()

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
    def append(self, data: bytes, human: bool = False) -> bool:
        """Stores one Step (flushed to the OS before this returns), then enforces the bound.

        False: the disk is full (or the folder read-only) and dropping older never-sent Steps (the bound's
        order) freed no room: the Step is dropped, counted as the bound counts it."""
        try:
            self._append(data, human)
        except OSError as exc:
            if exc.errno not in DISK_FULL:
                raise
            self._on_disk_full(exc)
            if not self._retry_append(data, human):
                self._count_drop(human)
                return False
        else:
            if self.disk_full:
                self.disk_full = False
                self.log.warning(("spool-writable", self.folder), "spool %s: writable again; Steps are stored again",
                                 self.folder)
        self._enforce_bound()
        return True

    def _retry_append(self, data: bytes, human: bool) -> bool:
        try:
            if not self._make_room():
                return False
            self._append(data, human)
        except OSError as exc:
            if exc.errno not in DISK_FULL:
                raise
            return False
        return True

    def _append(self, data: bytes, human: bool) -> None:
        number = self._writable_segment()
        seg = self._segments[number]
        record = pack_record(data, UNSENT, HUMAN if human else 0)
        try:
            written = os.pwrite(seg.fd, record, seg.size)
            if written != len(record):
                raise OSError(errno.ENOSPC, f"short write ({written} of {len(record)} bytes)")
        except OSError:
            _truncate_quietly(seg.fd, seg.size)  # no half record left behind
            raise
        (self._human if human else self._novice).append(Entry(number, seg.size, len(data), UNSENT, human))
        seg.size += len(record)
        seg.live += 1
        self._live_bytes += len(data)

    def _on_disk_full(self, exc: OSError) -> None:
        self.disk_full = True
        self.log.warning(("spool-full", exc.errno), "spool %s: cannot store a Step (%s): dropping never-sent "
                         "Steps, oldest novice first, human last (counted in spool_dropped); stored again once "
                         "there is space", self.folder, os.strerror(exc.errno or 0))

    def _make_room(self) -> bool:
        """Drops never-sent Steps in the bound's order until a segment's worth lies dead, then frees it: dead
        segments are deleted, the others compacted (the reserve, given up first, makes room for that)."""
        dropped = self.dropped + self.dropped_human
        self._release_reserve()
        while self.unsent and self._dead_bytes() < self.segment_bytes:
            self._drop_oldest_unsent()
        self._delete_dead_segments(newest_too=True)
        newest = max(self._segments, default=-1)
        for number in sorted(self._segments, key=lambda n: -self._segments[n].dead):
            if number != newest and self._segments[number].dead and not self._try_compact(number):
                break
        self._take_reserve()
        return self.dropped + self.dropped_human > dropped

    def _dead_bytes(self) -> int:
        newest = max(self._segments, default=-1)
        return sum(seg.dead for n, seg in self._segments.items() if n != newest)

    def _release_reserve(self) -> None:
        with contextlib.suppress(OSError):
            (self.folder / RESERVE).unlink()

    def _take_reserve(self) -> None:
        """Keeps one segment's worth of disk for the compactions a full disk needs (none if it cannot)."""
        path = self.folder / RESERVE
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o644)
        except OSError:
            return
        try:
            os.posix_fallocate(fd, 0, self.segment_bytes)
        except OSError:
            os.close(fd)
            path.unlink(missing_ok=True)
            return
        os.close(fd)

    def _count_drop(self, human: bool) -> None:
        if human:
            self.dropped_human += 1
        else:
            self.dropped += 1

    def next_to_send(self) -> Entry | None:
        """The oldest intact never-sent Step, given its delivery seq (persisted) and moved in flight."""
        while True:
            heads = [q for q in (self._novice, self._human) if q]
            if not heads:
                return None
            entry = min(heads, key=lambda q: (q[0].segment, q[0].offset)).popleft()  # creation order
            if self._checked(entry) is None:
                continue  # quarantined: it never gets a seq, so it leaves no hole
            try:
                self._write_slot(entry, self.next_seq, HUMAN if entry.human else 0)
                _write_counter(self._seq_fd, self.next_seq + 1)
            except OSError:  # a read-only folder: it stays first in line, unnumbered
                (self._human if entry.human else self._novice).appendleft(entry)
                raise
            entry.seq = self.next_seq
            self.next_seq += 1
            self.inflight.append(entry)
            return entry

    def read(self, entry: Entry) -> bytes:
        """The Step's bytes; DamagedRecordError if they fail their checksum (the entry is then lost)."""
        data = None if entry.lost else self._checked(entry)
        if data is None:
            raise DamagedRecordError(f"spool record {entry.segment}.spool+{entry.offset} (seq {entry.seq}) is damaged")
        return data

    def _checked(self, entry: Entry) -> bytes | None:
        """The entry's data if head and data pass their checksums; else quarantines it and returns None."""
        fd = self._segments[entry.segment].fd
        raw = os.pread(fd, HEADER_SIZE + entry.size, entry.offset)
        head = _parse_head(raw, 0, len(raw))
        if head is not None and head[0] == entry.size and zlib.crc32(raw[HEADER_SIZE:]) == head[1]:
            return raw[HEADER_SIZE:]
        self._quarantine_entry(entry, raw)
        return None

    def _quarantine_entry(self, entry: Entry, raw: bytes) -> None:
        self._quarantine(entry.segment, entry.offset, raw, entry.seq)
        with contextlib.suppress(OSError):  # read-only: found (and quarantined) again at the next start
            self._write_slot(entry, entry.seq, EVICTED | DAMAGED)
        self._release(entry)
        if entry.seq != UNSENT:  # sent: its seq stays, as a lost entry the learner is told about
            self.lost_sent += 1
            at = self.inflight.index(entry)
            self.inflight[at] = Entry(-1, 0, 0, entry.seq, entry.human, lost=True)

    def acknowledge(self, watermark: int) -> int:
        """Forgets every Step whose seq ≤ `watermark` (the learner has it durably); returns how many."""
        done = 0
        if watermark > self.acked:
            self.acked = watermark
            _write_counter(self._acked_fd, watermark)  # before any record goes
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
            self._drop_oldest_unsent()
        self._delete_dead_segments()
        if self.nbytes > 2 * self.max_bytes + self.segment_bytes:
            self._compact()

    def _drop_oldest_unsent(self) -> None:
        queue = self._novice if self._novice else self._human
        victim = queue[0]
        self._write_slot(victim, UNSENT, EVICTED | (HUMAN if victim.human else 0))
        queue.popleft()
        self._count_drop(victim.human)
        self._release(victim)

    def _write_slot(self, entry: Entry, seq: int, flags: int) -> None:
        os.pwrite(self._segments[entry.segment].fd, _slot(seq, flags), entry.offset + _HEAD.size)

    def _release(self, entry: Entry) -> None:
        if entry.segment < 0:  # a lost entry: no record on disk
            return
        seg = self._segments[entry.segment]
        seg.live -= 1
        seg.dead += HEADER_SIZE + entry.size
        self._live_bytes -= entry.size

    def _delete_dead_segments(self, newest_too: bool = False) -> None:
        newest = -1 if newest_too else max(self._segments, default=-1)
        for number in [n for n, s in self._segments.items() if s.live == 0 and n != newest]:
            os.close(self._segments.pop(number).fd)
            self._path(number).unlink(missing_ok=True)

    def _compact(self) -> None:
        """Rewrites the segment with the most dropped bytes with its live records only (atomic rename)."""
        number = max((n for n in self._segments if n != max(self._segments)), key=lambda n: self._segments[n].dead,
                     default=None)
        if number is not None and self._segments[number].dead:
            self._try_compact(number)

    def _try_compact(self, number: int) -> bool:
        tmp = self.folder / f"{number}.spool.tmp"
        try:
            self._rewrite(number, tmp)
        except OSError as exc:  # a full disk: the segment stays as it is, compacted another time
            tmp.unlink(missing_ok=True)
            self.log.warning(("spool-compact", exc.errno), "spool %s: cannot compact a segment (%s)", self.folder,
                             exc.strerror)
            return False
        return True

    def _rewrite(self, number: int, tmp: Path) -> None:
        entries = [e for e in (*self.inflight, *self._novice, *self._human) if e.segment == number]
        old = self._segments[number]
        fd = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o644)
        offsets, offset = [], 0
        try:
            for entry in sorted(entries, key=lambda e: e.offset):
                record = os.pread(old.fd, HEADER_SIZE + entry.size, entry.offset)
                if os.pwrite(fd, record, offset) != len(record):
                    raise OSError(errno.ENOSPC, "short write")
                offsets.append((entry, offset))
                offset += len(record)
            os.fsync(fd)
            os.replace(tmp, self._path(number))
        except BaseException:
            os.close(fd)
            raise
        for entry, new_offset in offsets:
            entry.offset = new_offset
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

    def _quarantine(self, segment: int, offset: int, raw: bytes, seq: int = UNSENT) -> None:
        """Moves a damaged record's bytes aside (never deleted), counts and logs them once per window."""
        lost = f"the Step sent with seq {seq} (the learner is told it is lost)" if seq != UNSENT else \
            "never-sent Steps only"
        self.quarantine(f"{segment}.{offset}.bad", f"{len(raw)} bytes at {segment}.spool+{offset}", raw, lost,
                        _records_in(raw))

    def quarantine(self, name: str, what: str, raw: bytes, lost: str, records: int = 1) -> None:
        """Copies `raw` to `quarantine/<name>`, counts it (`damaged`, `damaged_bytes`) and logs what was lost."""
        self.damaged += records
        self.damaged_bytes += len(raw)
        where = self.folder / "quarantine" / name
        try:
            write_bytes_atomic(where, raw)
        except OSError as exc:
            where = Path(f"(not saved: {exc.strerror})")
        self.log.warning(("spool-damaged", self.folder), "spool %s: damaged: %s, moved to %s; lost: %s; delivery "
                         "goes on with the next intact record (%d damaged so far; the quarantine folder may be "
                         "inspected, then deleted)", self.folder, what, where, lost, self.damaged)

    def _load(self) -> None:
        """Picks up what a previous run left: in-flight Steps keep their seq, the rest waits to be sent."""
        self.acked = _read_counter(self._acked_fd, self.folder / "acked", self) or 0
        self.next_seq = max(1, _read_counter(self._seq_fd, self.folder / "seq", self) or 1, self.acked + 1)
        for path in sorted(self.folder.glob("*.spool"), key=lambda p: int(p.stem)):
            self._load_segment(int(path.stem), path)
        self.inflight = deque(sorted(self.inflight, key=lambda e: e.seq))
        if self.inflight:
            self.next_seq = max(self.next_seq, self.inflight[-1].seq + 1)
        self._add_lost_entries()
        _write_counter(self._seq_fd, self.next_seq)
        if self.damaged:
            log.warning("spool %s: %d damaged records (%d bytes) quarantined at start; %d intact Steps go on",
                        self.folder, self.damaged, self.damaged_bytes, len(self))
        self.replayed = len(self)
        self._delete_dead_segments()

    def _load_segment(self, number: int, path: Path) -> None:
        fd = os.open(path, os.O_RDWR)
        seg = self._segments[number] = _Segment(fd, 0)
        content = os.pread(fd, os.fstat(fd).st_size, 0)
        for offset, end, record in _scan(content, self.acked):
            seg.size = end
            if record is None:
                self._quarantine_region(seg, number, offset, content[offset:end])
                continue
            size, seq, flags = record
            if flags & EVICTED or (seq != UNSENT and seq <= self.acked):  # dropped, or delivered
                seg.dead += end - offset
                continue
            entry = Entry(number, offset, size, seq, bool(flags & HUMAN))
            (self.inflight if seq != UNSENT else self._human if entry.human else self._novice).append(entry)
            seg.live += 1
            self._live_bytes += size

    def _quarantine_region(self, seg: _Segment, number: int, offset: int, raw: bytes) -> None:
        seq = _slot_seq(raw)
        self._quarantine(number, offset, raw, seq if seq > self.acked else UNSENT)
        if len(raw) >= HEADER_SIZE and offset + len(raw) < os.fstat(seg.fd).st_size:
            tomb = _head(len(raw) - HEADER_SIZE, 0) + _slot(UNSENT, EVICTED | DAMAGED)
            os.pwrite(seg.fd, tomb, offset)  # read as a dropped record at every later start: quarantined once
            seg.dead += len(raw)
        else:  # the tail: cut off (nothing after it is whole)
            os.ftruncate(seg.fd, offset)
            seg.size = offset

    def _add_lost_entries(self) -> None:
        """Every seq sent, not acknowledged, without an intact record: a lost entry (the learner is told)."""
        have = {e.seq for e in self.inflight}
        low = max(self.acked + 1, self.next_seq - MAX_INFLIGHT)
        missing = [s for s in range(low, self.next_seq) if s not in have]
        if not missing:
            return
        self.lost_sent += len(missing)
        self.inflight = deque(sorted([*self.inflight, *(Entry(-1, 0, 0, s, False, lost=True) for s in missing)],
                                     key=lambda e: e.seq))
        log.warning("spool %s: %d sent Steps lost to damage (seqs %d..%d): the learner is told, delivery goes on",
                    self.folder, len(missing), missing[0], missing[-1])

    def close(self) -> None:
        self.log.flush()
        for seg in self._segments.values():
            os.close(seg.fd)
        self._segments.clear()
        os.close(self._acked_fd)
        os.close(self._seq_fd)
        self._lock_file.close()


def _parse_head(buf: bytes, offset: int, end: int) -> tuple[int, int] | None:
    """(size, data crc) of an intact head at `offset` whose record fits before `end`, else None."""
    if offset + HEADER_SIZE > end:
        return None
    magic, size, data_crc, head_crc = _HEAD.unpack_from(buf, offset)
    if magic != MAGIC or zlib.crc32(buf[offset:offset + 12]) != head_crc or offset + HEADER_SIZE + size > end:
        return None
    return size, data_crc


def _records_in(raw: bytes) -> int:
    """How many records damaged bytes held: their intact heads, plus one if they start with none."""
    heads, at = 0, raw.find(MAGIC)
    while at >= 0:
        heads += _parse_head(raw, at, len(raw)) is not None
        at = raw.find(MAGIC, at + 1)
    return heads + (_parse_head(raw, 0, len(raw)) is None)


def _parse_slot(buf: bytes, offset: int) -> tuple[int, int] | None:
    seq, flags, crc = _SLOT.unpack_from(buf, offset)
    return (seq, flags) if zlib.crc32(buf[offset:offset + _SLOT_VALUE.size]) == crc else None


def _slot_seq(raw: bytes) -> int:
    """The seq a damaged record's slot still names (UNSENT if it names none)."""
    if len(raw) < HEADER_SIZE:
        return UNSENT
    slot = _parse_slot(raw, _HEAD.size)
    return slot[0] if slot is not None and not slot[1] & EVICTED else UNSENT


def _record_at(buf: bytes, offset: int, acked: int) -> tuple[int, int, int] | None:
    """(size, seq, flags) of an intact record at `offset` (a dropped or delivered one's data is not checked)."""
    head = _parse_head(buf, offset, len(buf))
    if head is None:
        return None
    slot = _parse_slot(buf, offset + _HEAD.size)
    if slot is None:
        return None
    size, data_crc = head
    start = offset + HEADER_SIZE
    done = slot[1] & EVICTED or UNSENT < slot[0] <= acked
    if not done and zlib.crc32(buf[start:start + size]) != data_crc:
        return None
    return size, slot[0], slot[1]


def _scan(buf: bytes, acked: int) -> Iterator[tuple[int, int, tuple[int, int, int] | None]]:
    """(offset, end, (size, seq, flags) or None for damaged bytes) over a whole segment file's content."""
    offset = 0
    while offset < len(buf):
        record = _record_at(buf, offset, acked)
        if record is not None:
            end = offset + HEADER_SIZE + record[0]
            yield offset, end, record
        else:
            end = _next_record(buf, offset, acked)
            yield offset, end, None
        offset = end


def _next_record(buf: bytes, offset: int, acked: int) -> int:
    """The offset of the next intact record after a damaged one (the file's end if none)."""
    at = buf.find(MAGIC, offset + 1)
    while at >= 0:
        if _record_at(buf, at, acked) is not None:
            return at
        at = buf.find(MAGIC, at + 1)
    return len(buf)


def _write_counter(fd: int, value: int) -> None:
    os.pwrite(fd, _COUNTER.pack(value, zlib.crc32(value.to_bytes(8, "little", signed=True))), 0)


def _read_counter(fd: int, path: Path, spool: Spool) -> int | None:
    """The counter in `path`; None if empty, or damaged (then quarantined: a restart may re-send Steps the
    learner already has, which it drops, and never reuses a seq it has seen)."""
    raw = os.pread(fd, _COUNTER.size, 0)
    if not raw:
        return None
    if len(raw) == _COUNTER.size:
        value, crc = _COUNTER.unpack(raw)
        if zlib.crc32(raw[:8]) == crc:
            return value
    spool.quarantine(path.name, f"the counter file {path.name}", raw,
                     "nothing: rebuilt from the records (delivered Steps may be sent again; the learner drops them)")
    return None


def _truncate_quietly(fd: int, size: int) -> None:
    with contextlib.suppress(OSError):
        os.ftruncate(fd, size)


def _lock(folder: Path) -> object:
    f = open(folder / "lock", "w")  # noqa: SIM115 - held for the spool's life
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        f.close()
        raise SpoolLockedError(f"spool {folder} is in use by another actor (one actor per robot and folder)") from exc
    return f
