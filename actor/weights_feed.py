"""The actor's weights thread: Weights in (live stream and late-joiner query), verified and swapped in.

The Zenoh subscriber only fills a one-slot mailbox (`inbox.Latest`). The thread takes from it, and asks the
learner's queryable for its newest weights whenever a learner (re)appears, and after a bad payload (at most
every REQUERY_S): garbage or a flood on the key may have overwritten good weights in the mailbox, while a
query's replies come from the learner's queryable, past any flood. `PolicyHolder.offer` decides. A delta
(`WeightsDelta`, told apart by its `k`) goes to `PolicyHolder.offer_delta`; one that is not applied (no base
here, or refused) also makes the thread ask the queryable, whose answer is the full form of the newest version.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Any

from pvp4real.actor.inbox import BadMessages, Latest
from pvp4real.actor.weights import PolicyHolder, payload_hash
from pvp4real.common import topics, transport
from pvp4real.common.protocol import DecodeError, Weights, WeightsDelta, decode, encode, message_kind, weights_label

log = logging.getLogger("pvp4real.actor")
QUERY_TIMEOUT_S = 2.0
REQUERY_S = 1.0  # after a bad Weights payload, query the learner at most this often


class WeightsFeed:
    """`loop(stop)` runs the weights thread; `box` is the subscriber's mailbox."""

    def __init__(self, session: Any, policy_name: str, policy: PolicyHolder, box: Latest,
                 learner_watch: transport.LivelinessWatch, bad: BadMessages) -> None:
        self.session, self.key, self.policy, self.box = session, topics.weights(policy_name), policy, box
        self.learner_watch, self.bad = learner_watch, bad
        self._requery = False  # a bad Weights payload arrived: ask the learner's queryable

    def loop(self, stop: threading.Event) -> None:
        learner_was_alive, last_query = False, -math.inf
        while not stop.is_set():
            try:
                alive = bool(self.learner_watch.alive())
                again = self._requery and time.monotonic() - last_query >= REQUERY_S
                if ((alive and not learner_was_alive) or again) and not self.policy.frozen:
                    self._requery, last_query = False, time.monotonic()
                    self._query()
                learner_was_alive = alive
                data = self.box.take(0.1)
                if data is not None:
                    self.take(data)
            except Exception as exc:  # never a dead weights thread: the robot would drive on old weights for good
                log.exception("weights thread: unexpected error (counted; the thread goes on)")
                self.bad.add("weights-thread", f"{type(exc).__name__}: {exc}")
                time.sleep(0.1)  # an error that repeats every pass does not spin the CPU

    def _query(self) -> None:
        try:
            replies = self.session.get(self.key, timeout=QUERY_TIMEOUT_S)
            for reply in replies:
                if reply.ok is not None:
                    self.take(reply.ok.payload.to_bytes(), live=False)
        except Exception as exc:  # a closing session while querying: nothing to do but report
            log.warning("weights query failed: %s", exc)

    def _offer(self, msg: Weights, live: bool) -> Weights | None:
        return msg if self.policy.offer(msg, live) else None

    def take(self, data: bytes, live: bool = True) -> None:
        if self.policy.frozen:  # the saved policy stays: not even decoded
            self.policy.stats.frozen_out += 1
            return
        try:
            delta = message_kind(data) == WeightsDelta.__name__
            msg = decode(data, WeightsDelta if delta else Weights)
        except DecodeError as exc:
            self.bad.add("weights", exc)
            self.policy.note_bad(str(exc))
            self._requery = live
            self.policy.stats.last_reason = ""  # logged (rate-limited) by `bad` already
            return
        duplicates = self.policy.stats.duplicates
        installed = self.policy.offer_delta(msg, live) if delta else self._offer(msg, live)
        if installed is not None:
            # the identity of the version in use is its full form's, what the learner's queryable serves
            self.policy.policy_hash = payload_hash(encode(installed, weights_form="q8") if delta else data)
            log.debug("weights %s in use", weights_label(msg.version))  # the progress line shows the version
            return
        # the version in use again (a query's reply raced the stream) needs no query; anything else may
        self._requery = self._requery or (live and self.policy.stats.duplicates == duplicates)
        if self.policy.stats.last_reason:
            log.warning("%s", self.policy.stats.last_reason)
            self.policy.stats.last_reason = ""
