"""`pvp4real learner`: the training service (docs/how-it-works.md, docs/contracts.md).

Threads:
- the Zenoh Step callback only puts the payload into its robot's bounded queue (`delivery.RobotInbox`);
- the drain thread takes the queues round robin: decodes, drops what it already has (by robot seq and by
  (episode, index)) *before* recording, records the rest to MCAP (flushed), publishes each robot's durable
  watermark on `topics.durable(policy, robot)` (after an fsync), then rebuilds transitions (`Ingest`) and
  hands them to training through a queue. It never waits for the model: training never paces ingest;
- the training thread moves ready transitions into the buffers, runs updates whenever fewer than
  `utd_max` × transitions have been made, publishes weights at most every `publish_every_s` seconds when
  they changed, and writes a checkpoint set every `checkpoint_every_steps` transitions. Paced (`--paced`, issue
  13: lockstep with paced fake robots) it feeds one transition, then the updates it is owed, then the next,
  and once nothing is ready nor owed publishes weights at once and a Trained mark per robot
  (`learner/pace.py`: the highest Step seq all of whose transitions are trained, and that weights version);
- the weights thread encodes and publishes (BLOCK, DATA_LOW) and answers queries: the newest weights on
  the weights key, each robot's watermark on the durable key (a returning actor asks); paced, the Trained
  marks after the weights they name (each robot's newest again every second, and to a query).

Weights versions only go up, across restarts: version = epoch · 2^24 + counter, where the epoch is
max(wall-clock seconds at start, the last epoch used + 1), written into the run folder (`epoch.json`) before
anything is published and kept in every checkpoint set. Bound: 2^24 publications per epoch (at 5 Hz, 38
days; past it the epoch goes up by one), and the version fits an int64 until the year 2^39 s.

`report()` (what `stats.json` holds) also has, per robot heard from, `robots`: {id: {steps, transitions,
takeover_rate, takeover_rate_last_500, weights_version, weights_lag_steps, weights_lag_versions}}
(`learner/robot_stats.py` defines the weights lag in Steps), and `buffers`: {human, novice, frames,
bytes_per_step} (rows of D_h and D_n, frames stored, replay bytes per stored step).

`--resume` loads the run folder's current checkpoint set and replays its MCAP records into fresh buffers
(and the watermarks). The run folder is created only once the model exists (a learner that fails at start
leaves none).
"""

from __future__ import annotations

import collections
import contextlib
import logging
import os
import queue
import re
import shutil
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from pvp4real.common import topics, transport
from pvp4real.common.config import parse_or_exit, resolve_device, to_toml
from pvp4real.common.diskstate import DiskState
from pvp4real.common.files import quarantine, read_json_checked, write_json_checked
from pvp4real.common.protocol import WEIGHTS_COUNTER_BITS, DecodeError, Message, Step, Trained, Weights, decode, encode
from pvp4real.common.ratelog import RateLimitedLog
from pvp4real.common.recording import Damage, Recorder, read_records, record_step_for_foxglove
from pvp4real.learner import checkpoint
from pvp4real.learner.config import LearnerConfig
from pvp4real.learner.delivery import RobotInbox, Watermarks
from pvp4real.learner.ingest import Ingest, Transition, frame_of, task_mismatch
from pvp4real.learner.labels import PACED_WAIT_S, TakeoverLedger, as_novice
from pvp4real.learner.pace import TrainedMarks  # the paced clock
from pvp4real.learner.robot_stats import RobotStats  # per-robot figures of report()

log = logging.getLogger("pvp4real.learner")
STATS = "stats.json"
EPOCH = "epoch.json"
STATS_EVERY_S = 1.0
MAX_CHUNK = 4  # updates per train() call, between which ready transitions join the buffers
COUNTER_BITS = WEIGHTS_COUNTER_BITS
DRAIN_WAIT_S = 0.05
MARK_EVERY_S = 0.02  # under a steady stream, watermarks go out at least this often (batched fsync)
MARK_REPEAT_S = 1.0  # every watermark again this often (a lost one, an actor that just came back)
TRAINED_REPEAT_S = 1.0  # paced: each robot's newest Trained mark again this often (a lost sample, a late actor)
MAX_QUERIES = 64
DURABLE_LOG = 2000
DURABLE = transport.StreamQoS(zenoh.Priority.DATA, zenoh.CongestionControl.DROP)


def default_run_dir(task: str) -> Path:
    return Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}-{task}"


def record_files(run_dir: Path) -> list[Path]:
    """The run's MCAP records in the order they were written (record-0, record-1 after a resume, ...)."""
    found = [(int(m.group(1)), p) for p in run_dir.glob("record-*.mcap") if (m := re.match(r"record-(\d+)", p.stem))]
    return [p for _, p in sorted(found)]


