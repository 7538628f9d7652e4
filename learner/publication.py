"""Weights versions, their publication, and the answers to queries (the learner's weights thread).

Weights versions only go up, across restarts: version = epoch · 2^24 + counter, where the epoch is
max(wall-clock seconds at start, the last epoch used + 1), written into the run folder (`epoch.json`) before
anything is published and kept in every checkpoint set. Bound: 2^24 publications per epoch (at 5 Hz, 38
days; past it the epoch goes up by one), and the version fits an int64 until the year 2^39 s. A person
reads a version as `weights_label` writes it (`common/protocol.py`: "v412 e4692").

The training thread queues weights (`WeightsPublisher.queue`); the weights thread encodes and publishes them
(BLOCK, DATA_LOW), then the Trained marks queued with them (paced), then answers the queries that the Zenoh
callbacks enqueued (`QueryDesk`): the newest weights, each robot's watermark, each robot's Trained mark.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pvp4real.common import topics
from pvp4real.common.files import write_json_checked
from pvp4real.common.protocol import WEIGHTS_COUNTER_BITS, Trained, Weights, encode
from pvp4real.learner.config import LearnerConfig
from pvp4real.learner.pace import TrainedBroadcast
from pvp4real.learner.training import Training

EPOCH = "epoch.json"
COUNTER_BITS = WEIGHTS_COUNTER_BITS
MAX_QUERIES = 64
Guarded = Callable[..., None]  # runs one unit of a loop's work; an exception is logged and counted


def weights_epoch(now_s: float, stored_epoch: int) -> int:
    """The epoch of a learner start: the wall clock in seconds, but always above the last epoch used."""
    return max(int(now_s), stored_epoch + 1)


def weights_version(epoch: int, counter: int) -> int:
    """Weights.version: epoch · 2^24 + counter (counter < 2^24), so later epochs always give higher versions."""
    if not 0 <= counter < 1 << COUNTER_BITS:
        raise ValueError(f"counter {counter} outside [0, 2^{COUNTER_BITS})")
    return (epoch << COUNTER_BITS) + counter


class WeightsVersions:
    """This start's epoch and counter; the epoch is in `epoch.json` before any version made from it is used."""

    def __init__(self, run_dir: Path, stored_epoch: int) -> None:
        self.run_dir = run_dir
        self.epoch, self.counter = weights_epoch(time.time(), stored_epoch), 0
        self._write_epoch()

    def next(self) -> int:
        if self.counter >= (1 << COUNTER_BITS) - 1:  # the counter is spent: next epoch (still above all before)
            self.epoch, self.counter = self.epoch + 1, 0
            self._write_epoch()
        self.counter += 1
        return weights_version(self.epoch, self.counter)

    def _write_epoch(self) -> None:
        write_json_checked(self.run_dir / EPOCH, {"epoch": self.epoch})


class QueryDesk:
    """Zenoh query callbacks only enqueue (bounded); the weights thread answers each with its kind's handler."""

    def __init__(self, answers: dict[str, Callable[[Any], None]]) -> None:
        self.answers = answers
        self.queries: queue.Queue[tuple[str, Any]] = queue.Queue(MAX_QUERIES)
        self.dropped = 0

    def callback(self, kind: str) -> Callable[[Any], None]:
        def on_query(query: Any) -> None:  # Zenoh callback: enqueue, nothing else
            try:
                self.queries.put_nowait((kind, query))
            except queue.Full:
                self.dropped += 1
        return on_query

    def answer_all(self) -> None:
        while True:
            try:
                kind, query = self.queries.get_nowait()
            except queue.Empty:
                return
            try:
                self.answers[kind](query)
            finally:
                query.drop()


class WeightsPublisher:
    """Versions and publishes the model's weights (the weights thread), and answers weights queries."""

    def __init__(self, cfg: LearnerConfig, session: Any, training: Training, versions: WeightsVersions,
                 on_published: Callable[[int], None]) -> None:
        self.cfg, self.training, self.versions, self.on_published = cfg, training, versions, on_published
        self.pub: Any = None  # the weights publisher, declared with the service's other Zenoh entities
        self.trained = TrainedBroadcast(session, cfg.policy)
        self.published_version = -1
        self.queued_version = -1  # the version of the newest weights queued for publication
        self._latest: bytes | None = None
        self._to_publish: tuple[dict, dict, int] | None = None
        self._marks_out: dict[str, Trained] = {}  # marks to publish after their weights
        self._lock = threading.Lock()  # weights and the marks that follow them, taken together
        self._event = threading.Event()
        self._published_at_updates = -1
        self._last_publish = time.monotonic()

    # ---- the training thread
    def changed(self) -> bool:
        return self.training.updates != self._published_at_updates

    def maybe_queue(self) -> None:
        """Free-running: changed weights go out every `publish_every_s`, or every `publish_every_updates`."""
        every = self.cfg.publish_every_updates
        due = time.monotonic() - self._last_publish >= self.cfg.publish_every_s
        if self.changed() and (due or (every and self.training.updates - self._published_at_updates >= every)):
            self.queue()

    def queue(self) -> None:
        with self.training.lock:
            spec, params = self.training.model.export_policy()
        with self._lock:
            self.queued_version = self.versions.next()
            self._to_publish = (spec, params, self.queued_version)
        self._published_at_updates = self.training.updates
        self._last_publish = time.monotonic()
        self._event.set()

    def queue_marks(self, marks: dict[str, Trained]) -> None:
        with self._lock:
            self._marks_out.update(marks)
        self._event.set()

    def take_queued_marks(self) -> dict[str, Trained]:
        """The marks queued and not yet taken by the weights thread (they will not be published)."""
        with self._lock:
            marks, self._marks_out = self._marks_out, {}
        return marks

    # ---- the weights thread
    def loop(self, stop: threading.Event, desk: QueryDesk, guarded: Guarded) -> None:
        """Until `stop` is set and nothing is left to publish: weights, then their marks, then queries."""
        while True:
            self._event.wait(0.05)
            self._event.clear()
            with self._lock:
                item, self._to_publish = self._to_publish, None
                marks, self._marks_out = self._marks_out, {}
            if item is not None:
                guarded("publishing weights", self._publish, *item)
            guarded("publishing Trained marks", self.trained.send, marks)
            guarded("answering queries", desk.answer_all)
            if stop.is_set() and self._to_publish is None:
                return

    def _publish(self, spec: dict, params: dict, version: int) -> None:
        from pvp4real.common.policy_net import spec_hash

        msg = Weights(robot="learner", t=time.monotonic(), seq=version, policy=self.cfg.policy, version=version,
                      spec=spec, spec_hash=spec_hash(spec), params=params)
        data = encode(msg)
        self.pub.put(data)
        self._latest = data
        self.published_version = version
        self.on_published(version)

    def answer(self, query: Any) -> None:
        if self._latest is not None:
            query.reply(topics.weights(self.cfg.policy), self._latest)

    def report(self) -> dict[str, Any]:
        return {"weights_version": self.published_version, "epoch": self.versions.epoch}
