"""The paced clock of a fake robot (`ActorConfig.paced`): the world waits for the learner and the human.

The fake world steps only in `driver.read()`, at the start of a tick, so holding the tick back pauses it.
Before each tick a paced actor waits until
(a) the learner's newest Trained mark for this robot (`topics.trained`; it moves once a transition's `--utd`
    updates are made, so the world waits for K updates per transition) has `seq >= sent - pace_lag + 1`,
    `sent` the seq of the newest Step this actor sent: with pace_lag = 1 the robot never ticks while a
    Step it sent (or a transition it completes) is untrained; the Step of the period now ending is sent
    in the coming tick, so that is the lag: the policy that acts at tick k has trained on every period
    before k - 1, and `pace_lag - 1` Steps more may be untrained;
(b) the actor uses weights of at least the mark's version (Weights and Trained travel on different keys
    and priorities; either may come first), and some weights at all (the learner's, not a local init);
(c) the guard has heard the simulated human's answer to the SimState published last tick (a Takeover
    whose `sim_seq` is that seq), and has decided on it, and the robot is not stopped only because an
    input went stale (a starved teleop or actor on a loaded machine: the world would step with zero);
    at most `pace_human_s`, then it goes on and counts `human_late`. Only once a teleop has said it
    answers SimStates (`sim_seq >= 0`: the simulated human says 0 before its first answer); a person's
    device never does, and is never waited for.
While waiting, the robot "is still executing" its last command: the caller's `idle` re-proposes the last
a_n (the guard's proposal staleness would stop it), repeats the last SimState (the simulated human lets go
after a second without one) and keeps Status going. A stop request ends a wait at once; a learner that
vanishes (liveliness) or sends no sufficient mark for `pace_timeout_s` ends the run (`PaceError`).
The loop still never ticks faster than `rate_hz * speedup`.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pvp4real.actor.config import ActorConfig
from pvp4real.actor.inbox import BadMessages, Latest
from pvp4real.common import topics
from pvp4real.common.protocol import DecodeError, Trained, decode

log = logging.getLogger("pvp4real.actor")
POLL_S = 0.005  # a waiting loop looks at marks, weights and the guard this often
QUERY_TIMEOUT_S = 2.0
LAG_HISTORY = 100_000  # (sent seq, mark seq) pairs kept, one per tick


class PaceError(RuntimeError):
    """A paced robot lost its learner (vanished, or no Trained mark in time): the run ends, the robot stops."""


@dataclass
class PaceStats:
    wait_learner_s: float = 0.0  # wall time spent waiting for Trained marks and weights
    wait_human_s: float = 0.0  # wall time spent waiting for the simulated human's answers
    human_late: int = 0  # ticks that went on without the human's answer (after pace_human_s)
    waits: int = 0  # ticks that had to wait for the learner
    # per tick: (seq of the newest Step sent, the mark's seq it went on with)
    lag: collections.deque = field(default_factory=lambda: collections.deque(maxlen=LAG_HISTORY))


class Pacer:
    """Trained marks in (a mailbox filled by a Zenoh callback), the waits of a paced tick out."""

    def __init__(self, cfg: ActorConfig, session: Any, learner_alive: Callable[[], bool], bad: BadMessages) -> None:
        self.cfg, self.session, self.learner_alive, self.bad = cfg, session, learner_alive, bad
        self.stats = PaceStats()
        self.mark: Trained | None = None
        self.waiting = ""  # what a tick waits for now, for Status ("" when not waiting)
        self.human_seen = False  # a live teleop said it answers SimStates
        self._box = Latest()
        self._sub = session.declare_subscriber(topics.trained(cfg.policy, cfg.robot), self._box)

    def close(self) -> None:
        self._sub.undeclare()

    def query(self) -> None:
        """The learner's newest mark for this robot (a paced actor that starts late asks)."""
        try:
            for reply in self.session.get(topics.trained(self.cfg.policy, self.cfg.robot), timeout=QUERY_TIMEOUT_S):
                if reply.ok is not None:
                    self._take(reply.ok.payload.to_bytes())
        except Exception as exc:  # a closing session while querying: the subscription still brings marks
            log.warning("Trained mark query failed: %s", exc)

    def _take(self, data: bytes) -> None:
        try:
            mark = decode(data, Trained)
            if mark.robot != self.cfg.robot:
                raise DecodeError(f"robot: {mark.robot!r} on the key of {self.cfg.robot}")
        except DecodeError as exc:
            self.bad.add("trained", exc)
            return
        if self.mark is None or (mark.version, mark.updates) >= (self.mark.version, self.mark.updates):
            self.mark = mark  # the learner's versions only go up: the highest is its newest word

    def _poll(self, timeout: float = POLL_S) -> None:
        data = self._box.take(timeout)
        if data is not None:
            self._take(data)

    # ------------------------------------------------------------------ the waits
    def mark_seq(self) -> int:
        return self.mark.seq if self.mark is not None else 0

    def learner_ready(self, sent: int, version: int) -> bool:
        """(a) and (b) for Steps up to `sent`. A mark above `sent` is of an earlier boot of this robot (seqs start
        at 1 again): not ready until the learner's mark for this boot's Steps comes (it carries a higher version)."""
        need = sent - self.cfg.pace_lag + 1
        if self.mark is None or self.mark.seq > sent:
            return need <= 0 and version >= 0
        return self.mark.seq >= need and version >= max(self.mark.version, 0)

    def wait_learner(self, sent: int, version: Callable[[], int], stop: threading.Event,
                     idle: Callable[[], None]) -> bool:
        """Until (a) and (b) hold for Steps up to `sent`; True if `stop` was set. Raises PaceError."""
        started = time.monotonic()
        deadline = started + self.cfg.pace_timeout_s
        self._poll(0.0)
        if not self.learner_ready(sent, version()):
            self.stats.waits += 1
            self.waiting = "paced: waiting for the learner"
        while not self.learner_ready(sent, version()):
            if stop.is_set():
                break
            if not self.learner_alive():
                raise PaceError(f"paced: the learner for policy {self.cfg.policy!r} is gone (its liveliness token "
                                f"vanished) while Step {sent} waited to be trained")
            if time.monotonic() >= deadline:
                raise PaceError(f"paced: no Trained mark for Step {sent} of {self.cfg.robot} within "
                                f"{self.cfg.pace_timeout_s:.0f} s (newest: {self.mark_seq()}); is the learner "
                                "started with --paced?")
            idle()
            self._poll()
        self.stats.wait_learner_s += time.monotonic() - started
        self.waiting = ""
        return stop.is_set()

    def wait_human(self, sync: Callable[[], tuple[int, bool]], answered: int, first: bool, stop: threading.Event,
                   idle: Callable[[], None]) -> None:
        """Until the guard has decided on the human's answer to SimState `answered` (c), at most pace_human_s.
        `sync` asks the guard, which decides first: (heard seq, stale stop). `first`: the first tick, which waits
        to learn whether a simulated human is there at all (it says sim_seq 0 before its first answer)."""
        started = time.monotonic()
        deadline = started + self.cfg.pace_human_s
        target = 0 if first else answered
        heard, stale = sync()
        while (heard < target or stale) and (self.human_seen or first) and not stop.is_set():
            if time.monotonic() >= deadline:
                self.stats.human_late += int(self.human_seen)
                if self.human_seen and self.stats.human_late in (1, 10, 100):
                    log.warning("paced: the simulated human did not answer SimState %d within %.1f s (%d so far)",
                                answered, self.cfg.pace_human_s, self.stats.human_late)
                break
            self.waiting = "paced: waiting for the simulated human"
            idle()
            time.sleep(POLL_S)
            heard, stale = sync()
        self.human_seen = self.human_seen or heard >= 0
        self.stats.wait_human_s += time.monotonic() - started
        self.waiting = ""

    def report(self) -> dict[str, Any]:
        s = self.stats
        return {"paced": True, "pace_lag": self.cfg.pace_lag, "wait_learner_s": round(s.wait_learner_s, 3),
                "wait_human_s": round(s.wait_human_s, 3), "wait_s": round(s.wait_learner_s + s.wait_human_s, 3),
                "human_late": s.human_late, "waits": s.waits, "human_seen": self.human_seen,
                "lag": [list(p) for p in s.lag], "mark": self.mark_seq()}
