"""Atomic checkpoints of the learner (design §7): temp file, fsync, rename — a kill mid-write leaves the
previous checkpoint loadable.

A run folder holds `policy.zip` (the SB3 model: actor, critics and optimisers, without the buffers, which
the MCAP record rebuilds; what `pvp4real eval --policy` loads), `checkpoint.json` (the counters at that
moment) and `policy.weights` (the exported policy network as an encoded `Weights` message: no pickle; what
the actor would load).
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO

from pvp4real.common.protocol import Weights, decode, encode

MODEL = "policy.zip"
META = "checkpoint.json"
POLICY = "policy.weights"


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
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
    _fsync_dir(path.parent)


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    write_atomic(path, lambda f: f.write(data))


def write_json_atomic(path: str | Path, data: Any) -> None:
    write_bytes_atomic(path, json.dumps(data, indent=1).encode())


def save(run_dir: Path, model: Any, weights: Weights, meta: dict[str, Any]) -> None:
    """Model, exported policy, then the counters that describe them (written last: it names a complete set)."""
    write_atomic(run_dir / MODEL, model.save)
    write_bytes_atomic(run_dir / POLICY, encode(weights))
    write_json_atomic(run_dir / META, meta)


def load_meta(run_dir: Path) -> dict[str, Any] | None:
    path = run_dir / META
    if not path.is_file() or not (run_dir / MODEL).is_file():
        return None
    return json.loads(path.read_text())


def load_policy_weights(path: str | Path) -> Weights:
    """A saved policy (`policy.weights`, or a run folder holding one), decoded and validated like a received one."""
    path = Path(path)
    if path.is_dir():
        path = path / POLICY
    return decode(path.read_bytes(), Weights)