def training_settings(cfg: LearnerConfig) -> Any:
    """N and the CNN layout for this device (`learner.settings`: auto picks the CPU's for nav on a CPU)."""
    from pvp4real.learner.settings import choose

    return choose(cfg.task, resolve_device(cfg.device), cfg.batch_size, cfg.cnn)


def make_model(cfg: LearnerConfig) -> Any:
    from pvp4real.common.obs import action_space, observation_space
    from pvp4real.learner import PVP4Real

    settings = training_settings(cfg)
    return PVP4Real.from_spaces(
        observation_space(cfg.task), action_space(), variant=cfg.variant, learning_rate=cfg.learning_rate,
        buffer_size=cfg.buffer_size, batch_size=settings.batch_size, tau=cfg.tau, gamma=cfg.gamma,
        proxy_value=cfg.proxy_value, bc_weight=cfg.bc_weight, seed=cfg.seed, device=cfg.device,
        augment=cfg.augment, policy_kwargs={"share_features_extractor": settings.share_features})


class LearnerService:
    """The learner on an open session; `run(stop)` serves until `stop` is set, then finishes its updates."""

    def __init__(self, cfg: LearnerConfig, session: Any, run_dir: Path) -> None:
        self.cfg, self.session, self.run_dir = cfg, session, run_dir
        self.ingest = Ingest(cfg.task)
        self.marks = Watermarks()
        self.inbox = RobotInbox()
        self.ready: collections.deque[Transition] = collections.deque()  # drain → training
        self.model_lock = threading.Lock()
        self.work = threading.Condition()
        self.queries: queue.Queue[tuple[str, Any]] = queue.Queue(MAX_QUERIES)
        self.bad = 0
        self.task_mismatch: dict[str, int] = {}  # robot -> Steps dropped for carrying the other task's content
        self.errors = 0  # unexpected exceptions caught in a loop (logged with their traceback)
        self.rlog = RateLimitedLog(log)
        self.disk = DiskState(log, run_dir, "Steps are not acknowledged, so the robots keep them in their spools; "
                              "no checkpoint or stats until then")
        self.lost_at_actor: dict[str, int] = {}  # robot -> seqs its actor lost to a damaged spool record
        # what --resume found damaged and quarantined: checkpoint set names, record regions, epoch.json
        self.damaged: dict[str, Any] = {"checkpoint_sets": [], "records": 0, "record_bytes": 0, "epoch": 0}
        self.queries_dropped = 0
        self.updates = 0
        self.fed = 0  # transitions in the buffers
        self.epoch, self.counter = 0, 0
        self.published_version = -1
        self.resumed_from: dict[str, Any] | None = None
        self.takeovers: list[bool] = []
        self.robot_stats = RobotStats()  # per robot: transitions, takeover rate, weights lag
        self.durable_log: collections.deque[tuple[str, int, float, float]] = collections.deque(maxlen=DURABLE_LOG)
        self._last_publish = time.monotonic()
        self._last_checkpoint_at = 0
        self._latest_weights: bytes | None = None
        self._to_publish: tuple[dict, dict, int] | None = None
        self._weights_event = threading.Event()
        self._publish_lock = threading.Lock()
        self._stop_training = threading.Event()
        self._stop_weights = threading.Event()
        self._published_at_updates = -1
        self._marks_sent_at = 0.0
        self._marks_repeated_at = 0.0
        self.trained_marks = TrainedMarks()  # paced: per robot, the highest Step seq all trained
        self.made = 0  # transitions built by the drain thread (all robots)
        self._queued_version = -1  # the version of the newest weights queued for publication
        self._trained_out: dict[str, Trained] = {}  # paced: marks to publish after their weights (weights thread)
        self._trained_last: dict[str, Trained] = {}  # paced: each robot's newest mark published (repeats, queries)
        self._trained_repeated_at = 0.0
        stored_epoch, self.model = self._load_or_create()
        run_dir.mkdir(parents=True, exist_ok=True)  # only now: the model exists
        self._start_epoch(stored_epoch)
        self.recorder = Recorder(run_dir / f"record-{len(record_files(run_dir))}.mcap")
        (run_dir / "learner.toml").write_text(to_toml(cfg))
        self.labels = TakeoverLedger()  # the Takeovers that back human labels
        self._declare()
        self.view = _live_view(cfg, session, run_dir, lambda: self.published_version)

    # ------------------------------------------------------------------ setup
    def _load_or_create(self) -> tuple[int, Any]:
        meta = checkpoint.load_meta(self.run_dir, self.damaged["checkpoint_sets"]) if self.cfg.resume else None
        stored_epoch = -1
        if meta is None:
            if self.cfg.resume:
                log.warning("--resume: no checkpoint in %s, starting afresh (records still replayed)", self.run_dir)
            model = make_model(self.cfg)
        else:
            from pvp4real.learner import PVP4Real

            model = PVP4Real.load(Path(meta["dir"]) / checkpoint.MODEL, device=self.cfg.device)
            self.updates = int(meta["updates"])
            stored_epoch = int(meta.get("epoch", -1))
            self.resumed_from = meta
        if self.cfg.resume:
            self._replay_records(model)
            stored_epoch = max(stored_epoch, self._read_epoch())
        return stored_epoch, model

    def _start_epoch(self, stored_epoch: int) -> None:
        """This run's weights epoch: above every epoch this run folder used, written before any publication."""
        self.epoch, self.counter = weights_epoch(time.time(), stored_epoch), 0
        write_json_checked(self.run_dir / EPOCH, {"epoch": self.epoch})

    def _read_epoch(self) -> int:
        """The epoch in `epoch.json`; -1 if there is none. A damaged one is quarantined and costs nothing: the
        epoch then comes from the checkpoint set and the wall clock (versions still go up)."""
        path = self.run_dir / EPOCH
        try:
            return int(read_json_checked(path)["epoch"])
        except OSError:
            return -1
        except (ValueError, KeyError, TypeError) as exc:
            self.damaged["epoch"] += 1
            where = quarantine(path, self.run_dir / checkpoint.QUARANTINE)
            log.warning("--resume: %s is damaged (%s): moved to %s; the epoch comes from the checkpoint set and "
                        "the clock (weights versions still only go up)", EPOCH, exc, where)
            return -1

    def _replay_records(self, model: Any) -> None:
        """Rebuilds the buffers and the watermarks from every Step recorded in this run folder."""
        count = 0
        damage = Damage(quarantine=self.run_dir / checkpoint.QUARANTINE)
        for rec in read_records(record_files(self.run_dir), damage=damage):
            if rec.schema == "Durable":
                with contextlib.suppress(DecodeError):
                    mark = decode(rec.data, Message)
                    self.marks.advance(mark.robot, mark.seq)
                continue
            if rec.schema != "Step":
                continue
            try:
                step = decode(rec.data, Step)
                transition = self.ingest.add(step)
            except (DecodeError, ValueError):
                continue
            count += 1
            self.marks.advance(step.robot, step.seq)
            if transition is not None:
                _feed(model, transition)
                self.fed += 1
            self._note_step(step, transition is not None)
        self.marks.take_changed()
        self._last_checkpoint_at = self.made = self.fed
        log.info("resume: replayed %d recorded Steps into %d transitions", count, self.fed)
        if damage.regions:
            self._after_damaged_records(damage)

    def _after_damaged_records(self, damage: Damage) -> None:
        """Damaged records cost their Steps (never trained on); the watermarks they held are unknown, so each
        robot's next Step is taken as its next: no actor waits on a seq only the damaged bytes knew."""
        self.damaged["records"], self.damaged["record_bytes"] = damage.regions, damage.bytes
        self.marks.forget()
        log.warning("--resume: %d damaged regions of the records (%d bytes) skipped, copied to %s: their Steps are "
                    "lost to the buffers; watermarks are relearned from the robots' next Steps",
                    damage.regions, damage.bytes, self.run_dir / checkpoint.QUARANTINE)

    def _declare(self) -> None:
        cfg, s = self.cfg, self.session
        self.step_sub = s.declare_subscriber(topics.step(topics.ANY), self._on_step)
        self.lost_sub = s.declare_subscriber(topics.lost(topics.ANY), self._on_step)  # same inbox: same order
        self.weights_pub = transport.declare_publisher(s, topics.weights(cfg.policy), transport.WEIGHTS)
        self.queryable = s.declare_queryable(topics.weights(cfg.policy), lambda q: self._on_query("weights", q))
        self.durable_queryable = s.declare_queryable(topics.durable(cfg.policy, topics.ANY),
                                                     lambda q: self._on_query("durable", q))
        self.trained_queryable = s.declare_queryable(topics.trained(cfg.policy, topics.ANY),
                                                     lambda q: self._on_query("trained", q))
        self.token = transport.declare_token(s, topics.learner_alive(cfg.policy))
        self.takeover_sub = self.labels.subscribe(s)  # every robot's takeover key: labels come from the human

    def _on_step(self, sample: Any) -> None:  # Zenoh callback: into the robot's bounded queue, nothing else
        key = str(sample.key_expr)
        self.inbox.put(topics.robot_of(key) or "", key, sample.payload.to_bytes(), time.monotonic())

    def _on_query(self, kind: str, query: Any) -> None:  # Zenoh callback: enqueue (bounded), nothing else
        try:
            self.queries.put_nowait((kind, query))
        except queue.Full:
            self.queries_dropped += 1

    # ------------------------------------------------------------------ run
    def run(self, stop: threading.Event) -> None:
        threads = [threading.Thread(target=f, name=n, daemon=True) for f, n in (
            (self._drain_loop, "drain"), (self._train_loop, "train"), (self._weights_loop, "weights"))]
        for thread in threads:
            thread.start()
        self._queue_weights()  # random-init weights at once: a late actor gets the same version everywhere
        next_stats = 0.0
        while not stop.wait(0.1):
            if time.monotonic() >= next_stats:
                self.write_stats()
                next_stats = time.monotonic() + STATS_EVERY_S
        self._finish(threads)

    def _finish(self, threads: list[threading.Thread]) -> None:
        """No more Steps; ingest what is queued, make the updates they are owed, publish and checkpoint."""
        self.step_sub.undeclare()
        self.lost_sub.undeclare()
        self.inbox.close()
        threads[0].join()
        with self.work:
            self.work.notify_all()
        while (self.ready or self._finish_owed() > 0) and threads[1].is_alive():
            time.sleep(0.05)
        self._stop_training.set()
        with self.work:
            self.work.notify_all()
        threads[1].join()
        self._queue_weights()  # the final weights, then the weights thread may go
        self._stop_weights.set()
        threads[2].join(10.0)
        self._guarded("the last checkpoint", self.save_checkpoint)
        self.write_stats()

    def close(self) -> None:
        if self.view is not None:
            self.view.close()  # writes view.png into the run folder
        for entity in (self.queryable, self.durable_queryable, self.trained_queryable, self.weights_pub, self.token,
                       self.takeover_sub):
            entity.undeclare()
        self.recorder.close()

    def _guarded(self, what: str, fn: Any, *args: Any) -> None:
        """Runs one unit of a loop's work; an unexpected exception is logged with its traceback and counted."""
        try:
            fn(*args)
        except Exception as exc:
            if self.disk.failed(exc):  # said once; the Step stays unacknowledged and is sent again
                return
            self.errors += 1
            self.rlog.exception(exc, "%s failed (%d errors so far); going on", what, self.errors)

    # ------------------------------------------------------------------ drain thread
    def _drain_loop(self) -> None:
        while True:
            item = self.inbox.get(DRAIN_WAIT_S)
            if item is None and self.inbox.closed:
                self._guarded("watermarks", self._publish_marks, True)
                return
            if item is not None:
                self._guarded("a Step", self._take, *item)
            self._guarded("watermarks", self._marks_due)  # also after duplicates: the repeats go on

    def _repeat_due(self) -> bool:
        return time.monotonic() - self._marks_repeated_at >= MARK_REPEAT_S

    def _marks_due(self) -> None:
        """A moved watermark goes out at once when nothing else waits, else at most MARK_EVERY_S later."""
        if not self.inbox.qsize() or time.monotonic() - self._marks_sent_at >= MARK_EVERY_S:
            self._publish_marks(self._repeat_due())

    def _decoded(self, robot: str, key: str, data: bytes) -> Step | None:
        """The Step, or None (dropped, logged, counted): malformed, or of the other task.

        A Step of the other task is neither recorded nor acknowledged: it stays in its actor's spool (bounded,
        oldest novice Steps dropped first), so once both run the same --task nothing recorded is wrong and
        what the spool still holds can be delivered to a learner of its task. Acknowledging it unrecorded
        would have the actor delete Steps that no learner stored."""
        try:
            step = decode(data, Step)
            if robot != step.robot:
                raise DecodeError(f"robot: {step.robot!r} published on {key}")
            mismatch = task_mismatch(self.cfg.task, step)
            if mismatch is None:
                frame_of(self.cfg.task, step)
        except (DecodeError, ValueError) as exc:
            self._bad_message(key, exc)
            return None
        if mismatch is not None:
            self.task_mismatch[robot] = self.task_mismatch.get(robot, 0) + 1
            if self.task_mismatch[robot] == 1:  # once per robot, then counted quietly (report: task_mismatch)
                log.warning("dropped Steps of robot %s (counted in task_mismatch): %s", robot, mismatch)
            return None
        return step

    def _labelled(self, step: Step, data: bytes) -> tuple[Step, bytes]:
        """The Step as stored: a human label no Takeover received here backs becomes a novice step (recorded as
        such, so --resume replays it the same)."""
        if self.cfg.paced:
            self.labels.wait_for(step, PACED_WAIT_S)  # its copy of the Takeover may come after the Step
        if self.labels.verify(step):
            return step, data
        step = as_novice(step)
        return step, encode(step)

    def _take(self, robot: str, key: str, data: bytes, arrived: float) -> None:
        if key.endswith("/lost"):
            self._take_lost(robot, key, data)
            return
        step = self._decoded(robot, key, data)
        if step is None:
            return
        verdict = self.marks.classify(robot, step.seq, self.ingest.known(step))
        if verdict in ("duplicate", "ahead"):  # dropped before anything is recorded
            self.ingest.stats.duplicates += verdict == "duplicate"
            return
        if verdict == "covered":  # a Step already held, numbered next: the watermark moves, durably
            mark = encode(Message(robot=robot, t=time.monotonic(), seq=step.seq))
            self.recorder.write(topics.durable(self.cfg.policy, robot), "Durable", mark)
            self.marks.advance(robot, step.seq)
            self.ingest.stats.duplicates += 1
            self._marks_due()
            self._note_taken(robot, step.seq, None)
            return
        if self.disk.trouble and not self.disk.due():
            return  # one probe a second while the run folder cannot be written: the robot sends it again
        if verdict == "reset":
            log.warning("robot %s numbers its Steps from %d again (its spool was lost?)", robot, step.seq)
        step, data = self._labelled(step, data)
        self.recorder.write(key, "Step", data)
        self.disk.ok()
        try:
            record_step_for_foxglove(self.recorder, key, data)
        except OSError as exc:  # the Step is recorded: only its Foxglove views are missing
            if not self.disk.failed(exc):
                raise
        self.marks.advance(robot, step.seq)
        self.durable_log.append((robot, step.seq, arrived, time.monotonic()))
        self._marks_due()  # before ingest: the robot hears of it without waiting for the frame work
        transition = self.ingest.add(step)
        self._note_step(step, transition is not None)
        self._note_taken(robot, step.seq, transition)

    def _take_lost(self, robot: str, key: str, data: bytes) -> None:
        """The actor lost the Step numbered `seq` (its spool record was damaged): the watermark moves past it,
        durably (a `Durable` record), so the Steps after it are taken. Only as the next seq, like a Step."""
        try:
            msg = decode(data, Message)
            if msg.robot != robot:
                raise DecodeError(f"robot: {msg.robot!r} published on {key}")
        except DecodeError as exc:
            self._bad_message(key, exc)
            return
        mark = self.marks.get(robot)
        if mark is not None and msg.seq != mark + 1:
            if msg.seq > mark + 1:
                self.marks.ahead[robot] = self.marks.ahead.get(robot, 0) + 1
            return
        self.recorder.write(topics.durable(self.cfg.policy, robot), "Durable",
                            encode(Message(robot=robot, t=time.monotonic(), seq=msg.seq)))
        self.marks.advance(robot, msg.seq)
        self.lost_at_actor[robot] = self.lost_at_actor.get(robot, 0) + 1
        self.rlog.warning(("lost", robot), "robot %s lost the Step numbered %d to a damaged spool record "
                          "(%d so far, counted in lost_at_actor); delivery goes on", robot, msg.seq,
                          self.lost_at_actor[robot])
        self._marks_due()
        self._note_taken(robot, msg.seq, None)

    def _note_taken(self, robot: str, seq: int, transition: Transition | None) -> None:
        """A Step of `robot` was taken (`seq` its watermark now): its transition (if any) goes to training,
        and a paced learner notes what its Trained mark waits for (woken even with no transition: the mark moves)."""
        if transition is not None:
            self.ready.append(transition)
            self.made += 1
        if self.cfg.paced:
            self.trained_marks.taken(robot, seq, self.made)
        if transition is not None or self.cfg.paced:
            with self.work:
                self.work.notify_all()

    def _publish_marks(self, repeat: bool) -> None:
        """Each robot's watermark that moved (all of them when `repeat`), once the record is on disk."""
        changed = self.marks.take_changed()
        if repeat:
            changed = self.marks.snapshot()
            self._marks_repeated_at = time.monotonic()
        if not changed:
            return
        self.recorder.sync()
        for robot, seq in changed.items():
            self._put_mark(robot, seq)
        self._marks_sent_at = time.monotonic()

    def _put_mark(self, robot: str, seq: int) -> None:
        data = encode(Message(robot=robot, t=time.monotonic(), seq=seq))
        self.session.put(topics.durable(self.cfg.policy, robot), data, congestion_control=DURABLE.congestion,
                         priority=DURABLE.priority)

    def _note_step(self, step: Step, transition: bool) -> None:
        self.robot_stats.step(step.robot, step.weights_version, step.intervened, step.done, transition)
        if not step.done:
            self.takeovers.append(bool(step.intervened))
            del self.takeovers[:-20_000]

    def _bad_message(self, key: str, exc: Exception) -> None:
        self.bad += 1
        self.rlog.warning(("malformed", key), "dropped a malformed Step on %s (%d so far): %s", key, self.bad, exc)

    # ------------------------------------------------------------------ training thread
    def _owed(self) -> int:
        return int(self.cfg.utd_max * self.fed) - self.updates

    def _behind(self) -> bool:
        return self._owed() > 0 and self.fed > 0

    def _finish_owed(self) -> int:
        """Updates a stopping learner still makes: paced, all it owes (exactly utd_max per transition); free,
        up to one per transition: `utd_max` bounds continuous training, it is not a debt to pay at exit."""
        ratio = self.cfg.utd_max if self.cfg.paced else min(1.0, self.cfg.utd_max)
        return int(ratio * self.fed) - self.updates if self.fed else 0

    def _train_loop(self) -> None:
        while not self._stop_training.is_set():
            self._guarded("training", self._train_once)

    def _train_once(self) -> None:
        if self.cfg.paced:
            self._train_paced()
        else:
            self._train_free()
        if self.fed - self._last_checkpoint_at >= self.cfg.checkpoint_every_steps and self.disk.due():
            self.save_checkpoint()

    def _train_paced(self) -> None:
        """Lockstep: one transition in, then the updates it is owed, then the next, so the updates are the
        same whatever the arrival timing; with nothing ready nor owed, weights and Trained marks go out at once."""
        if self._behind():
            self._update(min(MAX_CHUNK, self._owed()))
        elif self.ready:
            with self.model_lock:
                _feed(self.model, self.ready.popleft())
                self.fed += 1
        else:
            self._publish_trained()
            with self.work:
                if not self.ready:
                    self.work.wait(DRAIN_WAIT_S)

    def _update(self, n: int) -> None:
        with self.model_lock:
            self.model.train(gradient_steps=n)
        self.updates += n

    def _publish_trained(self) -> None:
        """Paced and idle: the weights that reflect every update (if they changed), then each robot's mark that
        moved, carrying that version (the weights thread puts them in this order)."""
        moved = self.trained_marks.trained(self.fed)
        if self.updates != self._published_at_updates:
            self._queue_weights()
        if not moved:
            return
        now = time.monotonic()
        marks = {robot: Trained(robot=robot, t=now, seq=seq, version=self._queued_version, updates=self.updates)
                 for robot, seq in moved.items()}
        with self._publish_lock:
            self._trained_out.update(marks)
        self._weights_event.set()

    def _train_free(self) -> None:
        self._feed_ready()
        if self._behind():
            n = min(MAX_CHUNK, self._owed())
            with self.model_lock:
                self.model.train(gradient_steps=n)
            self.updates += n
        elif not self.ready:
            with self.work:
                self.work.wait(DRAIN_WAIT_S)
        self._maybe_publish()

    def _feed_ready(self) -> None:
        """Every transition the drain thread made ready joins the buffers (under the model lock, briefly)."""
        if not self.ready:
            return
        with self.model_lock:
            while self.ready:
                _feed(self.model, self.ready.popleft())
                self.fed += 1

    def _maybe_publish(self) -> None:
        changed = self.updates != self._published_at_updates
        every = self.cfg.publish_every_updates
        due = time.monotonic() - self._last_publish >= self.cfg.publish_every_s
        if changed and (due or (every and self.updates - self._published_at_updates >= every)):
            self._queue_weights()

    def _next_version(self) -> int:
        if self.counter >= (1 << COUNTER_BITS) - 1:  # the counter is spent: next epoch (still above all before)
            self.epoch, self.counter = self.epoch + 1, 0
            write_json_checked(self.run_dir / EPOCH, {"epoch": self.epoch})
        self.counter += 1
        return weights_version(self.epoch, self.counter)

    def _queue_weights(self) -> None:
        with self.model_lock:
            spec, params = self.model.export_policy()
        with self._publish_lock:
            self._queued_version = self._next_version()
            self._to_publish = (spec, params, self._queued_version)
        self._published_at_updates = self.updates
        self._last_publish = time.monotonic()
        self._weights_event.set()

    # ------------------------------------------------------------------ weights thread
    def _weights_loop(self) -> None:
        while True:
            self._weights_event.wait(0.05)
            self._weights_event.clear()
            with self._publish_lock:  # weights and the marks that follow them, taken together
                item, self._to_publish = self._to_publish, None
                marks, self._trained_out = self._trained_out, {}
            if item is not None:
                self._guarded("publishing weights", self._publish, *item)
            self._guarded("publishing Trained marks", self._put_trained, marks)
            self._guarded("answering queries", self._answer_queries)
            if self._stop_weights.is_set() and self._to_publish is None:
                return

    def _publish(self, spec: dict, params: dict, version: int) -> None:
        from pvp4real.common.policy_net import spec_hash

        msg = Weights(robot="learner", t=time.monotonic(), seq=version, policy=self.cfg.policy, version=version,
                      spec=spec, spec_hash=spec_hash(spec), params=params)
        data = encode(msg)
        self.weights_pub.put(data)
        self._latest_weights = data
        self.published_version = version
        self.robot_stats.published(version)

    def _put_trained(self, marks: dict[str, Trained]) -> None:
        """Paced: the new marks (after the weights they name were put), and every robot's newest one again each
        TRAINED_REPEAT_S (a lost sample, a late actor)."""
        if not self.cfg.paced:
            return
        self._trained_last.update(marks)
        if time.monotonic() - self._trained_repeated_at >= TRAINED_REPEAT_S:
            marks, self._trained_repeated_at = dict(self._trained_last), time.monotonic()
        for robot, mark in marks.items():
            self.session.put(topics.trained(self.cfg.policy, robot), encode(mark),
                             congestion_control=DURABLE.congestion, priority=DURABLE.priority)

    def _answer_queries(self) -> None:
        while True:
            try:
                kind, query = self.queries.get_nowait()
            except queue.Empty:
                return
            try:
                if kind == "weights" and self._latest_weights is not None:
                    query.reply(topics.weights(self.cfg.policy), self._latest_weights)
                elif kind == "durable":
                    self._answer_durable(query)
                elif kind == "trained":
                    self._answer_trained(query)
            finally:
                query.drop()

    def _answer_durable(self, query: Any) -> None:
        wanted = str(query.key_expr).rsplit("/", 1)[-1]
        for robot, seq in self.marks.snapshot().items():
            if wanted in (topics.ANY, robot):
                query.reply(topics.durable(self.cfg.policy, robot),
                            encode(Message(robot=robot, t=time.monotonic(), seq=seq)))

    def _answer_trained(self, query: Any) -> None:
        wanted = str(query.key_expr).rsplit("/", 1)[-1]
        for robot, mark in list(self._trained_last.items()):
            if wanted in (topics.ANY, robot):
                query.reply(topics.trained(self.cfg.policy, robot), encode(mark))

    # ------------------------------------------------------------------ checkpoints and stats
    def save_checkpoint(self) -> None:
        """One atomic set (model, exported policy, every counter), all taken at one moment under the model lock."""
        from pvp4real.common.policy_net import spec_hash

        with self.model_lock:
            spec, params = self.model.export_policy()
            weights = Weights(robot="learner", t=time.monotonic(), seq=0, policy=self.cfg.policy,
                              version=max(self.published_version, 0), spec=spec, spec_hash=spec_hash(spec),
                              params=params)
            meta = {"transitions": self.fed, "steps": self.ingest.stats.steps, "updates": self.updates,
                    "version": weights.version, "epoch": self.epoch, "counter": self.counter,
                    "task": self.cfg.task, "variant": self.cfg.variant, "time": time.time()}
            checkpoint.save(self.run_dir, self.model, weights, meta)
        self.disk.ok()
        self._last_checkpoint_at = meta["transitions"]

    def settings_text(self) -> str:
        """What the model trains with (a resumed model keeps the N and CNN layout it was made with)."""
        share = self.model.policy.share_features_extractor
        return (f"device {self.model.device}, N = {self.model.batch_size}, "
                + ("one CNN shared by actor and critic" if share else "separate networks")
                + ("" if self.resumed_from else f" ({training_settings(self.cfg).why})"))

    def report(self) -> dict[str, Any]:
        s = self.ingest.stats
        recent = self.takeovers[-500:]
        log_ = list(self.durable_log)
        return {"steps": s.steps, "transitions": s.transitions, "fed": self.fed, "duplicates": s.duplicates,
                "gaps": s.gaps, "missing_steps": s.missing_steps, "refused_jumps": s.refused_jumps,
                "evicted_open": s.evicted_open, "episodes": s.episodes, "finished": s.finished,
                "bad_messages": self.bad, "task_mismatch": dict(self.task_mismatch), "errors": self.errors,
                "updates": self.updates, "batch_size": self.model.batch_size,
                "share_features": bool(self.model.policy.share_features_extractor), "device": str(self.model.device),
                "paced": self.cfg.paced, "trained_marks": self.trained_marks.snapshot(),
                "weights_version": self.published_version, "epoch": self.epoch,
                "queued": self.inbox.qsize(), "ready": len(self.ready), "queue_dropped": dict(self.inbox.dropped),
                "watermarks": self.marks.snapshot(), "ahead": dict(self.marks.ahead),
                "seq_resets": dict(self.marks.resets), "queries_dropped": self.queries_dropped,
                "lost_at_actor": dict(self.lost_at_actor), "damaged": self.damaged,
                "disk_trouble": self.disk.trouble, "disk_errors": self.disk.errors,
                "takeover_rate_recent": float(np.mean(recent)) if recent else 0.0,
                "takeover_history": _windowed(self.takeovers, 100), "resumed_from": self.resumed_from,
                "recorded": self.recorder.count, "labels": self.labels.report(),
                "human_rows": self.model.replay_buffer.human.size(),
                "robots": self.robot_stats.report(), "buffers": _buffers(self.model.replay_buffer),
                "durable_log": {"robot": [e[0] for e in log_], "seq": [e[1] for e in log_],
                                "arrived": [e[2] for e in log_], "durable": [e[3] for e in log_]}}

    def write_stats(self) -> None:
        """`stats.json`, rewritten every second; on a full disk or read-only folder, skipped (the state says so)."""
        try:
            checkpoint.write_json_atomic(self.run_dir / STATS, self.report())
        except OSError as exc:
            if not self.disk.failed(exc):
                raise


