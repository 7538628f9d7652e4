"""Atomic file writes: temp file, fsync, rename — a process killed mid-write leaves the previous file
intact. Used by the learner's checkpoints and by every process's stats file.

Files read back to decide something (the learner's `epoch.json`) are written with `write_json_checked`: the
JSON carries a SHA-256 of its other fields, and `read_json_checked` raises `DamagedFileError` for a file
that fails it (garbled, cut, not JSON); `quarantine` moves such a file aside, never deleting it."""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO


def fsync_path(path: Path) -> None:
    """Flushes a file or folder (a folder: the names just created or renamed in it) to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: str | Path, write: Callable[[BinaryIO], Any]) -> None:
    """Calls `write(file)` on a temp file next to `path`, fsyncs it, then renames it over `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes it private; a checkpoint is meant to be read
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_path(path.parent)


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    write_atomic(path, lambda f: f.write(data))


def write_json_atomic(path: str | Path, data: Any) -> None:
    write_bytes_atomic(path, json.dumps(data, indent=1).encode())


class DamagedFileError(ValueError):
    """A file failed its checksum or does not parse."""


def _digest(body: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


def write_json_checked(path: str | Path, data: dict[str, Any]) -> None:
    """`data` as JSON with a `sha256` of its other fields (atomic)."""
    write_json_atomic(path, {**data, "sha256": _digest(data)})


def read_json_checked(path: str | Path) -> dict[str, Any]:
    """What `write_json_checked` wrote; DamagedFileError if it fails its checksum (OSError if unreadable).

    A file without `sha256` (written before checksums) is returned as it is."""
    try:
        data = json.loads(Path(path).read_text())
    except ValueError as exc:
        raise DamagedFileError(f"{Path(path).name}: not JSON ({exc})") from None
    if not isinstance(data, dict):
        raise DamagedFileError(f"{Path(path).name}: not a JSON object")
    if "sha256" in data:
        body = {k: v for k, v in data.items() if k != "sha256"}
        if _digest(body) != data["sha256"]:
            raise DamagedFileError(f"{Path(path).name}: fails its checksum")
        return body
    return data


def quarantine(path: str | Path, folder: str | Path) -> Path:
    """Moves a damaged file into `folder` (created), under its name and the time; returns where it went."""
    path, folder = Path(path), Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    target = folder / f"{path.name}.{time.time_ns()}"
    os.replace(path, target)
    return target
