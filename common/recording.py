"""MCAP recording of what a process sends and receives (design §8).

One file per run, one channel per key expression, msgpack payloads exactly as they travelled, each
channel's schema named after the message type (`pvp4real.Step`, ...). Steps can also be written in forms
Foxglove Studio opens: `common.views` (JSON scalars, `foxglove.CompressedImage`, ...) on `<key>/scalars`, ...
Every message is written unchunked and flushed at once, so a process killed with SIGKILL leaves a file
whose messages up to the kill are all readable (`read_records` stops cleanly at a truncated tail).
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from mcap.exceptions import McapError
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from pvp4real.common.views import step_views

MESSAGE_ENCODING = "msgpack"
SCHEMA_PREFIX = "pvp4real."


@dataclass(frozen=True)
class Record:
    """One recorded message: its key expression, message type, payload and log time (ns, wall clock)."""

    key: str
    schema: str
    data: bytes
    log_time_ns: int


class Recorder:
    """Appends messages to one MCAP file; thread-safe; use as a context manager (the footer is written on close)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: BinaryIO = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._file, use_chunking=False, compression=CompressionType.NONE)
        self._writer.start(profile="", library="pvp4real")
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
            channel = self._channel(key, schema)
            self._writer.add_message(channel, log_time=stamp, data=bytes(data), publish_time=stamp, sequence=self.count)
            self._file.flush()
            self.count += 1

    def write_json(self, key: str, schema: str, json_schema: dict, obj: dict, log_time_ns: int | None = None) -> None:
        """Records `obj` as a JSON message under a JSON-schema'd channel (what Foxglove Studio plots and shows)."""
        stamp = time.time_ns() if log_time_ns is None else log_time_ns
        with self._lock:
            if self._closed:
                return
            if key not in self._channels:
                if schema not in self._schemas:
                    self._schemas[schema] = self._writer.register_schema(
                        schema, "jsonschema", json.dumps(json_schema).encode())
                self._channels[key] = self._writer.register_channel(key, "json", self._schemas[schema])
            data = json.dumps(obj).encode()
            self._writer.add_message(self._channels[key], log_time=stamp, data=data, publish_time=stamp,
                                     sequence=self.count)
            self._file.flush()
            self.count += 1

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
            self._writer.finish()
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


def read_records(paths: Iterable[str | Path], schema: str | None = None) -> Iterator[Record]:
    """Every message of the files, in file then write order; a truncated tail (killed writer) ends a file."""
    for path in paths:
        with open(path, "rb") as f:
            yield from _read_one(f, schema)


def _read_one(f: BinaryIO, schema: str | None) -> Iterator[Record]:
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}
    try:
        for rec in StreamReader(f, skip_magic=False).records:
            if isinstance(rec, Schema):
                schemas[rec.id] = rec.name.removeprefix(SCHEMA_PREFIX)
            elif isinstance(rec, Channel):
                channels[rec.id] = (rec.topic, schemas.get(rec.schema_id, ""))
            elif isinstance(rec, Message) and rec.channel_id in channels:
                key, name = channels[rec.channel_id]
                if schema is None or name == schema:
                    yield Record(key, name, bytes(rec.data), rec.log_time)
    except (McapError, EOFError, ValueError):
        return  # the writer was killed mid-record: everything before it was yielded
