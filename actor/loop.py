"""The actor: the 5 Hz tick of design §4 and the threads around it.

Threads: the control loop (this module's `Actor.run`), the safety thread (Takeover in, liveliness,
freshness deadline → `Arbiter`), the weights thread (Weights in, late-joiner query, verify, swap) and
the Step sender (publisher + spool). Zenoh callbacks only fill mailboxes.

A Step describes one control period: the frame seen at its start, the policy's a_n, and what drove
the robot at its end (the person's a_h if a takeover was engaged then). It is published when the
period ends, at the next tick. Periods the robot spent stopped produce no Step: the learner sees a gap
there and never bridges it. A terminal Step (`done`) carries the last frame and the end reason.
"""

from __future__ import annotations

import collections
import logging
import os
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pvp4real.actor.arbiter import Arbiter, Period
from pvp4real.actor.driver import RobotDriver
from pvp4real.actor.inbox import BadMessages, Latest, history
from pvp4real.actor.observation import Frame, ObservationPipeline, normalise_frame
from pvp4real.actor.spool import Spool, default_spool_dir
from pvp4real.actor.steps import StepSender
from pvp4real.actor.weights import PolicyHolder
from pvp4real.common import topics, transport
from pvp4real.common.config import ActorConfig
from pvp4real.common.protocol import DecodeError, Status, Step, Takeover, Weights, decode, encode
from pvp4real.common.recording import Recorder

