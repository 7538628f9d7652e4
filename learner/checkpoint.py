"""Checkpoints of the learner as one atomic set: a kill at any instant leaves the previous set or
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

Damage: `checkpoint.json` holds the SHA-256 of the set's other two files and a checksum of itself
(`sha256` of its other fields). A set that fails a check (a file missing, garbled or cut) is not loaded:
`find_set` takes the newest set that passes, newest first from the one `current` names. On `--resume`
(`load_meta(run, quarantined=[])`) a damaged set is moved to `quarantine/` in the run folder (never
deleted), logged once with what it costs (the updates made since the previous set; transitions are
rebuilt from the records anyway), counted, and `current` is pointed at the set used. Sets written before
checksums existed load unchecked.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import time
from pathlib import Path
from typing import Any

from pvp4real.common.files import fsync_path, write_atomic, write_bytes_atomic, write_json_atomic
from pvp4real.common.protocol import Weights, decode, encode

__all__ = [
    "DamagedSetError",
    "current_set",
    "find_set",
    "load_meta",
    "load_policy_weights",
    "save",
    "verify",
    "write_atomic",
    "write_bytes_atomic",
    "write_json_atomic",
]

MODEL = "policy.zip"
META = "checkpoint.json"
POLICY = "policy.weights"
SETS = "checkpoints"
CURRENT = "current"
KEEP = 2
QUARANTINE = "quarantine"
log = logging.getLogger("pvp4real.learner")


class DamagedSetError(ValueError):
    """A checkpoint set fails its checksums (the message says which file)."""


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
    try:
        _write_set(tmp, model, weights, {**meta, "set": number})
    except OSError:  # a full disk: the half-written set goes at once, not at the next save
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    os.replace(tmp, final)
    fsync_path(sets)
    _point(run_dir / CURRENT, f"{SETS}/{final.name}")
    for name in (MODEL, POLICY, META):  # the run folder's names, through the pointer (made once)
        link = run_dir / name
        if not (link.is_symlink() and os.readlink(link) == f"{CURRENT}/{name}"):
            _point(link, f"{CURRENT}/{name}")
    _prune(sets, keep_from=number - KEEP + 1)
    return final


def _write_set(tmp: Path, model: Any, weights: Weights, meta: dict[str, Any]) -> None:
    _write_file(tmp / MODEL, model.save)
    _write_file(tmp / POLICY, lambda f: f.write(encode(weights)))
    body = {**meta, "files": {name: _sha256(tmp / name) for name in (MODEL, POLICY)}}
    _write_file(tmp / META, lambda f: f.write(json.dumps({**body, "sha256": _digest(body)}, indent=1).encode()))
    fsync_path(tmp)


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


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            digest.update(chunk)
    return digest.hexdigest()


def _digest(body: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


def verify(folder: Path) -> dict[str, Any]:
    """The set's `checkpoint.json`, once every checksum passes; DamagedSetError naming what fails."""
    try:
        meta = json.loads((folder / META).read_text())
    except (OSError, ValueError) as exc:
        raise DamagedSetError(f"{META}: {exc}") from None
    if not isinstance(meta, dict):
        raise DamagedSetError(f"{META}: not an object")
    if "sha256" not in meta:  # written before checksums: the files must at least be there
        needed = (MODEL, POLICY) if folder.parent.name == SETS else (MODEL,)  # the flat layout may lack weights
        missing = [n for n in needed if not (folder / n).is_file()]
        if missing:
            raise DamagedSetError(f"{', '.join(missing)} missing")
        return meta
    body = {k: v for k, v in meta.items() if k != "sha256"}
    if _digest(body) != meta["sha256"]:
        raise DamagedSetError(f"{META}: fails its checksum")
    for name, want in dict(body.get("files", {})).items():
        try:
            got = _sha256(folder / name)
        except OSError as exc:
            raise DamagedSetError(f"{name}: {exc.strerror}") from None
        if got != want:
            raise DamagedSetError(f"{name}: fails its checksum")
    return meta


def _candidates(run_dir: Path) -> list[Path]:
    """The set `current` names first, then every other complete set, newest first (or the flat layout)."""
    pointer, sets = run_dir / CURRENT, run_dir / SETS
    first = [pointer.resolve()] if pointer.is_symlink() else []
    others = [sets / p.name for p in sorted(sets.iterdir(), reverse=True)
              if p.name.isdigit()] if sets.is_dir() else []
    flat = [run_dir] if not first and (run_dir / META).is_file() and not (run_dir / META).is_symlink() else []
    return [*first, *(p for p in others if p not in first), *flat]


def find_set(run_dir: Path, quarantined: list[str] | None = None) -> tuple[Path, dict[str, Any]] | None:
    """(folder, counters) of the newest set that passes its checks. With a `quarantined` list, the damaged
    sets met on the way are moved to `<run>/quarantine/` (their names appended) and `current` is pointed at
    the set returned."""
    quarantine = quarantined is not None
    for folder in _candidates(run_dir):
        if not folder.is_dir():
            continue
        try:
            meta = verify(folder)
        except DamagedSetError as exc:
            if quarantined is not None:
                _quarantine_set(run_dir, folder, str(exc))
                quarantined.append(folder.name)
            continue
        if quarantine and folder != run_dir and (run_dir / CURRENT).resolve() != folder:
            _point(run_dir / CURRENT, f"{SETS}/{folder.name}")
        return folder, meta
    return None


def _quarantine_set(run_dir: Path, folder: Path, why: str) -> None:
    if folder == run_dir:
        log.warning("checkpoint in %s is damaged (%s); not loaded", run_dir, why)
        return
    target = run_dir / QUARANTINE / f"checkpoint-{folder.name}-{int(time.time())}"
    target.parent.mkdir(parents=True, exist_ok=True)
    os.replace(folder, target)
    log.warning("checkpoint set %s is damaged (%s): moved to %s; resuming from the previous set (the updates "
                "made since it are lost; transitions are rebuilt from the records); the quarantined set may be "
                "inspected, then deleted", folder.name, why, target)


def current_set(run_dir: Path) -> Path | None:
    """The folder of the newest complete set that passes its checks (or the run folder in the flat layout)."""
    found = find_set(run_dir)
    return found[0] if found is not None else None


def load_meta(run_dir: Path, quarantined: list[str] | None = None) -> dict[str, Any] | None:
    """The counters of the newest intact set, with `"dir"`: the set's folder (load the model from there);
    `quarantined`: see `find_set`."""
    found = find_set(run_dir, quarantined)
    if found is None:
        return None
    folder, meta = found
    return {**meta, "dir": str(folder)}


def load_policy_weights(path: str | Path) -> Weights:
    """A saved policy (`policy.weights`, or a run folder holding one), decoded and validated like a received one."""
    path = Path(path)
    if path.is_dir():
        folder = current_set(path)
        path = (folder or path) / POLICY
    return decode(path.read_bytes(), Weights)
