"""Checkpoint sets while the learner runs, and `--resume` at its start.

`Checkpointer` writes one atomic set (`learner/checkpoint.py`) every `checkpoint_every_steps` transitions
and at exit. `Resume` loads the run folder's current checkpoint set and replays its MCAP records into fresh
buffers (and the watermarks); damaged sets, record regions and `epoch.json` are quarantined and counted.
"""

from __future__ import annotations

import contextlib
import logging
import time
from pathlib import Path
from typing import Any

from pvp4real.common.diskstate import DiskState
from pvp4real.common.files import quarantine, read_json_checked
from pvp4real.common.protocol import DecodeError, Message, Step, Weights, decode
from pvp4real.common.recording import Damage, read_records, record_files
from pvp4real.learner import checkpoint
from pvp4real.learner.config import LearnerConfig
from pvp4real.learner.delivery import Watermarks
from pvp4real.learner.ingest import Ingest
from pvp4real.learner.intake import IntakeCounts
from pvp4real.learner.publication import EPOCH, WeightsPublisher
from pvp4real.learner.training import Training, feed, make_model

log = logging.getLogger("pvp4real.learner")


class Checkpointer:
    """One atomic set (model, exported policy, every counter), all taken at one moment under the model lock."""

    def __init__(self, cfg: LearnerConfig, run_dir: Path, training: Training, ingest: Ingest,
                 publisher: WeightsPublisher, disk: DiskState) -> None:
        self.cfg, self.run_dir, self.training, self.ingest = cfg, run_dir, training, ingest
        self.publisher, self.disk = publisher, disk
        self.last_at = training.fed  # transitions in the buffers at the last set (or at the start)

    def due(self) -> bool:
        return self.training.fed - self.last_at >= self.cfg.checkpoint_every_steps and self.disk.due()

    def save(self) -> None:
        from pvp4real.common.policy_net import spec_hash

        training, versions = self.training, self.publisher.versions
        with training.lock:
            spec, params = training.model.export_policy()
            weights = Weights(robot="learner", t=time.monotonic(), seq=0, policy=self.cfg.policy,
                              version=max(self.publisher.published_version, 0), spec=spec, spec_hash=spec_hash(spec),
                              params=params)
            meta = {"transitions": training.fed, "steps": self.ingest.stats.steps, "updates": training.updates,
                    "version": weights.version, "epoch": versions.epoch, "counter": versions.counter,
                    "task": self.cfg.task, "variant": self.cfg.variant, "time": time.time()}
            checkpoint.save(self.run_dir, training.model, weights, meta)
        self.disk.ok()
        self.last_at = meta["transitions"]


class Resume:
    """The model a start trains: a fresh one, or with `--resume` the run folder's checkpoint set (if any)
    and every Step its records hold replayed into the buffers."""

    def __init__(self, cfg: LearnerConfig, run_dir: Path, marks: Watermarks, ingest: Ingest,
                 counts: IntakeCounts) -> None:
        self.cfg, self.run_dir, self.marks, self.ingest, self.counts = cfg, run_dir, marks, ingest, counts
        # what --resume found damaged and quarantined: checkpoint set names, record regions, epoch.json
        self.damaged: dict[str, Any] = {"checkpoint_sets": [], "records": 0, "record_bytes": 0, "epoch": 0}
        self.resumed_from: dict[str, Any] | None = None
        self.updates = 0
        self.fed = 0  # transitions replayed into the buffers

    def load_or_create(self) -> tuple[int, Any]:
        """(the highest weights epoch this run folder used, or -1; the model)."""
        meta = checkpoint.load_meta(self.run_dir, self.damaged["checkpoint_sets"]) if self.cfg.resume else None
        stored_epoch = -1
        if meta is None:
            if self.cfg.resume:
                log.warning("--resume: no checkpoint in %s, starting afresh (records still replayed)", self.run_dir)
            model = make_model(self.cfg)
        else:
            from pvp4real.learner import PVP4Real

            model = PVP4Real.load(Path(meta["dir"]) / checkpoint.MODEL, device=self.cfg.device)
            self.updates = int(meta["updates"])
            stored_epoch = int(meta.get("epoch", -1))
            self.resumed_from = meta
        if self.cfg.resume:
            self._replay_records(model)
            stored_epoch = max(stored_epoch, self._read_epoch())
        return stored_epoch, model

    def _read_epoch(self) -> int:
        """The epoch in `epoch.json`; -1 if there is none. A damaged one is quarantined and costs nothing: the
        epoch then comes from the checkpoint set and the wall clock (versions still go up)."""
        path = self.run_dir / EPOCH
        try:
            return int(read_json_checked(path)["epoch"])
        except OSError:
            return -1
        except (ValueError, KeyError, TypeError) as exc:
            self.damaged["epoch"] += 1
            where = quarantine(path, self.run_dir / checkpoint.QUARANTINE)
            log.warning("--resume: %s is damaged (%s): moved to %s; the epoch comes from the checkpoint set and "
                        "the clock (weights versions still only go up)", EPOCH, exc, where)
            return -1

    def _replay_records(self, model: Any) -> None:
        """Rebuilds the buffers and the watermarks from every Step recorded in this run folder."""
        count = 0
        damage = Damage(quarantine=self.run_dir / checkpoint.QUARANTINE)
        for rec in read_records(record_files(self.run_dir), damage=damage):
            if rec.schema == "Durable":
                with contextlib.suppress(DecodeError):
                    mark = decode(rec.data, Message)
                    self.marks.advance(mark.robot, mark.seq)
            elif rec.schema == "Step":
                count += self._replay_step(model, rec.data)
        self.marks.take_changed()
        log.info("resume: replayed %d recorded Steps into %d transitions", count, self.fed)
        if damage.regions:
            self._after_damaged_records(damage)

    def _replay_step(self, model: Any, data: bytes) -> int:
        """1 if the recorded Step was taken again (its transition, if any, fed), 0 if it could not be."""
        try:
            step = decode(data, Step)
            transition = self.ingest.add(step)
        except (DecodeError, ValueError):
            return 0
        self.marks.advance(step.robot, step.seq)
        if transition is not None:
            feed(model, transition)
            self.fed += 1
        self.counts.note_step(step, transition is not None)
        return 1

    def _after_damaged_records(self, damage: Damage) -> None:
        """Damaged records cost their Steps (never trained on); the watermarks they held are unknown, so each
        robot's next Step is taken as its next: no actor waits on a seq only the damaged bytes knew."""
        self.damaged["records"], self.damaged["record_bytes"] = damage.regions, damage.bytes
        self.marks.forget()
        log.warning("--resume: %d damaged regions of the records (%d bytes) skipped, copied to %s: their Steps are "
                    "lost to the buffers; watermarks are relearned from the robots' next Steps",
                    damage.regions, damage.bytes, self.run_dir / checkpoint.QUARANTINE)
