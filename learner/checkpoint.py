"""Checkpoints of the learner as one atomic set (design §7): a kill at any instant leaves the previous set or
the next one, never a mix.

A set is a folder `checkpoints/<n>/` holding `policy.zip` (the SB3 model: actor, critics and optimisers,
without the buffers, which the MCAP record rebuilds), `policy.weights` (the exported policy network as an
encoded `Weights` message: no pickle; what the actor would load) and `checkpoint.json` (every counter at
that moment: updates, transitions, the weights epoch and counter). It is written as `.<n>.tmp/` (each file
fsynced), renamed to `<n>/`, and then the one pointer is switched: the symlink `current` → `checkpoints/<n>`
is replaced by a rename (atomic on POSIX). Loading follows `current` only, so a set is used only once it
is complete. The two newest sets are kept; older ones and stray `.tmp` folders go after the switch.

In the run folder, `policy.zip`, `policy.weights` and `checkpoint.json` are symlinks through `current`
(made once), so `pvp4real eval --policy <run>/policy.zip` and the other readers always see the current set.
A run folder of the older flat layout (real files there, no `current`) still loads.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

from pvp4real.common.files import fsync_path, write_atomic, write_bytes_atomic, write_json_atomic
from pvp4real.common.protocol import Weights, decode, encode

__all__ = ["current_set", "load_meta", "load_policy_weights", "save", "write_atomic", "write_bytes_atomic",
           "write_json_atomic"]

MODEL = "policy.zip"
META = "checkpoint.json"
POLICY = "policy.weights"
SETS = "checkpoints"
CURRENT = "current"
KEEP = 2


def _write_file(path: Path, write: Any) -> None:
    with open(path, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())


def _set_numbers(sets: Path) -> list[int]:
    out = []
    for p in sets.iterdir() if sets.is_dir() else ():
        name = p.name.strip(".").removesuffix(".tmp")
        if name.isdigit():
            out.append(int(name))
    return sorted(out)


def save(run_dir: Path, model: Any, weights: Weights, meta: dict[str, Any]) -> Path:
    """Writes a new set and switches `current` to it; returns the set's folder."""
    sets = run_dir / SETS
    sets.mkdir(parents=True, exist_ok=True)
    number = max(_set_numbers(sets), default=0) + 1
    tmp, final = sets / f".{number:06d}.tmp", sets / f"{number:06d}"
    tmp.mkdir()
    _write_file(tmp / MODEL, model.save)
    _write_file(tmp / POLICY, lambda f: f.write(encode(weights)))
    _write_file(tmp / META, lambda f: f.write(json.dumps({**meta, "set": number}, indent=1).encode()))
    fsync_path(tmp)
    os.replace(tmp, final)
    fsync_path(sets)
    _point(run_dir / CURRENT, f"{SETS}/{final.name}")
    for name in (MODEL, POLICY, META):  # the run folder's names, through the pointer (made once)
        link = run_dir / name
        if not (link.is_symlink() and os.readlink(link) == f"{CURRENT}/{name}"):
            _point(link, f"{CURRENT}/{name}")
    _prune(sets, keep_from=number - KEEP + 1)
    return final


def _point(link: Path, target: str) -> None:
    """Makes `link` a symlink to `target` in one rename (the old link, or file, is replaced atomically)."""
    tmp = link.with_name(f".{link.name}.tmp")
    if tmp.is_symlink() or tmp.exists():
        tmp.unlink()
    os.symlink(target, tmp)
    os.replace(tmp, link)
    fsync_path(link.parent)


def _prune(sets: Path, keep_from: int) -> None:
    for p in sets.iterdir():
        stale_tmp = p.name.startswith(".")
        if stale_tmp or (p.name.isdigit() and int(p.name) < keep_from):
            shutil.rmtree(p, ignore_errors=True)


def current_set(run_dir: Path) -> Path | None:
    """The folder of the complete set `current` names (or the run folder itself in the flat layout)."""
    pointer = run_dir / CURRENT
    folder = pointer.resolve() if pointer.is_symlink() else run_dir
    if (folder / META).is_file() and (folder / MODEL).is_file() and (folder / POLICY).is_file():
        return folder
    if folder == run_dir and (run_dir / META).is_file() and (run_dir / MODEL).is_file():
        return run_dir  # flat layout without policy.weights
    return None


def load_meta(run_dir: Path) -> dict[str, Any] | None:
    """The counters of the current set, with `"dir"`: the set's folder (load the model from there)."""
    folder = current_set(run_dir)
    if folder is None:
        return None
    return {**json.loads((folder / META).read_text()), "dir": str(folder)}


def load_policy_weights(path: str | Path) -> Weights:
    """A saved policy (`policy.weights`, or a run folder holding one), decoded and validated like a received one."""
    path = Path(path)
    if path.is_dir():
        folder = current_set(path)
        path = (folder or path) / POLICY
    return decode(path.read_bytes(), Weights)
