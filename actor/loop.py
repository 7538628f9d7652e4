"""The actor: the 5 Hz tick and the threads around it.

Threads: the control loop (this module's `Actor.run`), the weights thread (`actor/weights_feed.py`: Weights
in, late-joiner query, verify, swap) and the Step sender (`actor/steps.py`: publisher + spool). Zenoh
callbacks only fill mailboxes. The safety path (Takeover in, teleop liveliness, freshness deadline,
arbitration, the driver's command side) is not here: it is the guard process (`actor/guard.py`), which
shares no interpreter lock with this one. Each tick the loop sends the guard the policy's proposal and asks
what drove the robot in the period that ended; `actor/periods.py` turns periods into Steps, and
`actor/status.py` tells the teleop what the robot does.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import threading
import time
from typing import Any

from pvp4real.actor import report
from pvp4real.actor.config import ActorConfig
from pvp4real.actor.driver import RobotDriver
from pvp4real.actor.guard import GuardClient, GuardConfig, GuardLostError, guard_net
from pvp4real.actor.inbox import BadMessages, Latest
from pvp4real.actor.observation import ObservationPipeline, normalise_frame
from pvp4real.actor.pace import Pacer
from pvp4real.actor.periods import Draft, EpisodeLog, LoopStats, Periods
from pvp4real.actor.spool import Spool, default_spool_dir
from pvp4real.actor.status import StatusReporter
from pvp4real.actor.steps import StepSender
from pvp4real.actor.weights import PolicyHolder, read_weights_file
from pvp4real.actor.weights_feed import WeightsFeed
from pvp4real.common import topics, transport
from pvp4real.common.recording import Recorder

__all__ = ["Actor", "Draft", "EpisodeLog", "LoopStats"]

log = logging.getLogger("pvp4real.actor")
STATUS_PERIOD_S = 0.5
PROPOSAL_PERIODS = 1.5  # the guard commands zero once the newest proposal is older than this many periods ...
PROPOSAL_MIN_S = 0.25  # ... and than this (a sped-up fake robot's 20 ms period would flap on a loaded box)
SPIN_S = 0.002
REPROPOSE_S = 0.05  # paced, while the world waits: the last a_n again this often (the guard's staleness is 0.25 s)
SIM_REPEAT_S = 0.25  # ... and the last SimState (the simulated human lets go after 1 s without one)


class Actor:
    """One robot's actor on an open session; `run(stop)` drives until `stop` is set or max_steps ticks.

    It starts the guard process, which reaches the teleops through its own session (`guard.guard_net`: the
    actor's connect endpoints, its listen endpoints and `guard_connect`)."""

    def __init__(self, cfg: ActorConfig, session: Any, driver: RobotDriver,
                 guard_connect: list[str] | None = None) -> None:
        self.cfg, self.session, self.driver = cfg, session, driver
        self.stats = LoopStats()
        self.bad = BadMessages(log)
        self.policy = PolicyHolder(cfg.task, cfg.seed)
        if cfg.weights:  # before the guard starts: a file that cannot drive leaves nothing running
            self.policy.install_saved(read_weights_file(cfg.weights, cfg.task), cfg.frozen)
        self.pipeline = ObservationPipeline(cfg.task)
        # first: a spool that cannot be opened (in use, read-only) stops the start before any process exists
        self._spool = Spool(cfg.spool_dir or default_spool_dir(cfg.robot), cfg.spool_max_mb << 20)
        self.guard = GuardClient(guard_config(cfg, driver, guard_connect), on_mode=self._on_mode)
        self.guard_report: dict[str, Any] = {}
        self.recorder = Recorder(cfg.record) if cfg.record else None
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self._last_a_n: Any = None  # the newest proposal (a paced, waiting robot repeats it)
        self._proposed_at = self._sim_repeated_at = -math.inf
        self._ready_at = -math.inf  # perf_counter when the paced wait before this tick ended
        self._drive = (0.0, 0.0)  # (monotonic) first tick, loop end
        self._declare()
        self.periods = Periods(cfg, self.sender, self.stats)
        self.status = StatusReporter(cfg, self.status_pub, self.guard, self.policy, self.sender, self.stats,
                                     lambda: self.periods.episode, self.recorder, transport.security_warning(cfg))
        self.weights = WeightsFeed(session, cfg.policy, self.policy, self.weights_box, self.learner_watch, self.bad)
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
            _stop_without_guard(self.guard, self.driver)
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
            if start >= next_status or self.status.weights_changed():
                self.status.publish()
                next_status = start + STATUS_PERIOD_S
            # after an overrun, don't burst; paced: a tick starts at least a period after the last one began
            next_t = start + period if self.pacer is not None else max(next_t + period, time.perf_counter() - period)
        self._drive = (self._drive[0], time.monotonic())
        self._finish(stop)

    def _pace(self, stop: threading.Event) -> bool:
        """Paced: the waits before a tick (actor/pace.py); True if `stop` ended them. Raises PaceError."""
        if self.pacer is None:
            return False
        if self.pacer.wait_learner(self.periods.seq, lambda: self.policy.version, stop, self._paused):
            return True
        # the guard decides on the last proposal and the human's answer before the world steps (read)
        self.pacer.wait_human(self.guard.sync, getattr(self.driver, "sim_seq", 0), self.stats.ticks == 0, stop,
                              self._paused)
        self.pacer.stats.lag.append((self.periods.seq, self.pacer.mark_seq()))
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
        if now - self.status.sent_at >= STATUS_PERIOD_S or self.status.weights_changed():
            self.status.publish(reason=self.pacer.waiting if self.pacer is not None and self.pacer.waiting else None)

    def _start_threads(self) -> None:
        thread = threading.Thread(target=self.weights.loop, args=(self._stop,), name="weights", daemon=True)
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
        self.periods.end(self.guard.end_period())
        outcome = self.driver.episode_outcome()
        if outcome is not None or not self.periods.episode:
            if outcome is not None:
                self.periods.terminal(normalise_frame(self.cfg.task, raw), outcome, self.policy.version)
                self.driver.start_episode()
                raw = self.driver.read()
            self.periods.new_episode()
            frame, obs = self.pipeline.start(raw)
        else:
            frame, obs = self.pipeline.push(raw)
        a_n, version = self.policy.act(obs)
        self.guard.propose(a_n)  # the guard applies it at once (or zero: NaN, nobody watching, a latched stop)
        self._last_a_n, self._proposed_at = a_n, time.monotonic()
        self.driver.on_policy_action(a_n, self.periods.episode, self.periods.index)
        draft = self.periods.start(frame, a_n, version)
        self.stats.ticks += 1
        draft.tick_ms = (time.perf_counter() - t0) * 1000.0
        self.stats.tick_ms.append(draft.tick_ms)

    def _record_step(self, data: bytes) -> None:  # the Step sender's thread, once the Step is in the spool
        if self.recorder is not None:
            self.recorder.write(topics.step(self.cfg.robot), "Step", data)

    def _finish(self, stop: threading.Event) -> None:
        """The last period's Step goes out too (stopped: nothing); the guard stops the robot as it closes.
        Paced: that period ends, like every other, once the human's answer to its SimState is in."""
        if self.pacer is not None and not stop.is_set():
            self.pacer.wait_human(self.guard.sync, getattr(self.driver, "sim_seq", 0), False, stop, self._paused)
        self.periods.end(self.guard.end_period())

    def _on_mode(self, mode: str, reason: str) -> None:
        """The guard changed mode (the guard-reader thread): Status at once, so the teleop shows why."""
        self.status.publish(mode, reason)

    # ------------------------------------------------------------------ report
    def report(self) -> dict[str, Any]:
        """Counters and timings (the stats file of tests and benchmarks)."""
        return {"ticks": self.stats.ticks, "steps": self.stats.steps, **report.delivery_part(self.sender),
                "episodes": [vars(e) for e in self.stats.episodes],
                **report.guard_part(self._guard_stats(), self.bad, self.guard.pid),
                **report.weights_part(self.policy, self.weights_box),
                "jitter_ms": list(self.stats.jitter_ms), "tick_ms": list(self.stats.tick_ms),
                **report.driver_part(self.driver),
                **report.clock_part(self.stats.ticks, self.cfg.rate_hz, self._drive, self.pacer)}

    def _guard_stats(self) -> dict[str, Any]:
        """The guard's counters: asked now while it runs, else what it said as it closed."""
        if self.guard.process.is_alive() and not self.guard.lost.is_set():
            with contextlib.suppress(GuardLostError):
                self.guard_report = self.guard.report()
        return self.guard_report


def guard_config(cfg: ActorConfig, driver: RobotDriver, guard_connect: list[str] | None) -> GuardConfig:
    period = 1.0 / (cfg.rate_hz * cfg.speedup)
    if cfg.unattended:
        log.warning("UNATTENDED: the policy drives with no teleop alive (--unattended); nobody can take over")
    return GuardConfig(robot=cfg.robot, net=guard_net(cfg, guard_connect), spec=driver.command_spec(),
                       deadline_s=cfg.takeover_deadline_s,
                       proposal_timeout_s=max(PROPOSAL_PERIODS * period, PROPOSAL_MIN_S),
                       unattended=cfg.unattended, realtime_priority=cfg.realtime_priority)


def _stop_without_guard(guard: GuardClient, driver: RobotDriver) -> None:
    """The guard is gone: the actor stops the robot itself (its driver keeps a way to), then exits."""
    log.error("guard lost (pid %d, exit code %s): stopping the robot", guard.pid, guard.process.exitcode)
    try:
        driver.stop()
    except Exception as exc:  # nothing else to try; the base's own timeout remains
        log.error("could not stop the robot after losing the guard: %s", exc)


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
