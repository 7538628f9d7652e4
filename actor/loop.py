"""The actor: the 5 Hz tick and the threads around it.

Threads: the control loop (this module's `Actor.run`), the weights thread (Weights in, late-joiner query,
verify, swap) and the Step sender (publisher + spool). Zenoh callbacks only fill mailboxes. The safety
path (Takeover in, teleop liveliness, freshness deadline, arbitration, the driver's command side) is not
here: it is the guard process (`actor/guard.py`), which shares no interpreter lock with this one. Each tick
the loop sends the guard the policy's proposal and asks what drove the robot in the period that ended.

A Step describes one control period: the frame seen at its start, the policy's a_n, and what drove
the robot at its end (the person's a_h if a takeover was engaged then). It is published when the
period ends, at the next tick. Periods the robot spent stopped produce no Step: the learner sees a gap
there and never bridges it. A terminal Step (`done`) carries the last frame and the end reason.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import math
import os
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pvp4real.actor.arbiter import Period
from pvp4real.actor.driver import RobotDriver
from pvp4real.actor.guard import GuardClient, GuardConfig, GuardLostError, guard_net
from pvp4real.actor.inbox import BadMessages, Latest, history
from pvp4real.actor.observation import Frame, ObservationPipeline, normalise_frame
from pvp4real.actor.pace import Pacer
from pvp4real.actor.spool import Spool, default_spool_dir
from pvp4real.actor.steps import StepSender
from pvp4real.actor.weights import PolicyHolder, payload_hash, read_weights_file
from pvp4real.common import topics, transport
from pvp4real.common.config import ActorConfig
from pvp4real.common.protocol import DecodeError, Status, Step, Weights, decode, encode, weights_label
from pvp4real.common.recording import Recorder

log = logging.getLogger("pvp4real.actor")
STATUS_PERIOD_S = 0.5
QUERY_TIMEOUT_S = 2.0
REQUERY_S = 1.0  # after a bad Weights payload, query the learner at most this often
PROPOSAL_PERIODS = 1.5  # the guard commands zero once the newest proposal is older than this many periods ...
PROPOSAL_MIN_S = 0.25  # ... and than this (a sped-up fake robot's 20 ms period would flap on a loaded box)
SPIN_S = 0.002
REPROPOSE_S = 0.05  # paced, while the world waits: the last a_n again this often (the guard's staleness is 0.25 s)
SIM_REPEAT_S = 0.25  # ... and the last SimState (the simulated human lets go after 1 s without one)


@dataclass
class Draft:
    """A Step waiting for its period to end."""

    index: int
    frame: Frame
    a_n: np.ndarray
    weights_version: int
    tick_ms: float = 0.0


@dataclass
class EpisodeLog:
    episode: str
    published: int = 0
    contiguous: bool = True  # no Step of it skipped (stopped periods)
    gaps: int = 0  # runs of stopped periods followed by a published Step: the gaps the learner counts
    outcome: str = ""


@dataclass
class LoopStats:
    ticks: int = 0
    steps: int = 0
    jitter_ms: collections.deque = field(default_factory=history)
    tick_ms: collections.deque = field(default_factory=lambda: collections.deque(maxlen=500))
    episodes: list[EpisodeLog] = field(default_factory=list)
    intervened: collections.deque = field(default_factory=lambda: collections.deque(maxlen=200))


class Actor:
    """One robot's actor on an open session; `run(stop)` drives until `stop` is set or max_steps ticks.

    It starts the guard process, which reaches the teleops through its own session (`guard.guard_net`: the
    actor's connect endpoints, its listen endpoints and `guard_connect`)."""

    def __init__(self, cfg: ActorConfig, session: Any, driver: RobotDriver,
                 guard_connect: list[str] | None = None) -> None:
        self.cfg, self.session, self.driver = cfg, session, driver
        self.boot = uuid.uuid4().hex[:8]  # new episode ids after every restart
        self.stats = LoopStats()
        self.bad = BadMessages(log)
        self.policy = PolicyHolder(cfg.task, cfg.seed)
        if cfg.weights:  # before the guard starts: a file that cannot drive leaves nothing running
            self.policy.install_saved(read_weights_file(cfg.weights, cfg.task), cfg.frozen)
        self.pipeline = ObservationPipeline(cfg.task)
        # first: a spool that cannot be opened (in use, read-only) stops the start before any process exists
        self._spool = Spool(cfg.spool_dir or default_spool_dir(cfg.robot), cfg.spool_max_mb << 20)
        self.guard = GuardClient(self._guard_config(guard_connect), on_mode=self._on_mode)
        self.guard_report: dict[str, Any] = {}
        self.recorder = Recorder(cfg.record) if cfg.record else None
        self._seq = 0
        self._status_seq = 0
        self._pending: Draft | None = None
        self._prev_intervened = False
        self._in_gap = False  # periods were skipped (stopped) since the last Step of this episode
        self._episode = ""
        self._index = 0
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self._requery = False  # a bad Weights payload arrived: ask the learner's queryable (weights thread)
        self._open_link = transport.security_warning(cfg)  # "" unless --insecure exposed it
        self._last_a_n: np.ndarray | None = None  # the newest proposal (a paced, waiting robot repeats it)
        self._proposed_at = self._sim_repeated_at = self._status_at = -math.inf
        self._ready_at = -math.inf  # perf_counter when the paced wait before this tick ended
        self._drive = (0.0, 0.0)  # (monotonic) first tick, loop end
        self._declare()
        self.pacer = Pacer(cfg, session, lambda: bool(self.learner_watch.alive()), self.bad) if cfg.paced else None

    # ------------------------------------------------------------------ Zenoh entities (declared once)
    def _declare(self) -> None:
        cfg, s = self.cfg, self.session
        self.step_pub = transport.declare_publisher(s, topics.step(cfg.robot), transport.STEP)
        self.status_pub = transport.declare_publisher(s, topics.status(cfg.robot), transport.STATUS)
        self.weights_box = Latest()
        self.weights_sub = s.declare_subscriber(topics.weights(cfg.policy), self.weights_box)
        self.learner_watch = transport.LivelinessWatch(s, topics.learner_alive(cfg.policy))
        self.token = transport.declare_token(s, topics.robot_alive(cfg.robot, "actor"))
        record = self._record_step if self.recorder is not None else None
        self.sender = StepSender(self.step_pub, self._spool, s, cfg.policy, cfg.robot, on_stored=record,
                                 learner_alive=lambda: bool(self.learner_watch.alive()))

    def _guard_config(self, guard_connect: list[str] | None) -> GuardConfig:
        cfg = self.cfg
        period = 1.0 / (cfg.rate_hz * cfg.speedup)
        if cfg.unattended:
            log.warning("UNATTENDED: the policy drives with no teleop alive (--unattended); nobody can take over")
        return GuardConfig(robot=cfg.robot, net=guard_net(cfg, guard_connect), spec=self.driver.command_spec(),
                           deadline_s=cfg.takeover_deadline_s,
                           proposal_timeout_s=max(PROPOSAL_PERIODS * period, PROPOSAL_MIN_S),
                           unattended=cfg.unattended, realtime_priority=cfg.realtime_priority)

    def close(self) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join(2.0)
        self.guard_report = self.guard.close() or self.guard_report
        self.sender.close()
        if self.pacer is not None:
            self.pacer.close()
        for entity in (self.weights_sub, self.status_pub, self.step_pub, self.token):
            entity.undeclare()
        self.learner_watch.close()
        if self.recorder is not None:
            self.recorder.close()

    # ------------------------------------------------------------------ run
    def run(self, stop: threading.Event) -> LoopStats:
        """Ticks until `stop`; raises GuardLostError (the robot stopped) if the guard dies or stops answering."""
        _realtime(self.cfg.realtime_priority, "control loop")
        if not self.guard.wait_ready():
            code = self.guard.process.exitcode
            raise GuardLostError(f"the guard (pid {self.guard.pid}) did not start (exit code {code})")
        log.info("guard pid %d holds the takeover path and the driver's command side", self.guard.pid)
        self._start_threads()
        self._wait_for_learner(stop)
        if self.pacer is not None:
            self.pacer.query()  # the newest mark, if this actor starts late
        try:
            self._loop(stop)
        except GuardLostError:
            self._last_word()
            raise
        return self.stats

    def _loop(self, stop: threading.Event) -> None:
        period = 1.0 / (self.cfg.rate_hz * self.cfg.speedup)
        next_t = time.perf_counter()
        next_status = 0.0
        self._drive = (time.monotonic(), time.monotonic())
        while not stop.is_set() and not (self.cfg.max_steps and self.stats.ticks >= self.cfg.max_steps):
            if _sleep_until(next_t, stop) or self._pace(stop):
                break
            start = time.perf_counter()
            self.stats.jitter_ms.append((start - max(next_t, self._ready_at)) * 1000.0)
            self.tick()
            if start >= next_status:
                self.publish_status()
                next_status = start + STATUS_PERIOD_S
            # after an overrun, don't burst; paced: a tick starts at least a period after the last one began
            next_t = start + period if self.pacer is not None else max(next_t + period, time.perf_counter() - period)
        self._drive = (self._drive[0], time.monotonic())
        self._finish(stop)

    def _pace(self, stop: threading.Event) -> bool:
        """Paced: the waits before a tick (actor/pace.py); True if `stop` ended them. Raises PaceError."""
        if self.pacer is None:
            return False
        if self.pacer.wait_learner(self._seq, lambda: self.policy.version, stop, self._paused):
            return True
        # the guard decides on the last proposal and the human's answer before the world steps (read)
        self.pacer.wait_human(self.guard.sync, getattr(self.driver, "sim_seq", 0), self.stats.ticks == 0, stop,
                              self._paused)
        self.pacer.stats.lag.append((self._seq, self.pacer.mark_seq()))
        self._ready_at = time.perf_counter()
        return stop.is_set()

    def _paused(self) -> None:
        """The world waits: the robot still executes its last command (proposal and SimState repeated), and
        Status says why it does not tick."""
        now = time.monotonic()
        if self._last_a_n is not None and now - self._proposed_at >= REPROPOSE_S:
            self.guard.propose(self._last_a_n)
            self._proposed_at = now
        repeat = getattr(self.driver, "repeat_sim_state", None)
        if repeat is not None and now - self._sim_repeated_at >= SIM_REPEAT_S:
            repeat()
            self._sim_repeated_at = now
        if now - self._status_at >= STATUS_PERIOD_S:
            self.publish_status(reason=self.pacer.waiting if self.pacer is not None and self.pacer.waiting else None)

    def _last_word(self) -> None:
        """The guard is gone: the actor stops the robot itself (its driver keeps a way to), then exits."""
        log.error("guard lost (pid %d, exit code %s): stopping the robot", self.guard.pid, self.guard.process.exitcode)
        try:
            self.driver.stop()
        except Exception as exc:  # nothing else to try; the base's own timeout remains
            log.error("could not stop the robot after losing the guard: %s", exc)

    def _start_threads(self) -> None:
        for target, name in ((self._weights_loop, "weights"),):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)

    def _wait_for_learner(self, stop: threading.Event) -> None:
        if self.cfg.wait_learner_s <= 0:
            return
        deadline = time.monotonic() + self.cfg.wait_learner_s
        self.learner_watch.wait(bool, self.cfg.wait_learner_s)
        transport.wait_matching(self.step_pub, max(0.0, deadline - time.monotonic()))
        while self.policy.version < 0 and time.monotonic() < deadline and not stop.is_set():
            time.sleep(0.05)  # the weights thread queries the learner as soon as its token shows

    # ------------------------------------------------------------------ one tick
    def tick(self) -> None:
        t0 = time.perf_counter()
        raw = self.driver.read()
        self._end_period(self.guard.end_period())
        outcome = self.driver.episode_outcome()
        if outcome is not None or not self._episode:
            if outcome is not None:
                self._send_terminal(raw, outcome)
                self.driver.start_episode()
                raw = self.driver.read()
            self._new_episode()
            frame, obs = self.pipeline.start(raw)
        else:
            frame, obs = self.pipeline.push(raw)
        a_n, version = self.policy.act(obs)
        self.guard.propose(a_n)  # the guard applies it at once (or zero: NaN, nobody watching, a latched stop)
        self._last_a_n, self._proposed_at = a_n, time.monotonic()
        self.driver.on_policy_action(a_n, self._episode, self._index)
        wire_a_n = np.clip(np.nan_to_num(a_n, nan=0.0, posinf=0.0, neginf=0.0), -1.0, 1.0).astype(np.float32)
        self._pending = Draft(self._index, frame, wire_a_n, version)
        self._index += 1
        self.stats.ticks += 1
        self._pending.tick_ms = (time.perf_counter() - t0) * 1000.0
        self.stats.tick_ms.append(self._pending.tick_ms)

    def _new_episode(self) -> None:
        self._episode = f"{self.cfg.robot}-{self.boot}-{len(self.stats.episodes):05d}"
        self._index = 0
        self._prev_intervened = False
        self._in_gap = False
        self.stats.episodes.append(EpisodeLog(self._episode))

    def _end_period(self, period: Period) -> None:
        draft, self._pending = self._pending, None
        if draft is None:
            return
        if period.mode == "stopped":
            self.stats.episodes[-1].contiguous = False
            self._prev_intervened = False
            self._in_gap = True
            return
        intervened = period.mode == "human" and period.a_h is not None
        a_h = np.asarray(period.a_h, np.float32) if intervened else None
        step = self._step(draft, a_h=a_h, intervened=intervened,
                          takeover_start=intervened and not self._prev_intervened,
                          teleop=period.teleop if intervened else "",
                          takeover_seq=period.takeover_seq if intervened else -1)
        self._prev_intervened = intervened
        self.stats.intervened.append(intervened)
        self._send(step)

    def _send_terminal(self, raw: Frame, outcome: str) -> None:
        frame = normalise_frame(self.cfg.task, raw)
        draft = Draft(self._index, frame, np.zeros(2, np.float32), self.policy.version)
        self._send(self._step(draft, done=True, terminal_reason=outcome))
        self.stats.episodes[-1].outcome = outcome

    def _step(self, draft: Draft, **fields: Any) -> Step:
        self._seq += 1
        frame = draft.frame
        return Step(robot=self.cfg.robot, t=time.monotonic(), seq=self._seq, episode=self._episode,
                    index=draft.index, a_n=draft.a_n, weights_version=draft.weights_version,
                    tick_ms=float(draft.tick_ms), rgb=frame.get("rgb"), depth=frame.get("depth"),
                    box=frame.get("box"), **fields)

    def _send(self, step: Step) -> None:
        data = encode(step, self.cfg.jpeg_quality)
        self.sender.submit(data, step.intervened)
        self.stats.steps += 1
        self.stats.episodes[-1].published += 1
        self.stats.episodes[-1].gaps += int(self._in_gap)
        self._in_gap = False

    def _record_step(self, data: bytes) -> None:  # the Step sender's thread, once the Step is in the spool
        if self.recorder is not None:
            self.recorder.write(topics.step(self.cfg.robot), "Step", data)

    def _finish(self, stop: threading.Event) -> None:
        """The last period's Step goes out too (stopped: nothing); the guard stops the robot as it closes.
        Paced: that period ends, like every other, once the human's answer to its SimState is in."""
        if self.pacer is not None and not stop.is_set():
            self.pacer.wait_human(self.guard.sync, getattr(self.driver, "sim_seq", 0), False, stop, self._paused)
        self._end_period(self.guard.end_period())

    # ------------------------------------------------------------------ status
    def publish_status(self, mode: str | None = None, reason: str | None = None) -> None:
        ticks = list(self.stats.tick_ms)
        recent = list(self.stats.intervened)
        self._status_seq += 1
        self._status_at = time.monotonic()
        snap = self.guard.snapshot
        msg = Status(robot=self.cfg.robot, t=time.monotonic(), seq=self._status_seq,
                     mode=mode or snap["mode"], reason=(snap["reason"] if reason is None else reason)[:200],
                     owner=snap.get("owner", "")[:200], warning=self._warning()[:200],
                     weights_version=self.policy.version, weights_refused=self.policy.weights_refused,
                     takeover_rate=float(np.mean(recent)) if recent else 0.0,
                     tick_hz=self.cfg.rate_hz * self.cfg.speedup,
                     tick_p99_ms=float(np.percentile(ticks, 99)) if ticks else 0.0,
                     steps=self.stats.steps, episode=self._episode, spooled=len(self.sender.spool),
                     policy_source=_tail(self.policy.source, 200), policy_hash=self.policy.policy_hash,
                     frozen=self.policy.frozen)
        data = encode(msg)
        self.status_pub.put(data)
        if self.recorder is not None:
            self.recorder.write(topics.status(self.cfg.robot), "Status", data)

    def _warning(self) -> str:
        """What a person must know, most urgent first: the guard's (ignored teleop), refused weights, an open link."""
        parts = (self.guard.snapshot.get("warning", ""), self.policy.warning(), self._spool_warning(), self._open_link)
        return "; ".join(p for p in parts if p)

    def _spool_warning(self) -> str:
        spool = self.sender.spool
        full = "spool disk full: never-sent Steps dropped" if spool.disk_full else ""
        damaged = f"spool: {spool.damaged} damaged records quarantined" if spool.damaged else ""
        return "; ".join(p for p in (full, damaged) if p)

    def _on_mode(self, mode: str, reason: str) -> None:
        """The guard changed mode (the guard-reader thread): Status at once, so the teleop shows why."""
        self.publish_status(mode, reason)

    # ------------------------------------------------------------------ weights thread
    def _weights_loop(self) -> None:
        learner_was_alive, last_query = False, -math.inf
        while not self._stop.is_set():
            try:
                alive = bool(self.learner_watch.alive())
                # a learner (re)appeared: ask for its newest weights; so too after a bad Weights payload (at most
                # every REQUERY_S): garbage or a flood on the key may have overwritten good weights in the one-slot
                # mailbox, while a query's replies come from the learner's queryable, past any flood
                again = self._requery and time.monotonic() - last_query >= REQUERY_S
                if ((alive and not learner_was_alive) or again) and not self.policy.frozen:
                    self._requery, last_query = False, time.monotonic()
                    self._query_weights()
                learner_was_alive = alive
                data = self.weights_box.take(0.1)
                if data is not None:
                    self._take_weights(data)
            except Exception as exc:  # never a dead weights thread: the robot would drive on old weights for good
                log.exception("weights thread: unexpected error (counted; the thread goes on)")
                self.bad.add("weights-thread", f"{type(exc).__name__}: {exc}")
                time.sleep(0.1)  # an error that repeats every pass does not spin the CPU

    def _query_weights(self) -> None:
        try:
            replies = self.session.get(topics.weights(self.cfg.policy), timeout=QUERY_TIMEOUT_S)
            for reply in replies:
                if reply.ok is not None:
                    self._take_weights(reply.ok.payload.to_bytes(), live=False)
        except Exception as exc:  # a closing session while querying: nothing to do but report
            log.warning("weights query failed: %s", exc)

    def _take_weights(self, data: bytes, live: bool = True) -> None:
        if self.policy.frozen:  # the saved policy stays: not even decoded
            self.policy.stats.frozen_out += 1
            return
        try:
            msg = decode(data, Weights)
        except DecodeError as exc:
            self.bad.add("weights", exc)
            self.policy.note_bad(str(exc))
            self._requery = live
            self.policy.stats.last_reason = ""  # logged (rate-limited) by `bad` already
            return
        if self.policy.offer(msg, live):
            self.policy.policy_hash = payload_hash(data)
            log.debug("weights %s in use", weights_label(msg.version))  # the progress line shows the version
            return
        self._requery = self._requery or live
        if self.policy.stats.last_reason:
            log.warning("%s", self.policy.stats.last_reason)
            self.policy.stats.last_reason = ""

    # ------------------------------------------------------------------ report
    def report(self) -> dict[str, Any]:
        """Counters and timings (the stats file of tests and benchmarks)."""
        driver_log = list(getattr(self.driver, "commands", []))[-5000:]
        weights, guard = self.policy.stats, self._guard_stats()
        takeovers = guard.get("takeovers", {})
        bad = dict(self.bad.counts)
        rejected = sum(takeovers.get(k, 0) for k in ("malformed", "oversized", "foreign"))
        if rejected:
            bad["takeover"] = rejected
        return {
            "ticks": self.stats.ticks, "steps": self.stats.steps,
            "sent_live": self.sender.sent_live, "spooled": self.sender.spooled, "resent": self.sender.resent,
            "spool_delivered": self.sender.spool.delivered, "spool_dropped": self.sender.spool.dropped,
            "spool_pending": len(self.sender.spool), "spool_dropped_human": self.sender.spool.dropped_human,
            "spool_replayed": self.sender.spool.replayed, "durable_watermark": self.sender.watermark,
            "spool_damaged": self.sender.spool.damaged, "spool_damaged_bytes": self.sender.spool.damaged_bytes,
            "spool_lost_sent": self.sender.spool.lost_sent, "lost_notices": self.sender.lost_notices,
            "spool_disk_full": self.sender.spool.disk_full,
            "episodes": [vars(e) for e in self.stats.episodes],
            "bad_messages": bad, "takeovers": takeovers, "guard_pid": self.guard.pid,
            "takeovers_per_teleop": guard.get("takeovers_per_teleop", {}),
            "guard_errors": guard.get("errors", 0),
            "takeovers_received": sum(takeovers.values()) - takeovers.get("ignored", 0),
            "weights_received": self.weights_box.received,
            "weights_version": self.policy.version, "weights_accepted": weights.accepted,
            "weights_rejected": weights.rejected, "weights_latency_ms": list(weights.latencies_ms),
            "weights_refused": self.policy.weights_refused, "weights_versions": list(weights.versions),
            "weights_frozen_out": weights.frozen_out, "policy_source": self.policy.source,
            "policy_hash": self.policy.policy_hash, "frozen": self.policy.frozen,
            "nan_actions": guard.get("nan_actions", 0), "stops": guard.get("stops", 0),
            "engages": guard.get("engages", 0), "engage_latency_ms": guard.get("engage_latency_ms", []),
            "jitter_ms": list(self.stats.jitter_ms), "tick_ms": list(self.stats.tick_ms),
            "driver_commands": driver_log, "base_timeouts": getattr(self.driver, "timeouts", 0),
            "base_applied": list(getattr(self.driver, "applied", []))[-5000:],
            "paced": self.pacer is not None, **self._clock_report(),
        }

    def _clock_report(self) -> dict[str, Any]:
        """The achieved clock: simulated seconds (ticks / rate_hz) over the wall time the loop drove, and the
        paced waits (`pace`: time waited for the learner and the human, human_late, per-tick lag)."""
        drive_s = max(self._drive[1] - self._drive[0], 0.0)
        sim_s = self.stats.ticks / self.cfg.rate_hz
        return {"drive_s": round(drive_s, 3), "sim_s": round(sim_s, 3),
                "speedup_achieved": round(sim_s / drive_s, 3) if drive_s > 0 else None,
                "pace": self.pacer.report() if self.pacer is not None else {}}

    def _guard_stats(self) -> dict[str, Any]:
        """The guard's counters: asked now while it runs, else what it said as it closed."""
        if self.guard.process.is_alive() and not self.guard.lost.is_set():
            with contextlib.suppress(GuardLostError):
                self.guard_report = self.guard.report()
        return self.guard_report


def _tail(text: str, limit: int) -> str:
    """The end of `text` in at most `limit` bytes of UTF-8 (a path's last folders say the most)."""
    return text.encode()[-limit:].decode(errors="ignore")


def _realtime(priority: int, what: str) -> None:
    """Puts the calling thread under SCHED_FIFO (Linux: pid 0 is this thread), as robot control loops run;
    the loop sleeps most of each period, so it takes the CPU only for its ticks and its 2 ms spin."""
    if priority <= 0:
        return
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        log.warning("%s: no real-time priority (%s); running with normal scheduling", what, exc)


def _sleep_until(deadline: float, stop: threading.Event) -> bool:
    """Sleeps until `deadline` (perf_counter); True if `stop` was set. Wakes SPIN_S early and spins the rest,
    so a busy CPU's wake-up delay lands in the spin, not in the tick's start (the loop's jitter)."""
    delay = deadline - time.perf_counter() - SPIN_S
    if delay > 0 and stop.wait(delay):
        return True
    while time.perf_counter() < deadline:
        time.sleep(0)  # gives the GIL to the safety and Zenoh threads while spinning
    return stop.is_set()
