"""Atomic checkpoints of the learner (design §7): temp file, fsync, rename — a kill mid-write leaves the
previous checkpoint loadable.

A run folder holds `policy.zip` (the SB3 model: actor, critics and optimisers, without the buffers, which
the MCAP record rebuilds; what `pvp4real eval --policy` loads), `checkpoint.json` (the counters at that
moment) and `policy.weights` (the exported policy network as an encoded `Weights` message: no pickle; what
the actor would load).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from pvp4real.common.files import write_atomic, write_bytes_atomic, write_json_atomic
from pvp4real.common.protocol import Weights, decode, encode

__all__ = ["load_meta", "load_policy_weights", "save", "write_atomic", "write_bytes_atomic", "write_json_atomic"]

MODEL = "policy.zip"
META = "checkpoint.json"
POLICY = "policy.weights"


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