log = logging.getLogger("pvp4real.actor")
STATUS_PERIOD_S = 0.5
SAFETY_POLL_S = 0.005
QUERY_TIMEOUT_S = 2.0
SPIN_S = 0.002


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
    """One robot's actor on an open session; `run(stop)` drives until `stop` is set or max_steps ticks."""

    def __init__(self, cfg: ActorConfig, session: Any, driver: RobotDriver) -> None:
        self.cfg, self.session, self.driver = cfg, session, driver
        self.boot = uuid.uuid4().hex[:8]  # new episode ids after every restart
        self.stats = LoopStats()
        self.bad = BadMessages(log)
        self.policy = PolicyHolder(cfg.task, cfg.seed)
        self.pipeline = ObservationPipeline(cfg.task)
        self.arbiter = Arbiter(driver, cfg.takeover_deadline_s, on_mode=self._on_mode)
        self.recorder = Recorder(cfg.record) if cfg.record else None
        self._seq = 0
        self._status_seq = 0
        self._pending: Draft | None = None
        self._recent_takeovers: collections.deque[Takeover] = collections.deque(maxlen=8)  # issue 12 (h4)
        self._prev_intervened = False
        self._episode = ""
        self._index = 0
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self._declare()

    # ------------------------------------------------------------------ Zenoh entities (declared once)
    def _declare(self) -> None:
        cfg, s = self.cfg, self.session
        self.step_pub = transport.declare_publisher(s, topics.step(cfg.robot), transport.STEP)
        self.status_pub = transport.declare_publisher(s, topics.status(cfg.robot), transport.STATUS)
        self.takeover_box, self.weights_box = Latest(), Latest()
        self.takeover_sub = s.declare_subscriber(topics.takeover(cfg.robot), self.takeover_box)
        self.weights_sub = s.declare_subscriber(topics.weights(cfg.policy), self.weights_box)
        self.teleop_watch = transport.LivelinessWatch(s, topics.robot_alive(cfg.robot, "teleop"))
        self.learner_watch = transport.LivelinessWatch(s, topics.learner_alive(cfg.policy))
        self.token = transport.declare_token(s, topics.robot_alive(cfg.robot, "actor"))
        spool = Spool(cfg.spool_dir or default_spool_dir(cfg.robot), cfg.spool_max_mb << 20)
        record = self._record_step if self.recorder is not None else None
        self.sender = StepSender(self.step_pub, spool, s, cfg.policy, cfg.robot, on_stored=record,
                                 learner_alive=lambda: bool(self.learner_watch.alive()))

    def close(self) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join(2.0)
        self.sender.close()
        for entity in (self.takeover_sub, self.weights_sub, self.status_pub, self.step_pub, self.token):
            entity.undeclare()
        self.teleop_watch.close()
        self.learner_watch.close()
        if self.recorder is not None:
            self.recorder.close()

    # ------------------------------------------------------------------ run
    def run(self, stop: threading.Event) -> LoopStats:
        _realtime(self.cfg.realtime_priority, "control loop")
        self._start_threads()
        self._wait_for_learner(stop)
        period = 1.0 / (self.cfg.rate_hz * self.cfg.speedup)
        next_t = time.perf_counter()
        next_status = 0.0
        while not stop.is_set() and not (self.cfg.max_steps and self.stats.ticks >= self.cfg.max_steps):
            if _sleep_until(next_t, stop):
                break
            start = time.perf_counter()
            self.stats.jitter_ms.append((start - next_t) * 1000.0)
            self.tick()
            if start >= next_status:
                self.publish_status()
                next_status = start + STATUS_PERIOD_S
            next_t = max(next_t + period, time.perf_counter() - period)  # after an overrun, don't burst
        self._finish()
        return self.stats

    def _start_threads(self) -> None:
        for target, name in ((self._safety_loop, "safety"), (self._weights_loop, "weights")):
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
        self._end_period(self.arbiter.end_period())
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
        self.arbiter.tick(a_n)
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
        self.stats.episodes.append(EpisodeLog(self._episode))

    def _end_period(self, period: Period) -> None:
        draft, self._pending = self._pending, None
        if draft is None:
            return
        if period.mode == "stopped":
            self.stats.episodes[-1].contiguous = False
            self._prev_intervened = False
            return
        intervened = period.mode == "human" and period.a_h is not None
        step = self._step(draft, a_h=period.a_h if intervened else None, intervened=intervened,
                          takeover_start=intervened and not self._prev_intervened,
                          **(self._takeover_named(period.a_h) if intervened else {}))
        self._prev_intervened = intervened
        self.stats.intervened.append(intervened)
        self._send(step)

    def _takeover_named(self, a_h: np.ndarray) -> dict[str, Any]:
        """Issue 12 (h4, minimal until h1's actor fills them): the newest Takeover that gave this a_h."""
        for msg in reversed(tuple(self._recent_takeovers)):  # a copy: the safety thread appends meanwhile
            if msg.engaged and np.array_equal(np.asarray(msg.a_h, np.float32), a_h):
                return {"teleop": msg.teleop, "takeover_seq": msg.seq}
        return {}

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

    def _record_step(self, data: bytes) -> None:  # the Step sender's thread, once the Step is in the spool
        if self.recorder is not None:
            self.recorder.write(topics.step(self.cfg.robot), "Step", data)

    def _finish(self) -> None:
        """The last period's Step goes out too (stopped: nothing), then the robot stops."""
        self._end_period(self.arbiter.end_period())
        self.driver.stop()

    # ------------------------------------------------------------------ status
    def publish_status(self, mode: str | None = None, reason: str | None = None) -> None:
        ticks = list(self.stats.tick_ms)
        recent = list(self.stats.intervened)
        self._status_seq += 1
        msg = Status(robot=self.cfg.robot, t=time.monotonic(), seq=self._status_seq,
                     mode=mode or self.arbiter.mode, reason=(self.arbiter.reason if reason is None else reason)[:200],
                     weights_version=self.policy.version,
                     takeover_rate=float(np.mean(recent)) if recent else 0.0,
                     tick_hz=self.cfg.rate_hz * self.cfg.speedup,
                     tick_p99_ms=float(np.percentile(ticks, 99)) if ticks else 0.0,
                     steps=self.stats.steps, episode=self._episode, spooled=len(self.sender.spool))
        data = encode(msg)
        self.status_pub.put(data)
        if self.recorder is not None:
            self.recorder.write(topics.status(self.cfg.robot), "Status", data)

    def _on_mode(self, mode: str, reason: str) -> None:
        if mode == "stopped":
            log.warning("robot stopped: %s", reason)
        self.publish_status(mode, reason)  # at once: the teleop shows why

    # ------------------------------------------------------------------ safety thread
    def _safety_loop(self) -> None:
        _realtime(self.cfg.realtime_priority, "safety thread")
        teleop_was_alive = False
        while not self._stop.is_set():
            data = self.takeover_box.take(SAFETY_POLL_S)
            if data is not None:
                self._take_takeover(data)
            alive = bool(self.teleop_watch.alive())
            if teleop_was_alive and not alive:
                self.arbiter.on_teleop_gone()
            teleop_was_alive = alive
            self.arbiter.check()

    def _take_takeover(self, data: bytes) -> None:
        try:
            msg = decode(data, Takeover)
        except DecodeError as exc:
            self.bad.add("takeover", exc)
            return
        self._recent_takeovers.append(msg)  # issue 12 (h4): before the arbiter uses it, so a Step can name it
        self.arbiter.on_takeover(msg)
        if self.recorder is not None:
            self.recorder.write(topics.takeover(self.cfg.robot), "Takeover", data)

    # ------------------------------------------------------------------ weights thread
    def _weights_loop(self) -> None:
        learner_was_alive = False
        while not self._stop.is_set():
            try:
                alive = bool(self.learner_watch.alive())
                if alive and not learner_was_alive:
                    self._query_weights()  # a learner (re)appeared: ask for its newest weights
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
        try:
            msg = decode(data, Weights)
        except DecodeError as exc:
            self.bad.add("weights", exc)
            self.policy.note_bad(str(exc))
            self.policy.stats.last_reason = ""  # logged (rate-limited) by `bad` already
            return
        if self.policy.offer(msg, live):
            log.info("weights v%d in use", msg.version)
        elif self.policy.stats.last_reason:
            log.warning("%s", self.policy.stats.last_reason)
            self.policy.stats.last_reason = ""

    # ------------------------------------------------------------------ report
    def report(self) -> dict[str, Any]:
        """Counters and timings (the stats file of tests and benchmarks)."""
        driver_log = list(getattr(self.driver, "commands", []))[-5000:]
        arbiter, weights = self.arbiter.stats, self.policy.stats
        return {
            "ticks": self.stats.ticks, "steps": self.stats.steps,
            "sent_live": self.sender.sent_live, "spooled": self.sender.spooled, "resent": self.sender.resent,
            "spool_delivered": self.sender.spool.delivered, "spool_dropped": self.sender.spool.dropped,
            "spool_pending": len(self.sender.spool), "spool_dropped_human": self.sender.spool.dropped_human,
            "spool_replayed": self.sender.spool.replayed, "durable_watermark": self.sender.watermark,
            "episodes": [vars(e) for e in self.stats.episodes],
            "bad_messages": dict(self.bad.counts),
            "takeovers_received": self.takeover_box.received, "weights_received": self.weights_box.received,
            "weights_version": self.policy.version, "weights_accepted": weights.accepted,
            "weights_rejected": weights.rejected, "weights_latency_ms": list(weights.latencies_ms),
            "weights_refused": self.policy.weights_refused, "weights_versions": list(weights.versions),
            "nan_actions": arbiter.nan_actions, "stops": arbiter.stops,
            "engages": arbiter.engages, "engage_latency_ms": list(arbiter.engage_latency_ms),
            "jitter_ms": list(self.stats.jitter_ms), "tick_ms": list(self.stats.tick_ms),
            "driver_commands": driver_log,
        }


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
