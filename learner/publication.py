"""Weights versions, their publication, and the answers to queries (the learner's weights thread).

Weights versions only go up, across restarts: version = epoch · 2^24 + counter, where the epoch is
max(wall-clock seconds at start, the last epoch used + 1), written into the run folder (`epoch.json`) before
anything is published and kept in every checkpoint set. Bound: 2^24 publications per epoch (at 5 Hz, 38
days; past it the epoch goes up by one), and the version fits an int64 until the year 2^39 s. A person
reads a version as `weights_label` writes it (`common/protocol.py`: "v412 e4692").

The training thread queues weights (`WeightsPublisher.queue`: only the newest is kept); the weights thread
encodes them in the configured wire form (`weights_form`: int8 rows by default; in q8, each version after a
keyframe as its code differences against the last one published, `common.weights_delta`) and publishes them (BLOCK,
DATA_LOW), then the Trained marks queued with them (paced), then answers the queries that the Zenoh callbacks
enqueued (`QueryDesk`): the newest weights, each robot's watermark, each robot's Trained mark.

One Weights message in flight at a time (`DeliveryGate`): the next is published only once every robot that was
using this learner's weights says in its Status that the last one is in use (or refused it, or went away), or
after `weights_ack_timeout_s`; meanwhile newer weights replace the queued ones. On a slow link a robot then
gets the newest weights, never a backlog of older ones queued in the link ahead of them. So every robot waited on
holds the base of the next delta when it goes out; one that does not (it joined late, refused the last, or the
wait timed out) ignores the delta and asks the queryable, which always answers the full q8 form of the newest
version's codes: a valid base for the delta after it.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pvp4real.common import topics
from pvp4real.common.files import write_json_checked
from pvp4real.common.protocol import WEIGHTS_COUNTER_BITS, DecodeError, Status, Trained, Weights, decode, encode
from pvp4real.common.weights_delta import DeltaEncoder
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


class DeliveryGate:
    """Whether the last published Weights is still in flight to a robot that uses this learner's weights.

    A robot is waited on when it is alive (its actor's liveliness token) and its newest Status, before the
    publication, named a version this learner published (so not a frozen robot, nor one of another learner,
    nor one that refuses these weights: those say another version). It is answered once a Status of it names
    the published version or a newer one, or counts more refused Weights than before (it got them and said
    no), or its token goes. `clear(now)` also holds once `timeout_s` has passed since the publication.

    `max_mbit` (0: none): the bitrate the weights keep under, all robots' copies together: a publication of n
    bytes to k robots is followed by the next no sooner than 8·n·k / max_mbit µs after it, so that on a slow
    link the rest of the time is left to Takeovers and Steps (whatever queues in the link is ahead of them)."""

    def __init__(self, timeout_s: float, max_mbit: float = 0.0, alive: Callable[[], set[str]] = set) -> None:
        self.timeout_s, self.max_mbit, self.alive = timeout_s, max_mbit, alive
        self.took_s = 0.0  # publication → the last answer of the robots waited on
        self.hold_until = -math.inf  # the bitrate bound's earliest time for the next publication
        self.status: dict[str, Status] = {}  # each robot's newest Status
        self.first, self.version, self.published_at = -1, -1, -math.inf  # versions published: [first, version]
        self.waiting: dict[str, int] = {}  # robot -> its weights_refused count when the last version went out
        self.bad_status = 0  # undecodable Status payloads
        self.timeouts = 0  # publications that went out with a robot still waited on
        self.waited = 0  # publications that had robots to wait on
        self._lock = threading.Lock()

    def on_status(self, msg: Status, now: float | None = None) -> bool:
        """Notes a robot's Status; True if that answered the publication in flight."""
        with self._lock:
            self.status[msg.robot] = msg
            before = self.waiting.get(msg.robot)
            if before is None or not (msg.weights_version >= self.version or msg.weights_refused > before):
                return False
            del self.waiting[msg.robot]
            if not self.waiting:
                self.took_s = (time.monotonic() if now is None else now) - self.published_at
            return True

    def published(self, version: int, now: float, nbytes: int = 0) -> None:
        with self._lock:
            alive = self.alive()
            if self.max_mbit > 0:
                self.hold_until = now + 8 * nbytes * max(1, len(alive)) / (self.max_mbit * 1e6)
            self.waiting = {robot: st.weights_refused for robot, st in self.status.items()
                            if robot in alive and self.first <= st.weights_version <= self.version
                            and self.first >= 0 and not st.frozen}
            self.waited += bool(self.waiting)
            self.first = version if self.first < 0 else self.first
            self.version, self.published_at, self.took_s = version, now, 0.0

    def clear(self, now: float) -> bool:
        """No robot is still waited on (or the wait timed out): the next Weights may go."""
        with self._lock:
            alive = self.alive()
            self.waiting = {robot: n for robot, n in self.waiting.items() if robot in alive}
            if self.waiting and now - self.published_at >= self.timeout_s:
                self.timeouts += 1
                self.waiting = {}
            return not self.waiting and now >= self.hold_until

    def report(self) -> dict[str, Any]:
        with self._lock:
            return {"weights_waited_on": sorted(self.waiting), "weights_waited": self.waited,
                    "weights_ack_timeouts": self.timeouts,
                    "weights_delivery_s": round(self.took_s, 4), "status_bad": self.bad_status}


class StatusWatch:
    """The robots' Status and their actors' liveliness, for the gate (Zenoh callbacks: decode, note, wake)."""

    def __init__(self, session: Any, gate: DeliveryGate, wake: threading.Event) -> None:
        from pvp4real.common import transport

        self.gate, self.wake = gate, wake
        self.actors = transport.LivelinessWatch(session, topics.robot_alive(topics.ANY, "actor"))
        gate.alive = self.alive
        self.sub = session.declare_subscriber(topics.status(topics.ANY), self.on_sample)

    def alive(self) -> set[str]:
        return {robot for robot in map(topics.robot_of, self.actors.alive()) if robot is not None}

    def on_sample(self, sample: Any) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), Status)
        except DecodeError:
            self.gate.bad_status += 1  # the actor's own copy of its Status is what counts; nothing to say here
            return
        if topics.robot_of(str(sample.key_expr)) == msg.robot and self.gate.on_status(msg):
            self.wake.set()

    def close(self) -> None:
        self.sub.undeclare()
        self.actors.close()


