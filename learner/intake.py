"""Step intake: the drain thread, from a robot's queued payload to a recorded, acknowledged, ingested Step.

The Zenoh Step callback only puts the payload into its robot's bounded queue (`delivery.RobotInbox`). The
drain thread takes the queues round robin: decodes, drops what it already has (by robot seq and by
(episode, index)) *before* recording, checks the human label against the Takeovers received, records the
rest to MCAP (flushed), has the watermark published (`acks.Acknowledger`), then rebuilds transitions
(`Ingest`) and hands them to the training schedule. It never waits for the model: training never paces
ingest.
"""

from __future__ import annotations

import collections
import logging
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from pvp4real.common import topics
from pvp4real.common.diskstate import DiskState
from pvp4real.common.protocol import DecodeError, Message, Step, decode, encode
from pvp4real.common.ratelog import RateLimitedLog
from pvp4real.common.recording import Recorder, record_step_for_foxglove
from pvp4real.learner.acks import Acknowledger
from pvp4real.learner.config import LearnerConfig
from pvp4real.learner.delivery import RobotInbox
from pvp4real.learner.ingest import Ingest, frame_of, task_mismatch
from pvp4real.learner.labels import TakeoverLedger, as_novice
from pvp4real.learner.publication import Guarded
from pvp4real.learner.robot_stats import RobotStats
from pvp4real.learner.training import DRAIN_WAIT_S, FreeRunning

log = logging.getLogger("pvp4real.learner")
DURABLE_LOG = 2000  # (robot, seq, arrived, durable) kept for the delivery-latency figures


class IntakeCounts:
    """What intake counted: malformed and foreign Steps, lost seqs, takeovers, per-robot figures."""

    def __init__(self) -> None:
        self.bad = 0
        self.task_mismatch: dict[str, int] = {}  # robot -> Steps dropped for carrying the other task's content
        self.lost_at_actor: dict[str, int] = {}  # robot -> seqs its actor lost to a damaged spool record
        self.takeovers: list[bool] = []
        self.robot_stats = RobotStats()  # per robot: transitions, takeover rate, weights lag
        self.durable_log: collections.deque[tuple[str, int, float, float]] = collections.deque(maxlen=DURABLE_LOG)

    def note_step(self, step: Step, transition: bool) -> None:
        self.robot_stats.step(step.robot, step.weights_version, step.intervened, step.done, transition)
        if not step.done:
            self.takeovers.append(bool(step.intervened))
            del self.takeovers[:-20_000]

    def report(self) -> dict[str, Any]:
        recent = self.takeovers[-500:]
        log_ = list(self.durable_log)
        return {"bad_messages": self.bad, "task_mismatch": dict(self.task_mismatch),
                "lost_at_actor": dict(self.lost_at_actor),
                "takeover_rate_recent": float(np.mean(recent)) if recent else 0.0,
                "takeover_history": _windowed(self.takeovers, 100), "robots": self.robot_stats.report(),
                "durable_log": {"robot": [e[0] for e in log_], "seq": [e[1] for e in log_],
                                "arrived": [e[2] for e in log_], "durable": [e[3] for e in log_]}}


def _windowed(flags: list[bool], window: int) -> list[float]:
    return [float(np.mean(flags[i:i + window])) for i in range(0, len(flags) - window + 1, window)]


@dataclass
class IntakeParts:
    """What intake works with, made by the service: its ingest, inbox, acknowledger, record and disk state."""

    ingest: Ingest
    inbox: RobotInbox
    acks: Acknowledger
    recorder: Recorder
    disk: DiskState
    labels: TakeoverLedger
    counts: IntakeCounts


