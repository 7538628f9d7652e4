"""MCAP recording of what a process sends and receives (docs/how-it-works.md, "A run folder").

One file per run, one channel per key expression, msgpack payloads exactly as they travelled, each
channel's schema named after the message type (`pvp4real.Step`, ...). Steps can also be written in forms
Foxglove Studio opens: `common.views` (JSON scalars, `foxglove.CompressedImage`, ...) on `<key>/scalars`, ...
Every message is written unchunked and flushed at once, so a process killed with SIGKILL leaves a file
whose messages up to the kill are all readable (`read_records` stops cleanly at a truncated tail).

Damage: each message's `sequence` field holds the CRC-32 of its payload (files whose header names the
library `LIBRARY`). `read_records` checks it; a record that fails (or bytes that are no record: an opcode or
a length garbled) is skipped to the next intact record (the one right after it when its length is intact,
else the next message whose CRC holds), counted in `Damage`, its bytes copied to the quarantine folder
when one is given, and logged once. Cost: the damaged messages, plus the messages of a channel whose
registration lay in the damaged bytes. A cut tail (a writer killed mid-record) ends the file, uncounted.
Files of older versions (no CRCs) are read up to their first damage, which ends them.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import mmap
import os
import re
import struct
import threading
import time
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from pvp4real.common.files import write_bytes_atomic
from pvp4real.common.ratelog import RateLimitedLog
from pvp4real.common.views import step_views

MESSAGE_ENCODING = "msgpack"
SCHEMA_PREFIX = "pvp4real."
LIBRARY = "pvp4real crc32"  # the header's library: every message's sequence is the CRC-32 of its payload
MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_DATA_END = 0x01, 0x02, 0x03, 0x04, 0x05, 0x0F
_MESSAGE_HEAD = struct.Struct("<HIQQ")
log = logging.getLogger("pvp4real.recording")
_rlog = RateLimitedLog(log)


@dataclass(frozen=True)
class Record:
    """One recorded message: its key expression, message type, payload and log time (ns, wall clock)."""

    key: str
    schema: str
    data: bytes
    log_time_ns: int


class _AppendFile:
    """The file under the MCAP writer: each write lands whole or not at all (a full disk cuts it back)."""

    def __init__(self, path: Path) -> None:
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self.pos = 0

    def write(self, data: bytes) -> int:
        view, start = memoryview(data), self.pos
        try:
            while view:
                n = os.pwrite(self.fd, view, self.pos)
                if n == 0:
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                self.pos += n
                view = view[n:]
        except OSError:
            self.pos = start
            with contextlib.suppress(OSError):
                os.ftruncate(self.fd, start)  # no half record: the file stays readable to its end
            raise
        return len(data)

    def tell(self) -> int:
        return self.pos

    def flush(self) -> None:
        pass

    def fileno(self) -> int:
        return self.fd

    def close(self) -> None:
        os.close(self.fd)


class Recorder:
    """Appends messages to one MCAP file; thread-safe; use as a context manager (the footer is written on close).

    A write that fails (a full disk, a read-only folder) raises and leaves the file as it was before it, so
    writing can go on once there is space; a channel whose registration failed is registered again."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: Any = _AppendFile(self.path)
        self._writer = Writer(self._file, use_chunking=False, compression=CompressionType.NONE)
        self._writer.start(profile="", library=LIBRARY)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._lock = threading.Lock()
        self._closed = False
        self.count = 0

    def _channel(self, key: str, schema: str) -> int:
        if key not in self._channels:
            if schema not in self._schemas:
                self._schemas[schema] = self._writer.register_schema(SCHEMA_PREFIX + schema, "", b"")
            self._channels[key] = self._writer.register_channel(key, MESSAGE_ENCODING, self._schemas[schema])
        return self._channels[key]

    def write(self, key: str, schema: str, data: bytes, log_time_ns: int | None = None) -> None:
        """Records one message (schema: the message type name, e.g. "Step") and flushes it to the OS."""
        stamp = time.time_ns() if log_time_ns is None else log_time_ns
        with self._lock:
            if self._closed:
                return
            known = (set(self._channels), set(self._schemas))
            try:
                channel = self._channel(key, schema)
                data = bytes(data)
                self._writer.add_message(channel, log_time=stamp, data=data, publish_time=stamp,
                                         sequence=zlib.crc32(data))
            except OSError:
                self._forget_new(*known)
                raise
            self.count += 1

    def write_json(self, key: str, schema: str, json_schema: dict, obj: dict, log_time_ns: int | None = None) -> None:
        """Records `obj` as a JSON message under a JSON-schema'd channel (what Foxglove Studio plots and shows)."""
        stamp = time.time_ns() if log_time_ns is None else log_time_ns
        with self._lock:
            if self._closed:
                return
            known = (set(self._channels), set(self._schemas))
            try:
                if key not in self._channels:
                    if schema not in self._schemas:
                        self._schemas[schema] = self._writer.register_schema(
                            schema, "jsonschema", json.dumps(json_schema).encode())
                    self._channels[key] = self._writer.register_channel(key, "json", self._schemas[schema])
                data = json.dumps(obj).encode()
                self._writer.add_message(self._channels[key], log_time=stamp, data=data, publish_time=stamp,
                                         sequence=zlib.crc32(data))
            except OSError:
                self._forget_new(*known)
                raise
            self.count += 1

    def _forget_new(self, channels: set[str], schemas: set[str]) -> None:
        """A failed write lost the registrations it carried (the writer sends them with the message): register
        them again next time."""
        for key in set(self._channels) - channels:
            del self._channels[key]
        for name in set(self._schemas) - schemas:
            del self._schemas[name]

    def sync(self) -> None:
        """Makes every message written so far durable on disk (fsync), not only handed to the OS."""
        with self._lock:
            if not self._closed:
                self._file.flush()
                os.fsync(self._file.fileno())

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()
            except OSError:  # no room for the footer: the messages stay readable without it
                pass
            finally:
                self._file.close()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def record_step_for_foxglove(recorder: Recorder, key: str, data: bytes, log_time_ns: int | None = None) -> None:
    """A Step's Foxglove views (`common.views.step_views`: scalars, RGB JPEG as sent, depth, box) beside it.

    The same messages the learner's live view serves, so one Foxglove layout opens both; call only on a
    validated Step."""
    stamp = time.time_ns() if log_time_ns is None else log_time_ns
    for view in step_views(key, data, stamp):
        recorder.write_json(view.topic, view.schema, view.json_schema, view.message, stamp)