class WeightsPublisher:
    """Versions and publishes the model's weights (the weights thread), and answers weights queries."""

    def __init__(self, cfg: LearnerConfig, session: Any, training: Training, versions: WeightsVersions,
                 on_published: Callable[[int], None]) -> None:
        self.cfg, self.training, self.versions, self.on_published = cfg, training, versions, on_published
        self.pub: Any = None  # the weights publisher, declared with the service's other Zenoh entities
        self.trained = TrainedBroadcast(session, cfg.policy)
        self.published_version = -1
        self.published_bytes = 0  # the size of the last Weights message on the wire
        self.queued_version = -1  # the version of the newest weights queued for publication
        self._latest: bytes | None = None
        self._to_publish: tuple[dict, dict, int] | None = None
        self._marks_out: dict[str, Trained] = {}  # marks to publish after their weights
        self._lock = threading.Lock()  # weights and the marks that follow them, taken together
        self._event = threading.Event()
        self._published_at_updates = -1
        self._last_publish = time.monotonic()
        self.gate = DeliveryGate(cfg.weights_ack_timeout_s, cfg.weights_max_mbit)
        deltas = cfg.weights_form == "q8" and cfg.weights_keyframe_every > 1
        self.deltas = DeltaEncoder(cfg.weights_keyframe_every) if deltas else None
        self.held = 0  # times the newest weights waited for the last ones to arrive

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
    def watch(self, session: Any) -> StatusWatch:
        """Subscribes to the robots' Status and liveliness for the gate (the service declares it, and closes it)."""
        return StatusWatch(session, self.gate, self._event)

    def loop(self, stop: threading.Event, desk: QueryDesk, guarded: Guarded) -> None:
        """Until `stop` is set and nothing is left to publish: weights, then their marks, then queries."""
        while True:
            self._event.wait(0.05)
            self._event.clear()
            item, marks = self._take(stop.is_set())
            if item is not None:
                guarded("publishing weights", self._publish, *item)
            guarded("publishing Trained marks", self.trained.send, marks)
            guarded("answering queries", desk.answer_all)
            if stop.is_set() and self._to_publish is None:
                return

    def _take(self, stopping: bool) -> tuple[tuple[dict, dict, int] | None, dict[str, Trained]]:
        """The queued weights and marks, if the gate lets the weights go (stopping: the last ones go at once);
        held weights keep their marks (each names a version not yet published)."""
        with self._lock:
            if self._to_publish is not None and not (stopping or self.gate.clear(time.monotonic())):
                self.held += 1
                return None, {}
            item, self._to_publish = self._to_publish, None
            marks, self._marks_out = self._marks_out, {}
        return item, marks

    def _publish(self, spec: dict, params: dict, version: int) -> None:
        from pvp4real.common.policy_net import spec_hash

        msg = Weights(robot="learner", t=time.monotonic(), seq=version, policy=self.cfg.policy, version=version,
                      spec=spec, spec_hash=spec_hash(spec), params=params)
        if self.deltas is not None:
            data, full = self.deltas.encode(msg)
        else:
            data = full = encode(msg, weights_form=self.cfg.weights_form)
        self.gate.published(version, time.monotonic(), len(data))
        self.pub.put(data)
        self._latest = full  # late joiners, and robots without a delta's base, get the full form
        self.published_version, self.published_bytes = version, len(data)
        self.on_published(version)

    def answer(self, query: Any) -> None:
        if self._latest is not None:
            query.reply(topics.weights(self.cfg.policy), self._latest)

    def report(self) -> dict[str, Any]:
        return {"weights_version": self.published_version, "epoch": self.versions.epoch,
                "weights_bytes": self.published_bytes, "weights_held": self.held, **self.gate.report(),
                **(self.deltas.report() if self.deltas is not None else {})}
