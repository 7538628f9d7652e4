"""Step delivery: acknowledged, in order, exactly once, across restarts of either side (docs/contracts.md).

The control loop only hands encoded Steps to `submit`; this thread owns the Step publisher (BLOCK, DATA)
and the durable spool, so a slow link or a missing learner never delays a tick. Every Step is stored in
the spool first, then sent; it leaves the spool only when the learner's durable watermark on
`topics.durable(policy, robot)` covers its delivery seq (the learner publishes it once the Step is in its
flushed MCAP record). No time window decides what is kept.

Sending is go-back-N: at most `WINDOW` Steps are in flight (sent, not acknowledged). The learner takes a
robot's Steps in seq order only, so when the watermark does not move for `RESEND_AFTER_S` while Steps
are in flight, or a learner (re)appears (the publisher matches, or the learner's liveliness token shows
while it matches), the in-flight Steps are
sent again from the oldest; the learner drops the ones it already has. On a learner's appearance the
sender also asks it for its watermark (a query on the durable key).

A Step in flight whose spool record turned out damaged (`Entry.lost`) goes out as a lost notice on
`topics.lost(robot)` (`Message(robot, t, seq)`) in its place: the learner moves its watermark past that seq
(recording that it did), so one damaged record costs that Step and nothing after it. Failures of a pass
(a full disk, a closing session) are logged once, then counted with a summary line every few seconds
(`common.ratelog`); every Step stays in the spool meanwhile.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

import msgpack

from pvp4real.actor.spool import MAX_INFLIGHT, DamagedRecordError, Entry, Spool
from pvp4real.common import topics, transport
from pvp4real.common.protocol import DecodeError, Message, decode, encode
from pvp4real.common.ratelog import RateLimitedLog

log = logging.getLogger("pvp4real.actor")
IDLE_WAIT_S = 0.05
RESEND_AFTER_S = 1.0
WINDOW = MAX_INFLIGHT  # Steps in flight at most: the learner's per-robot queue holds more (learner.delivery)
QUERY_TIMEOUT_S = 1.0
SEND_BATCH = 32  # Steps sent per pass before the sender looks at new Steps and acknowledgements again


def with_seq(data: bytes, seq: int) -> bytes:
    """The encoded Step with its delivery seq (a msgpack map rewritten; images are copied, never re-coded)."""
    obj = msgpack.unpackb(data, raw=False)
    obj["seq"] = seq
    return msgpack.packb(obj, use_bin_type=True)


class StepSender:
    """Owns the Step publisher, the durable spool and the watermark subscription; `submit` from the loop."""

    def __init__(self, publisher: Any, spool: Spool, session: Any = None, policy: str = "default",
                 robot: str = "robot0", on_stored: Callable[[bytes], None] | None = None,
                 learner_alive: Callable[[], bool] | None = None) -> None:
        self.publisher, self.spool, self.session = publisher, spool, session
        self.on_stored = on_stored  # called with each Step once it is in the spool (the actor's own record)
        self.learner_alive = learner_alive  # the learner's liveliness token (another subscriber may match too)
        self._was_alive = False
        self.robot, self.durable_key = robot, topics.durable(policy, robot)
        self.sent_live = 0  # first transmissions
        self.spooled = 0  # Steps that waited in the spool because no learner matched when they were made
        self.resent = 0  # transmissions again of Steps in flight (learner returned or silent)
        self.bad_watermarks = 0
        self.lost_notices = 0  # lost notices sent (a damaged record's seq, each transmission)
        self.log = RateLimitedLog(log)
        self.watermark = -1  # the newest watermark heard for this robot (-1: none yet)
        self._queue: queue.SimpleQueue[tuple[bytes, bool] | None] = queue.SimpleQueue()
        self._wake = threading.Event()
        self._marks: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        self._cursor = 0  # index in spool.inflight of the next Step to (re)send
        self._was_matching = False
        self._last_progress = time.monotonic()
        self._sub = session.declare_subscriber(self.durable_key, self._on_watermark) if session is not None else None
        self._lost_pub = transport.declare_publisher(session, topics.lost(robot), transport.STEP) \
            if session is not None else None
        self._thread = threading.Thread(target=self._run, name="step-sender", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ loop side
    def submit(self, data: bytes, human: bool = False) -> None:
        self._queue.put((data, human))
        self._wake.set()

    @property
    def pending(self) -> int:
        """Steps not yet acknowledged: queued plus in the spool."""
        return self._queue.qsize() + len(self.spool)

    def _on_watermark(self, sample: Any) -> None:  # Zenoh callback: store and signal, nothing more
        self._marks.put(sample.payload.to_bytes())
        self._wake.set()

    # ------------------------------------------------------------------ sender thread
    def _run(self) -> None:
        while True:
            self._wake.wait(IDLE_WAIT_S)
            self._wake.clear()
            try:
                if not self._pass():
                    return
            except Exception as exc:  # a full disk, a closing session: log, keep every Step, try again
                self.log.exception(exc, "step sender: pass failed; Steps stay in the spool")
                time.sleep(IDLE_WAIT_S)

    def _pass(self) -> bool:
        """One pass: store new Steps, take acknowledgements, (re)send; False once closed and stored."""
        running = self._store_submitted()
        self._take_watermarks()
        matching = bool(self.publisher.matching_status.matching)
        alive = self.learner_alive() if self.learner_alive is not None else matching
        if matching and ((not self._was_matching) or (alive and not self._was_alive)):
            self._on_learner_appeared()
        self._was_matching = matching
        self._was_alive = alive and matching
        if matching:
            self._resend_if_stalled()
            self._send_some()
        return running

    def _store_submitted(self) -> bool:
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return True
            if item is None:
                return False
            if not self.spool.append(*item):
                continue  # no room on a full disk: dropped and counted by the spool
            if self.on_stored is not None:  # after the spool: a Step in the actor's record is never lost
                self.on_stored(item[0])
            if not self._was_matching:
                self.spooled += 1

    def _take_watermarks(self) -> None:
        while True:
            try:
                data = self._marks.get_nowait()
            except queue.Empty:
                return
            self._take_watermark(data)

    def _take_watermark(self, data: bytes) -> None:
        try:
            msg = decode(data, Message)
            if msg.robot != self.robot:
                raise DecodeError(f"robot: a watermark for {msg.robot!r} on {self.durable_key}")
        except DecodeError as exc:
            self.bad_watermarks += 1
            self.log.warning("bad-watermark", "dropped a malformed durable watermark (%d so far): %s",
                             self.bad_watermarks, exc)
            return
        if msg.seq != self.watermark:
            self._last_progress = time.monotonic()
        self.watermark = msg.seq
        done = self.spool.acknowledge(msg.seq)
        self._cursor = max(0, self._cursor - done)

    def _on_learner_appeared(self) -> None:
        """A learner (re)appeared: ask for its watermark, then send every Step in flight again."""
        if self.session is not None:
            try:
                for reply in self.session.get(self.durable_key, timeout=QUERY_TIMEOUT_S):
                    if reply.ok is not None:
                        self._take_watermark(reply.ok.payload.to_bytes())
            except Exception as exc:  # a closing session: the periodic watermark will do
                log.warning("durable watermark query failed: %s", exc)
        self._rewind()

    def _resend_if_stalled(self) -> None:
        if self.spool.inflight and time.monotonic() - self._last_progress > RESEND_AFTER_S:
            self._rewind()

    def _rewind(self) -> None:
        self.resent += self._cursor
        self._cursor = 0
        self._last_progress = time.monotonic()

    def _send_some(self) -> None:
        for _ in range(SEND_BATCH):
            entry = self._next_entry()
            if entry is None:
                return
            self._send(entry)
            self._cursor += 1

    def _send(self, entry: Entry) -> None:
        if not entry.lost:
            try:
                self.publisher.put(with_seq(self.spool.read(entry), entry.seq))
                return
            except DamagedRecordError:  # quarantined by the spool: its seq became a lost entry
                entry = self.spool.inflight[self._cursor]
        if self._lost_pub is not None:
            self._lost_pub.put(encode(Message(robot=self.robot, t=time.monotonic(), seq=entry.seq)))
            self.lost_notices += 1

    def _next_entry(self) -> Entry | None:
        if self._cursor < len(self.spool.inflight):
            return self.spool.inflight[self._cursor]
        if len(self.spool.inflight) >= WINDOW:
            return None
        entry = self.spool.next_to_send()
        if entry is not None:
            self.sent_live += 1
            if len(self.spool.inflight) == 1:
                self._last_progress = time.monotonic()  # the stall clock starts with the first in flight
        return entry

    # ------------------------------------------------------------------ exit
    def close(self, flush_timeout_s: float = 5.0) -> None:
        """Stores what is queued (nothing is lost: the spool is durable), then waits up to `flush_timeout_s`
        for a matching learner to acknowledge it, and stops the thread."""
        deadline = time.monotonic() + flush_timeout_s
        while (self._queue.qsize() or len(self.spool)) and time.monotonic() < deadline and self._was_matching:
            self._wake.set()
            time.sleep(IDLE_WAIT_S)
        self._queue.put(None)
        self._wake.set()
        self._thread.join(flush_timeout_s)
        for entity in (self._sub, self._lost_pub):
            if entity is not None:
                entity.undeclare()
        self.log.flush()
        self.spool.close()