def weights_epoch(now_s: float, stored_epoch: int) -> int:
    """The epoch of a learner start: the wall clock in seconds, but always above the last epoch used."""
    return max(int(now_s), stored_epoch + 1)


def weights_version(epoch: int, counter: int) -> int:
    """Weights.version: epoch · 2^24 + counter (counter < 2^24), so later epochs always give higher versions."""
    if not 0 <= counter < 1 << COUNTER_BITS:
        raise ValueError(f"counter {counter} outside [0, 2^{COUNTER_BITS})")
    return (epoch << COUNTER_BITS) + counter




def _windowed(flags: list[bool], window: int) -> list[float]:
    return [float(np.mean(flags[i:i + window])) for i in range(0, len(flags) - window + 1, window)]


def _buffers(rb: Any) -> dict[str, Any]:
    """Rows in D_h and D_n, frames stored (0 without images) and replay bytes per stored step."""
    size = rb.size()
    return {"human": rb.human.size(), "novice": rb.novice.size(),
            "frames": rb.frames.frames_in_use if rb.frames is not None else 0,
            "bytes_per_step": round(rb.storage_bytes() / size, 1) if size else 0.0}


def _live_view(cfg: LearnerConfig, session: Any, run_dir: Path, version: Any) -> Any:
    """The Foxglove live view (docs/live-view.md) when `--view`: its own subscribers, never in the ingest path."""
    if not cfg.view:
        return None
    from pvp4real.learner.live_view import LiveView

    return LiveView(session, cfg, weights_version=version, run_dir=run_dir)


