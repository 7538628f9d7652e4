"""Takeover arbitration and safety (docs/how-it-works.md, "When something fails"): who drives the robot right now.

It runs in the guard process (`actor/guard.py`), which owns the driver's command side; nothing else
commands the robot. Inputs: Takeover payloads (`offer`, from the Zenoh callback: decoded, one slot per
teleop), the set of live teleop tokens (`set_alive`), and the policy's proposals (`propose`, from the
actor over a pipe). `update()` (the guard's safety thread, at once on any input and every few ms) decides
and commands. Modes: `agent` (the policy's a_n), `human` (the owner's a_h) and `stopped` (zero velocity).

Rules, in order:
1. a latched stop (e-stop, the owner lost while engaged) holds until the teleop it names sends a fresh
   Takeover without e-stop (engaged: it drives again) or, once that teleop is gone, another live teleop
   engages anew;
2. one person in control: the first live teleop to engage owns the robot until it releases or is lost
   (token vanished or Takeover stale: a latched stop); other teleops are ignored and told so (`warning`);
   once the robot is free again, only an engage begun after that takes it (a person who kept the deadman
   down while ignored must press it anew: control never jumps to a stick nobody expected to drive);
3. no motion without a person: unless `unattended`, the robot moves only while a live teleop's Takeover
   stream (released messages count: the deadman channel) is fresh;
4. the policy's a_n drives, unless it is non-finite (zero for that tick, counted) or older than
   `proposal_timeout_s` (a stalled actor: zero, never its old command repeated).
A Takeover counts as fresh while `now - sent_at <= deadline_s`, with `sent_at` its arrival corrected by the
sender's clock (`takeovers.SenderClock`: its arrival against the smallest offset of that teleop's messages of
the last 30 s); one that arrives already older is not applied (`stale`), nor an engage before the sender's
clock is known (`unjudged`: fewer than 3 earlier messages). A seq that goes back is a restarted sender: its
old message and clock are forgotten.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from pvp4real.actor.takeovers import RateLimit, SenderClock, TakeoverError, TakeoverMsg, decode_takeover

log = logging.getLogger("pvp4real.guard")
ZERO = (0.0, 0.0)
KEEPALIVE_S = 0.1  # the command is re-sent this often: a base's own command timeout never fires while we live
MAX_SLOTS = 32
RATE_HZ = 200.0
RATE_BURST = 40.0
WARNING_HOLD_S = 2.0
HISTORY = 20_000
# stops that end by themselves once the inputs flow again (a starved teleop or actor): a paced world waits them out
STALE_STOPS = ("takeover stale", "no fresh Takeover", "policy proposals stale")


class Commander(Protocol):
    """The command side of a driver: what the guard drives."""

    def velocity(self, action: tuple[float, float]) -> tuple[float, float]: ...

    def send_velocity(self, linear_mps: float, angular_rps: float) -> None: ...

    def stop(self) -> None: ...


@dataclass
class Period:
    """What drove the robot at the end of a control period (it becomes that tick's Step)."""

    mode: str
    a_h: tuple[float, float] | None
    reason: str = ""
    teleop: str = ""
    takeover_seq: int = -1


@dataclass
class Slot:
    """One teleop's newest accepted Takeover and what is known of its sender."""

    teleop: str
    clock: SenderClock = field(default_factory=SenderClock)
    rate: RateLimit = field(default_factory=lambda: RateLimit(RATE_HZ, RATE_BURST))
    msg: TakeoverMsg | None = None
    arrival: float = -math.inf
    sent_at: float = -math.inf  # estimated send time on our clock (arrival minus estimated age)
    engaged_since: float = math.inf
    engaged_order: int = 0  # order number of the message that began its current engaged streak (0: released)
    order: int = 0  # which accepted message (all teleops counted) is its newest: "after a latch" is order-based


@dataclass
class Latch:
    reason: str
    teleop: str
    after: int  # only messages accepted after this order number clear it


@dataclass
class ArbiterStats:
    nan_actions: int = 0
    stops: int = 0
    engages: int = 0
    engage_latency_ms: collections.deque = field(default_factory=lambda: collections.deque(maxlen=HISTORY))
    takeovers: collections.Counter = field(default_factory=collections.Counter)  # outcome of every payload
    per_teleop: collections.defaultdict = field(default_factory=lambda: collections.defaultdict(collections.Counter))


class Arbiter:
    """The single place that decides and commands velocities; thread-safe."""

    def __init__(self, commander: Commander, deadline_s: float, proposal_timeout_s: float, robot: str = "",
                 unattended: bool = False, clock: Callable[[], float] = time.monotonic,
                 on_mode: Callable[[str, str], None] | None = None) -> None:
        self.commander, self.deadline_s, self.proposal_timeout_s = commander, deadline_s, proposal_timeout_s
        self.robot, self.unattended, self.clock, self.on_mode = robot, unattended, clock, on_mode
        self.stats = ArbiterStats()
        self.wake = threading.Event()  # set by every input: the safety thread decides at once
        self._lock = threading.Lock()
        self._slots: dict[str, Slot] = {}
        self._alive: set[str] = set()
        self._owner = ""
        self._latch: Latch | None = None
        self._a_n: tuple[float, float] | None = None
        self._a_n_at = -math.inf
        self._a_n_finite = True
        self._mode, self._reason = "stopped", "starting"
        self._applied_msg: TakeoverMsg | None = None
        self._commanded_at = -math.inf
        self._commanded: tuple[str, tuple[float, float]] | None = None
        self._ignored: tuple[str, float] = ("", -math.inf)
        self._accepted = 0
        self._free_after = 0  # the robot became ownerless at this order: only an engage begun later takes it
        self._routed_sim_seq = -1  # the highest Takeover.sim_seq accepted from a live teleop
        self.heard_sim_seq = -1  # ... once a decision (update) has taken it into account: the command reflects it

    # ------------------------------------------------------------------ inputs (any thread)
    def offer(self, data: bytes, now: float | None = None) -> str:
        """A payload from the takeover key; returns what became of it (also counted in stats.takeovers)."""
        now = self.clock() if now is None else now
        try:
            msg = decode_takeover(data)
        except TakeoverError:
            outcome = "malformed"
        else:
            with self._lock:
                outcome = self._route(msg, now)
                if msg.teleop in self._alive:  # per-source counts of the live teleops (bounded by their tokens)
                    self.stats.per_teleop[msg.teleop][outcome] += 1
        self.stats.takeovers[outcome] += 1
        if outcome == "accepted":
            self.wake.set()
        return outcome

    def _route(self, msg: TakeoverMsg, now: float) -> str:
        if msg.robot != self.robot or not msg.teleop:
            return "foreign"  # another robot's, or from a teleop without identity
        slot = self._slots.get(msg.teleop) or self._new_slot(msg.teleop)
        if slot is None:
            return "no_slot"
        age = self._admit(slot, msg, now)
        if isinstance(age, str):
            return age
        self._accepted += 1
        if msg.engaged and not (slot.msg is not None and slot.msg.engaged):
            slot.engaged_since, slot.engaged_order = now, self._accepted
        elif not msg.engaged:
            slot.engaged_since, slot.engaged_order = math.inf, 0
        slot.msg, slot.arrival, slot.sent_at, slot.order = msg, now, now - age, self._accepted
        # from a teleop without a live token: kept (its token may be on its way), never obeyed until it shows
        if msg.teleop not in self._alive:
            return "unannounced"
        self._routed_sim_seq = max(self._routed_sim_seq, msg.sim_seq)
        return "accepted"

    def _admit(self, slot: Slot, msg: TakeoverMsg, now: float) -> float | str:
        """The message's estimated age on arrival (`SenderClock`), or why it is refused."""
        if slot.msg is not None and msg.seq == slot.msg.seq:
            return "old"  # a duplicate or a replay
        critical = slot.msg is None or (msg.engaged, msg.estop) != (slot.msg.engaged, slot.msg.estop)
        if slot.msg is not None and msg.seq < slot.msg.seq:
            self._restarted(slot)  # its seq counts from 0 again: a restarted sender, a new clock
        if not slot.rate.take(now) and not critical:
            return "rate_limited"
        age = slot.clock.age(now, msg.t)
        if age > self.deadline_s:
            return "stale"  # arrived later than the window's best by more than the deadline: never applied
        if msg.engaged and not slot.clock.judged():
            return "unjudged"  # an engage before its sender's clock is known (its first messages)
        return age

    def _restarted(self, slot: Slot) -> None:
        log.warning("teleop %s restarted (its seq went back): its clock is judged anew", slot.teleop)
        slot.clock.restart()
        slot.msg, slot.sent_at = None, -math.inf  # its old messages neither drive nor count as fresh any more
        slot.engaged_since, slot.engaged_order = math.inf, 0

    def _new_slot(self, teleop: str) -> Slot | None:
        if len(self._slots) >= MAX_SLOTS:
            spare = [s for s in self._slots.values() if s.teleop != self._owner and s.teleop not in self._alive
                     and not (s.msg is not None and s.msg.estop)
                     and not (self._latch is not None and self._latch.teleop == s.teleop)]
            if not spare:
                return None
            del self._slots[min(spare, key=lambda s: s.arrival).teleop]
        slot = self._slots[teleop] = Slot(teleop)
        return slot

    def set_alive(self, teleops: set[str]) -> None:
        with self._lock:
            self._alive = set(teleops)
        self.wake.set()

    def propose(self, a_n: tuple[float, float], now: float | None = None) -> None:
        """The policy's action for this tick (the actor's control loop, through the guard's pipe)."""
        with self._lock:
            self._a_n_finite = all(math.isfinite(x) for x in a_n)
            self._a_n = (min(1.0, max(-1.0, a_n[0])), min(1.0, max(-1.0, a_n[1]))) if self._a_n_finite else ZERO
            self._a_n_at = self.clock() if now is None else now
            self.stats.nan_actions += int(not self._a_n_finite)
        self.wake.set()

    # ------------------------------------------------------------------ deciding (the safety thread)
    def update(self) -> None:
        """Decides who drives now and commands it (on a change, else every KEEPALIVE_S)."""
        changes: list[tuple[str, str]] = []
        with self._lock:
            now = self.clock()
            heard = self._routed_sim_seq  # taken before deciding: the decision below includes that Takeover
            mode, action, reason, applied = self._decide(now)
            self._command(mode, action, reason, applied, now, changes)
            self.heard_sim_seq = heard
        if self.on_mode is not None:
            for mode_, reason_ in changes:
                self.on_mode(mode_, reason_)

    def _fresh(self, slot: Slot, now: float) -> bool:
        return slot.msg is not None and now - slot.sent_at <= self.deadline_s

    def _decide(self, now: float) -> tuple[str, tuple[float, float], str, Slot | None]:
        self._check_estop()
        self._check_owner(now)
        self._check_latch(now)
        if self._latch is not None:
            return "stopped", ZERO, self._latch.reason, None
        if not self._owner:
            self._pick_owner(now)
        self._note_ignored(now)
        if self._owner:
            slot = self._slots[self._owner]
            return "human", slot.msg.a_h, f"takeover by {self._owner}", slot
        if not self.unattended:
            absent = self._absence(now)
            if absent:
                return "stopped", ZERO, absent, None
        return self._policy(now)

    def _check_estop(self) -> None:
        for slot in self._slots.values():
            if slot.msg is not None and slot.msg.estop and not (self._latch and self._latch.teleop == slot.teleop
                                                                and self._latch.reason.startswith("e-stop")):
                self._latch = Latch(f"e-stop by teleop {slot.teleop}", slot.teleop, slot.order)
                self._owner, self._free_after = "", self._accepted
                return

    def _check_owner(self, now: float) -> None:
        if not self._owner:
            return
        slot = self._slots[self._owner]
        if self._owner not in self._alive:
            self._latch = Latch(f"teleop {self._owner} gone while engaged (liveliness token vanished)", self._owner,
                                self._accepted)
        elif not self._fresh(slot, now):
            self._latch = Latch(f"takeover stale (> {self.deadline_s:.2f} s) from {self._owner}", self._owner,
                                self._accepted)
        elif not slot.msg.engaged:
            self._owner, self._free_after = "", self._accepted  # released: the policy drives again
            return
        else:
            return
        self._owner, self._free_after = "", self._accepted

    def _check_latch(self, now: float) -> None:
        latch = self._latch
        if latch is None:
            return
        slot = self._slots.get(latch.teleop)
        if slot is not None and slot.order > latch.after and self._fresh(slot, now) and not slot.msg.estop:
            self._latch = None  # the teleop it names is back and says it is not e-stopped ...
            if slot.msg.engaged and slot.teleop in self._alive:
                self._owner = slot.teleop  # ... and still holds its deadman: it drives again
        elif latch.teleop not in self._alive:
            takers = [s for s in self._engaged(now) if s.engaged_order > latch.after]
            if takers:
                self._latch = None  # that teleop is gone: a person engaging elsewhere takes control
                self._owner = min(takers, key=lambda s: s.engaged_since).teleop

    def _engaged(self, now: float) -> list[Slot]:
        return [s for s in self._slots.values() if s.teleop in self._alive and self._fresh(s, now)
                and s.msg.engaged and not s.msg.estop]

    def _pick_owner(self, now: float) -> None:
        takers = [s for s in self._engaged(now) if s.engaged_order > self._free_after]
        if takers:
            self._owner = min(takers, key=lambda s: s.engaged_since).teleop

    def _note_ignored(self, now: float) -> None:
        others = [s.teleop for s in self._engaged(now) if s.teleop != self._owner]
        if others and self._owner:
            if self._ignored[0] != others[0]:
                log.warning("teleop %s ignored: %s has control", others[0], self._owner)
            self._ignored = (others[0], now)
            self.stats.takeovers["ignored"] += 1

    def _absence(self, now: float) -> str:
        live = [s for s in self._slots.values() if s.teleop in self._alive]
        if any(self._fresh(s, now) for s in live):
            return ""
        if not self._alive:
            return "no teleop alive: the robot moves only while a person watches (--unattended: the policy alone)"
        return f"no fresh Takeover from a live teleop (deadman channel silent > {self.deadline_s:.2f} s)"

    def _policy(self, now: float) -> tuple[str, tuple[float, float], str, Slot | None]:
        if self._a_n is None:
            return "stopped", ZERO, "waiting for the policy's first action", None
        if now - self._a_n_at > self.proposal_timeout_s:
            return "stopped", ZERO, f"policy proposals stale (actor stalled > {self.proposal_timeout_s:.2f} s)", None
        if not self._a_n_finite:
            return "stopped", ZERO, "policy output NaN/inf", None
        return "agent", self._a_n, "", None

    def _command(self, mode: str, action: tuple[float, float], reason: str, applied: Slot | None, now: float,
                 changes: list[tuple[str, str]]) -> None:
        decision = (mode, action)
        if decision != self._commanded or now - self._commanded_at >= KEEPALIVE_S:
            if mode == "stopped":
                self.commander.stop()
            else:
                self.commander.send_velocity(*self.commander.velocity(action))
            self._commanded, self._commanded_at = decision, now
        if mode != self._mode:
            self.stats.stops += int(mode == "stopped")
            if mode == "human" and applied is not None:
                self.stats.engages += 1
                self.stats.engage_latency_ms.append((time.monotonic() - applied.msg.t) * 1000.0)
            changes.append((mode, reason))
        elif reason != self._reason:
            changes.append((mode, reason))
        self._mode, self._reason = mode, reason
        self._applied_msg = applied.msg if applied is not None else None

    # ------------------------------------------------------------------ reading (any thread)
    def end_period(self) -> Period:
        """What drove the robot during the period that ends now."""
        with self._lock:
            msg = self._applied_msg if self._mode == "human" else None
            if msg is None:
                return Period(self._mode, None, self._reason)
            return Period(self._mode, msg.a_h, self._reason, msg.teleop, msg.seq)

    def snapshot(self) -> dict[str, Any]:
        """Mode, reason, owner and the warning a person must see (Status fields)."""
        with self._lock:
            now = self.clock()
            ignored, at = self._ignored
            warning = f"teleop {ignored} ignored: {self._owner or 'another teleop'} has control" \
                if ignored and now - at <= WARNING_HOLD_S else ""
            return {"mode": self._mode, "reason": self._reason, "owner": self._owner, "warning": warning}

    def stale_stop(self) -> bool:
        """Stopped only because an input went stale (it ends by itself when the stream resumes)."""
        with self._lock:
            return self._mode == "stopped" and self._reason.startswith(STALE_STOPS)

    @property
    def mode(self) -> str:
        return self._mode

    @property
    def reason(self) -> str:
        return self._reason

    @property
    def owner(self) -> str:
        return self._owner