class StepIntake:
    """The drain thread: every queued Step taken, recorded and acknowledged once, then handed to training."""

    def __init__(self, cfg: LearnerConfig, parts: IntakeParts, schedule: FreeRunning, rlog: RateLimitedLog) -> None:
        self.cfg, self.schedule, self.rlog = cfg, schedule, rlog
        self.ingest, self.inbox, self.acks = parts.ingest, parts.inbox, parts.acks
        self.recorder, self.disk, self.labels, self.counts = parts.recorder, parts.disk, parts.labels, parts.counts
        self.marks = self.acks.marks

    def on_sample(self, sample: Any) -> None:  # Zenoh callback: into the robot's bounded queue, nothing else
        key = str(sample.key_expr)
        self.inbox.put(topics.robot_of(key) or "", key, sample.payload.to_bytes(), time.monotonic())

    def loop(self, guarded: Guarded) -> None:
        """Until the inbox is closed and empty; the last watermarks then go out."""
        while True:
            item = self.inbox.get(DRAIN_WAIT_S)
            if item is None and self.inbox.closed:
                guarded("watermarks", self.acks.publish, True)
                return
            if item is not None:
                guarded("a Step", self.take, *item)
            guarded("watermarks", self.acks.due)  # also after duplicates: the repeats go on

    def take(self, robot: str, key: str, data: bytes, arrived: float) -> None:
        if key.endswith("/lost"):
            self._take_lost(robot, key, data)
            return
        step = self._decoded(robot, key, data)
        if step is None:
            return
        verdict = self.marks.classify(robot, step.seq, self.ingest.known(step))
        if verdict in ("duplicate", "ahead"):  # dropped before anything is recorded
            self.ingest.stats.duplicates += verdict == "duplicate"
            return
        if verdict == "covered":  # a Step already held, numbered next: the watermark moves, durably
            self.acks.record_durable(robot, step.seq)
            self.ingest.stats.duplicates += 1
            self.acks.due()
            self.schedule.step_taken(robot, step.seq, None)
            return
        if self.disk.trouble and not self.disk.due():
            return  # one probe a second while the run folder cannot be written: the robot sends it again
        if verdict == "reset":
            log.warning("robot %s numbers its Steps from %d again (its spool was lost?)", robot, step.seq)
        self._take_new(robot, key, step, data, arrived)

    def _take_new(self, robot: str, key: str, step: Step, data: bytes, arrived: float) -> None:
        """A Step the learner does not hold: recorded, acknowledged, then ingested."""
        step, data = self._labelled(step, data)
        self._record(key, data)
        self.marks.advance(robot, step.seq)
        self.counts.durable_log.append((robot, step.seq, arrived, time.monotonic()))
        self.acks.due()  # before ingest: the robot hears of it without waiting for the frame work
        transition = self.ingest.add(step)
        self.counts.note_step(step, transition is not None)
        self.schedule.step_taken(robot, step.seq, transition)

    def _record(self, key: str, data: bytes) -> None:
        self.recorder.write(key, "Step", data)
        self.disk.ok()
        try:
            record_step_for_foxglove(self.recorder, key, data)
        except OSError as exc:  # the Step is recorded: only its Foxglove views are missing
            if not self.disk.failed(exc):
                raise

    def _decoded(self, robot: str, key: str, data: bytes) -> Step | None:
        """The Step, or None (dropped, logged, counted): malformed, or of the other task.

        A Step of the other task is neither recorded nor acknowledged: it stays in its actor's spool (bounded,
        oldest novice Steps dropped first), so once both run the same --task nothing recorded is wrong and
        what the spool still holds can be delivered to a learner of its task. Acknowledging it unrecorded
        would have the actor delete Steps that no learner stored."""
        try:
            step = decode(data, Step)
            if robot != step.robot:
                raise DecodeError(f"robot: {step.robot!r} published on {key}")
            mismatch = task_mismatch(self.cfg.task, step)
            if mismatch is None:
                frame_of(self.cfg.task, step)
        except (DecodeError, ValueError) as exc:
            self._bad_message(key, exc)
            return None
        if mismatch is not None:
            mismatched = self.counts.task_mismatch
            mismatched[robot] = mismatched.get(robot, 0) + 1
            if mismatched[robot] == 1:  # once per robot, then counted quietly (report: task_mismatch)
                log.warning("dropped Steps of robot %s (counted in task_mismatch): %s", robot, mismatch)
            return None
        return step

    def _labelled(self, step: Step, data: bytes) -> tuple[Step, bytes]:
        """The Step as stored: a human label no Takeover received here backs becomes a novice step (recorded as
        such, so --resume replays it the same)."""
        self.schedule.before_label_check(step, self.labels)
        if self.labels.verify(step):
            return step, data
        step = as_novice(step)
        return step, encode(step)

    def _take_lost(self, robot: str, key: str, data: bytes) -> None:
        """The actor lost the Step numbered `seq` (its spool record was damaged): the watermark moves past it,
        durably (a `Durable` record), so the Steps after it are taken. Only as the next seq, like a Step."""
        try:
            msg = decode(data, Message)
            if msg.robot != robot:
                raise DecodeError(f"robot: {msg.robot!r} published on {key}")
        except DecodeError as exc:
            self._bad_message(key, exc)
            return
        mark = self.marks.get(robot)
        if mark is not None and msg.seq != mark + 1:
            if msg.seq > mark + 1:
                self.marks.ahead[robot] = self.marks.ahead.get(robot, 0) + 1
            return
        self.acks.record_durable(robot, msg.seq)
        lost = self.counts.lost_at_actor
        lost[robot] = lost.get(robot, 0) + 1
        self.rlog.warning(("lost", robot), "robot %s lost the Step numbered %d to a damaged spool record "
                          "(%d so far, counted in lost_at_actor); delivery goes on", robot, msg.seq, lost[robot])
        self.acks.due()
        self.schedule.step_taken(robot, msg.seq, None)

    def _bad_message(self, key: str, exc: Exception) -> None:
        self.counts.bad += 1
        self.rlog.warning(("malformed", key), "dropped a malformed Step on %s (%d so far): %s", key,
                          self.counts.bad, exc)

    def report(self) -> dict[str, Any]:
        s = self.ingest.stats
        return {"steps": s.steps, "transitions": s.transitions, "duplicates": s.duplicates, "gaps": s.gaps,
                "missing_steps": s.missing_steps, "refused_jumps": s.refused_jumps, "evicted_open": s.evicted_open,
                "episodes": s.episodes, "finished": s.finished, **self.counts.report(),
                "queued": self.inbox.qsize(), "queue_dropped": dict(self.inbox.dropped),
                "watermarks": self.marks.snapshot(), "ahead": dict(self.marks.ahead),
                "seq_resets": dict(self.marks.resets), "recorded": self.recorder.count,
                "labels": self.labels.report()}