@dataclass
class Damage:
    """What `read_records` found damaged: regions skipped, their bytes, and where they were copied."""

    quarantine: Path | None = None
    regions: int = 0
    bytes: int = 0
    copies: list[str] = field(default_factory=list)

    def note(self, path: Path, start: int, raw: bytes) -> None:
        self.regions += 1
        self.bytes += len(raw)
        where = "not copied"
        if self.quarantine is not None:
            target = self.quarantine / f"{path.name}.{start}.bad"
            try:
                write_bytes_atomic(target, raw)
                self.copies.append(str(target))
                where = f"copied to {target}"
            except OSError as exc:
                where = f"not copied: {exc.strerror}"
        _rlog.warning(("record-damaged", str(path)), "record %s: %d damaged bytes at offset %d skipped (%s); the "
                      "messages in them are lost, reading goes on with the next intact record (%d damaged so far)",
                      path, len(raw), start, where, self.regions)


def record_files(run_dir: Path) -> list[Path]:
    """A learner run folder's MCAP records in the order they were written (record-0, record-1 after a resume, ...)."""
    found = [(int(m.group(1)), p) for p in run_dir.glob("record-*.mcap") if (m := re.match(r"record-(\d+)", p.stem))]
    return [p for _, p in sorted(found)]


def read_records(paths: Iterable[str | Path], schema: str | None = None,
                 damage: Damage | None = None) -> Iterator[Record]:
    """Every intact message of the files, in file then write order; damaged ones skipped (and noted in
    `damage`); a truncated tail (killed writer) ends a file."""
    damage = damage if damage is not None else Damage()
    for path in paths:
        with open(path, "rb") as f:
            if os.fstat(f.fileno()).st_size == 0:
                continue
            with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
                yield from _Reader(Path(path), buf, schema, damage).records()