def _feed(model: Any, t: Transition) -> None:
    model.add_transition(t.obs, t.next_obs, t.a_n, t.a_h, t.intervened, t.takeover_start, t.done, t.timeout,
                         source=t.robot)  # frames linked per robot: ~1 frame a step however many robots


def main(cfg: LearnerConfig, stop: threading.Event | None = None, live: bool = False) -> int:
    """Serves until `stop` (or SIGINT/SIGTERM), then finishes owed updates, checkpoints and exits.

    `live` (the CLI): a progress line every few seconds, curves.png and results.json (`learner.live`)."""
    from pvp4real.learner.live import LearnerProgress

    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    run_dir = Path(cfg.run_dir) if cfg.run_dir else default_run_dir(cfg.task)
    problem = unwritable(run_dir)
    if problem:
        print(f"pvp4real learner: cannot write the run folder {run_dir} ({problem}): give --run-dir on a writable "
              "disk", file=sys.stderr)
        return 2
    created = not run_dir.exists()
    with transport.open_session(cfg) as session:
        try:
            service = LearnerService(cfg, session, run_dir)
        except BaseException:
            if created:  # a learner that fails at start leaves no run folder behind
                shutil.rmtree(run_dir, ignore_errors=True)
            raise
        log.info("learner: task %s, run folder %s, utd_max %.1f, weights epoch %d; training: %s", cfg.task,
                 run_dir, cfg.utd_max, service.epoch, service.settings_text())
        progress = LearnerProgress(service, cfg, run_dir, log).start() if live else None
        try:
            service.run(stop)
        finally:
            service.close()
            if progress is not None:
                progress.close()
    return 0


def unwritable(folder: Path) -> str:
    """Why nothing can be written in `folder` (or where it would be made), "" if something can."""
    place = folder
    while not place.exists() and place != place.parent:
        place = place.parent
    try:
        fd, probe = tempfile.mkstemp(prefix=".pvp4real-probe-", dir=place)
    except OSError as exc:
        return exc.strerror or str(exc)
    os.close(fd)
    os.unlink(probe)
    return ""


def cli(argv: list[str]) -> int:
    cfg = parse_or_exit(LearnerConfig, argv, prog="pvp4real learner")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s learner %(levelname)s %(message)s")
    return main(cfg, live=True)
