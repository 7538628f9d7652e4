"""Human labels only from the human: a Step's `intervened` / `a_h` count only when the learner itself
received the Takeover behind them.

The learner subscribes to every robot's takeover key (`topics.takeover("*")`) and keeps, per robot, the engaged
Takeovers of the last `HORIZON_S` seconds (at most `MAX_PER_ROBOT` of them), keyed by (teleop, seq). An
intervened Step names its Takeover (`Step.teleop`, `Step.takeover_seq`); `TakeoverLedger.verify` accepts it only
when that Takeover

- arrived on that robot's own takeover key, engaged and without e-stop, at most `HORIZON_S` before the check;
- carries the Step's `a_h` within float32 quantisation (`A_H_ATOL`: both are float32 on the wire);
- has backed fewer than `MAX_STEPS_PER_TAKEOVER` Steps so far.

A Step that fails is stored as a novice step (`as_novice`: a_h dropped) and counted per robot. The bound this
gives: a robot with valid credentials (which cannot publish on its takeover key: deploy/ ACL) can mark as human
only Steps within `HORIZON_S` of a real engaged Takeover, with that Takeover's own a_h, at most
`MAX_STEPS_PER_TAKEOVER` per Takeover: it can repeat the person, never speak for them.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from pvp4real.common import topics
from pvp4real.common.protocol import DecodeError, Step, Takeover, decode

log = logging.getLogger("pvp4real.learner.labels")
HORIZON_S = 20.0  # a Takeover backs Steps checked at most this long after it arrived (covers a drain backlog)
MAX_PER_ROBOT = 1024  # Takeovers kept per robot (20 Hz x 20 s = 400 from one teleop, room for a second)
PACED_WAIT_S = 2.0  # paced: how long an intervened Step waits for the learner's copy of the Takeover it names
MAX_STEPS_PER_TAKEOVER = 16  # one Takeover drives <= ceil(deadline x tick rate) + 1 ticks: see below
A_H_ATOL = 2 * float(np.finfo(np.float32).eps)  # |a_h| <= 1: two float32 ulps at 1
# The actor applies one Takeover until the next arrives or its deadline (0.3 s) passes, so one Takeover backs at
# most ceil(0.3 s x tick rate) + 1 Steps: 3 for a real robot at 5 Hz, 16 for the fake robot at speedup 10
# (50 Hz) while its teleop stalls just under the deadline. The cap holds for both by construction.


@dataclass
class Seen:
    """One engaged Takeover as the learner received it."""

    a_h: np.ndarray
    at: float  # the learner's clock when it arrived
    uses: int = 0  # Steps it has backed


@dataclass
class LabelStats:
    takeovers: int = 0  # engaged Takeovers kept
    malformed: int = 0  # Takeovers dropped undecoded (or naming another robot than their key)
    verified: dict[str, int] = dataclasses.field(default_factory=dict)  # robot -> intervened Steps accepted
    forged: dict[str, int] = dataclasses.field(default_factory=dict)  # robot -> claims no Takeover backed


def as_novice(step: Step) -> Step:
    """The Step without its claim of a human action: what an unverified intervention is stored as."""
    return dataclasses.replace(step, intervened=False, takeover_start=False, a_h=None, teleop="", takeover_seq=-1)


class TakeoverLedger:
    """The Takeovers this learner received, per robot; thread-safe (Zenoh callback writes, drain thread verifies)."""

    def __init__(self, horizon_s: float = HORIZON_S, max_per_robot: int = MAX_PER_ROBOT,
                 max_uses: int = MAX_STEPS_PER_TAKEOVER, clock: Callable[[], float] = time.monotonic) -> None:
        self.horizon_s, self.max_per_robot, self.max_uses, self.clock = horizon_s, max_per_robot, max_uses, clock
        self.stats = LabelStats()
        self._lock = threading.Lock()
        self._arrived = threading.Condition(self._lock)
        self._robots: dict[str, OrderedDict[tuple[str, int], Seen]] = {}

    def subscribe(self, session: Any) -> Any:
        """Declares the subscription to every robot's takeover key; returns the subscriber (undeclare it at exit)."""
        return session.declare_subscriber(topics.takeover(topics.ANY), self.on_sample)

    def on_sample(self, sample: Any) -> None:  # Zenoh callback: a decode of <= 1 KiB and a dict insert
        self.add(str(sample.key_expr), sample.payload.to_bytes())

    def add(self, key: str, data: bytes) -> None:
        """One Takeover received on `key`; an engaged one is kept, anything malformed is counted and dropped."""
        robot = topics.robot_of(key)
        try:
            msg = decode(data, Takeover)
            if robot is None or msg.robot != robot:
                raise DecodeError(f"robot: {msg.robot!r} published on {key}")
        except DecodeError as exc:
            with self._lock:
                self.stats.malformed += 1
                count = self.stats.malformed
            if count <= 10 or count % 100 == 0:
                log.warning("dropped a malformed Takeover on %s (%d so far): %s", key, count, exc)
            return
        if msg.engaged and not msg.estop:
            self._keep(robot, msg)

    def _keep(self, robot: str, msg: Takeover) -> None:
        now = self.clock()
        with self._lock:
            seen = self._robots.setdefault(robot, OrderedDict())
            seen[(msg.teleop, msg.seq)] = Seen(np.asarray(msg.a_h, np.float32).copy(), now)
            seen.move_to_end((msg.teleop, msg.seq))
            self.stats.takeovers += 1
            while seen and (len(seen) > self.max_per_robot or now - next(iter(seen.values())).at > self.horizon_s):
                seen.popitem(last=False)
            self._arrived.notify_all()

    def wait_for(self, step: Step, timeout: float) -> bool:
        """Until the Takeover an intervened Step names has arrived here, at most `timeout` s; True if it has.

        A paced learner calls it before `verify`: the Takeover travels from the teleop apart from the Step (on
        a starved machine its copy can come after the Step that names it), and a label refused only for
        being early would make the same seed's run depend on the machine's load. Nothing is accepted that
        `verify` would not accept; a Takeover that never comes delays that Step by `timeout`."""
        if not step.intervened:
            return True
        key = (step.teleop, step.takeover_seq)
        with self._arrived:
            return self._arrived.wait_for(lambda: key in self._robots.get(step.robot, {}), timeout)

    def verify(self, step: Step) -> bool:
        """True when the Step claims no human action, or when a Takeover received here backs its claim."""
        if not step.intervened and step.a_h is None:
            return True
        ok = self._backed(step)
        with self._lock:
            counts = self.stats.verified if ok else self.stats.forged
            counts[step.robot] = counts.get(step.robot, 0) + 1
            forged = self.stats.forged.get(step.robot, 0)
        if not ok and (forged <= 10 or forged % 100 == 0):
            log.warning("robot %s: a Step claims a human action no Takeover received here backs (teleop %r, seq %d): "
                        "stored as a novice step (%d so far)", step.robot, step.teleop, step.takeover_seq, forged)
        return ok

    def _backed(self, step: Step) -> bool:
        if not step.intervened or step.a_h is None:
            return False  # half a claim (a_h without intervened, or the reverse) is no claim a teleop made
        with self._lock:
            seen = self._robots.get(step.robot, {}).get((step.teleop, step.takeover_seq))
            if seen is None or self.clock() - seen.at > self.horizon_s or seen.uses >= self.max_uses:
                return False
            a_h = np.asarray(step.a_h, np.float32)
            if a_h.shape != seen.a_h.shape or not np.allclose(a_h, seen.a_h, rtol=0.0, atol=A_H_ATOL):
                return False
            seen.uses += 1
            return True

    def report(self) -> dict[str, Any]:
        with self._lock:
            return {"takeovers": self.stats.takeovers, "malformed_takeovers": self.stats.malformed,
                    "verified": dict(self.stats.verified), "forged": dict(self.stats.forged)}