class _Reader:
    """One MCAP file's records, parsed by hand so that damage can be skipped."""

    def __init__(self, path: Path, buf: mmap.mmap, schema: str | None, damage: Damage) -> None:
        self.path, self.buf, self.want, self.damage = path, buf, schema, damage
        self.schemas: dict[int, str] = {}
        self.channels: dict[int, tuple[str, str]] = {}
        self.checked = False

    def records(self) -> Iterator[Record]:
        buf, pos = self.buf, len(MAGIC)
        if buf[:len(MAGIC)] != MAGIC:
            return
        while pos + 9 <= len(buf):
            opcode, length = buf[pos], int.from_bytes(buf[pos + 1:pos + 9], "little")
            end = pos + 9 + length
            if (opcode, length) in ((OP_DATA_END, 4), (OP_FOOTER, 20)):
                return
            record, ok = self._parse(opcode, pos + 9, end) if end <= len(buf) else (None, False)
            if ok:
                if record is not None:
                    yield record
                pos = end
                continue
            if end > len(buf) and not (self.checked and self._next_message(pos + 1) < len(buf)):
                return  # a cut tail: the writer was killed mid-record
            pos = self._skip(pos, end)

    def _framing_ok(self, opcode: int) -> bool:
        return 0x01 <= opcode <= 0x0F

    def _parse(self, opcode: int, start: int, end: int) -> tuple[Record | None, bool]:
        try:
            if opcode == OP_MESSAGE:
                return self._message(start, end)
            if opcode == OP_SCHEMA:
                sid, at = _u16(self.buf, start), start + 2
                name, _ = _string(self.buf, at, end)
                self.schemas[sid] = name.removeprefix(SCHEMA_PREFIX)
            elif opcode == OP_CHANNEL:
                cid, sid = _u16(self.buf, start), _u16(self.buf, start + 2)
                topic, _ = _string(self.buf, start + 4, end)
                self.channels[cid] = (topic, self.schemas.get(sid, ""))
            elif opcode == OP_HEADER:
                _, at = _string(self.buf, start, end)
                library, _ = _string(self.buf, at, end)
                self.checked = library == LIBRARY
            return None, self._framing_ok(opcode)
        except (ValueError, UnicodeDecodeError, IndexError, struct.error):
            return None, False

    def _message(self, start: int, end: int) -> tuple[Record | None, bool]:
        if end - start < _MESSAGE_HEAD.size:
            return None, False
        cid, sequence, log_time, _ = _MESSAGE_HEAD.unpack_from(self.buf, start)
        data = self.buf[start + _MESSAGE_HEAD.size:end]
        if cid not in self.channels or (self.checked and zlib.crc32(data) != sequence):
            return None, False
        key, name = self.channels[cid]
        if self.want is not None and name != self.want:
            return None, True
        return Record(key, name, bytes(data), log_time), True

    def _skip(self, pos: int, end: int) -> int:
        """Notes the damaged bytes from `pos` and returns where reading goes on (the file's end if nowhere)."""
        if not self.checked:
            nxt = len(self.buf)  # no CRCs to find the next intact record by: the first damage ends the file
        elif end == len(self.buf) or (end + 9 <= len(self.buf) and self._framed_at(end)):
            nxt = end  # its length was intact (the next record starts there): only this record is lost
        else:
            nxt = self._next_message(pos + 1)
        self.damage.note(self.path, pos, bytes(self.buf[pos:nxt]))
        return nxt

    def _framed_at(self, pos: int) -> bool:
        """A record seems to start at `pos`: a known opcode, a length within the file, a known channel."""
        opcode, length = self.buf[pos], int.from_bytes(self.buf[pos + 1:pos + 9], "little")
        if pos + 9 + length > len(self.buf) or not self._framing_ok(opcode):
            return False
        return opcode != OP_MESSAGE or (length >= _MESSAGE_HEAD.size and _u16(self.buf, pos + 9) in self.channels)

    def _next_message(self, pos: int) -> int:
        at = self.buf.find(bytes([OP_MESSAGE]), pos)
        while at >= 0:
            length = int.from_bytes(self.buf[at + 1:at + 9], "little")
            if at + 9 + length <= len(self.buf) and self._message(at + 9, at + 9 + length)[1]:
                return at
            at = self.buf.find(bytes([OP_MESSAGE]), at + 1)
        return len(self.buf)


def _u16(buf: mmap.mmap, at: int) -> int:
    return int.from_bytes(buf[at:at + 2], "little")


def _string(buf: mmap.mmap, at: int, end: int) -> tuple[str, int]:
    n = int.from_bytes(buf[at:at + 4], "little")
    if at + 4 + n > end:
        raise ValueError("string past its record")
    return bytes(buf[at + 4:at + 4 + n]).decode(), at + 4 + n
