"""`pvp4real learner`: the training service (design §1, §3, §5, §7, §8).

Threads:
- the Zenoh Step callback only enqueues the payload (a FIFO nobody can fill up: it never blocks Zenoh);
- the drain thread decodes, records to MCAP, rebuilds transitions (`Ingest`) and feeds `PVP4Real`;
- the training thread runs updates whenever fewer than `utd` × transitions have been made, publishes
  weights every `publish_every_updates` updates or `publish_every_s` seconds, and checkpoints atomically
  every `checkpoint_every_steps` transitions;
- the weights thread encodes and publishes (BLOCK, DATA_LOW) and answers late joiners' queries on the
  weights key with the newest weights.
`--resume` loads the run folder's checkpoint and replays its MCAP records into fresh buffers.
"""

from __future__ import annotations

import logging
import queue
import re
import signal
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from pvp4real.common import topics, transport
from pvp4real.common.config import LearnerConfig, parse_or_exit, to_toml
from pvp4real.common.protocol import DecodeError, Step, Weights, decode, encode
from pvp4real.common.recording import Recorder, read_records, record_step_for_foxglove
from pvp4real.learner import checkpoint
from pvp4real.learner.ingest import Ingest, Transition

log = logging.getLogger("pvp4real.learner")
STATS = "stats.json"
STATS_EVERY_S = 1.0
MAX_CHUNK = 4  # updates per train() call: the drain thread waits at most this long for the model lock


def default_run_dir(task: str) -> Path:
    return Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}-{task}"


def record_files(run_dir: Path) -> list[Path]:
    """The run's MCAP records in the order they were written (record-0, record-1 after a resume, ...)."""
    found = [(int(m.group(1)), p) for p in run_dir.glob("record-*.mcap") if (m := re.match(r"record-(\d+)", p.stem))]
    return [p for _, p in sorted(found)]


def make_model(cfg: LearnerConfig) -> Any:
    from pvp4real.common.obs import action_space, observation_space
    from pvp4real.learner import PVP4Real

    return PVP4Real.from_spaces(
        observation_space(cfg.task), action_space(), variant=cfg.variant, learning_rate=cfg.learning_rate,
        buffer_size=cfg.buffer_size, batch_size=cfg.batch_size, tau=cfg.tau, gamma=cfg.gamma,
        proxy_value=cfg.proxy_value, bc_weight=cfg.bc_weight, seed=cfg.seed, device=cfg.device)


class LearnerService:
    """The learner on an open session; `run(stop)` serves until `stop` is set, then finishes its updates."""

    def __init__(self, cfg: LearnerConfig, session: Any, run_dir: Path) -> None:
        self.cfg, self.session, self.run_dir = cfg, session, run_dir
        run_dir.mkdir(parents=True, exist_ok=True)
        self.ingest = Ingest(cfg.task)
        self.model_lock = threading.Lock()
        self.work = threading.Condition()
        self.inbox: queue.Queue[tuple[str, bytes] | None] = queue.Queue()
        self.queries: queue.Queue[Any] = queue.Queue()
        self.bad = 0
        self.updates = 0
        self.version = 0
        self.published_version = -1
        self.resumed_from: dict[str, Any] | None = None
        self.takeovers: list[bool] = []
        self._last_publish = time.monotonic()
        self._last_checkpoint_at = 0
        self._latest_weights: bytes | None = None
        self._to_publish: tuple[dict, dict, int] | None = None
        self._weights_event = threading.Event()
        self._publish_lock = threading.Lock()
        self._stop_training = threading.Event()
        self._stop_weights = threading.Event()
        self._checkpoint_due = False
        self._published_at_updates = 0
        self.model = self._load_or_create()
        self.recorder = Recorder(run_dir / f"record-{len(record_files(run_dir))}.mcap")
        (run_dir / "learner.toml").write_text(to_toml(cfg))
        self._declare()
        self.view = _live_view(cfg, session, run_dir, lambda: self.published_version)

    # ------------------------------------------------------------------ setup
    def _load_or_create(self) -> Any:
        meta = checkpoint.load_meta(self.run_dir) if self.cfg.resume else None
        if meta is None:
            if self.cfg.resume:
                log.warning("--resume: no checkpoint in %s, starting afresh (records still replayed)", self.run_dir)
            model = make_model(self.cfg)
        else:
            from pvp4real.learner import PVP4Real

            model = PVP4Real.load(self.run_dir / checkpoint.MODEL, device=self.cfg.device)
            self.updates, self.version = int(meta["updates"]), int(meta["version"]) + 1
            self.resumed_from = meta
        if self.cfg.resume:
            self._replay_records(model)
        return model

    def _replay_records(self, model: Any) -> None:
        """Rebuilds the buffers from every Step recorded in this run folder (duplicates dropped by ingest)."""
        count = 0
        for rec in read_records(record_files(self.run_dir), schema="Step"):
            try:
                step = decode(rec.data, Step)
            except DecodeError:
                continue
            count += 1
            transition = self.ingest.add(step)
            if transition is not None:
                _feed(model, transition)
            self._note_step(step)
        self._last_checkpoint_at = self.ingest.stats.transitions
        log.info("resume: replayed %d recorded Steps into %d transitions", count, self.ingest.stats.transitions)

    def _declare(self) -> None:
        cfg, s = self.cfg, self.session
        self.step_sub = s.declare_subscriber(topics.step(topics.ANY), self._on_step)
        self.weights_pub = transport.declare_publisher(s, topics.weights(cfg.policy), transport.WEIGHTS)
        self.queryable = s.declare_queryable(topics.weights(cfg.policy), self.queries.put)
        self.token = transport.declare_token(s, topics.learner_alive(cfg.policy))

    def _on_step(self, sample: Any) -> None:  # Zenoh callback: enqueue, nothing else
        self.inbox.put((str(sample.key_expr), sample.payload.to_bytes()))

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
        self.inbox.put(None)
        threads[0].join()
        with self.work:
            self.work.notify_all()
        while self._behind() and threads[1].is_alive():
            time.sleep(0.05)
        self._stop_training.set()
        with self.work:
            self.work.notify_all()
        threads[1].join()
        self._queue_weights()  # the final weights, then the weights thread may go
        self._stop_weights.set()
        threads[2].join(10.0)
        self.save_checkpoint()
        self.write_stats()

    def close(self) -> None:
        if self.view is not None:
            self.view.close()  # writes view.png into the run folder
        for entity in (self.queryable, self.weights_pub, self.token):
            entity.undeclare()
        self.recorder.close()

    # ------------------------------------------------------------------ drain thread
    def _drain_loop(self) -> None:
        while True:
            item = self.inbox.get()
            if item is None:
                return
            self._take(*item)

    def _take(self, key: str, data: bytes) -> None:
        try:
            step = decode(data, Step)
            if topics.robot_of(key) != step.robot:
                raise DecodeError(f"robot: {step.robot!r} published on {key}")
        except DecodeError as exc:
            self._bad_message(key, exc)
            return
        self.recorder.write(key, "Step", data)
        record_step_for_foxglove(self.recorder, key, data)
        try:
            transition = self.ingest.add(step)
        except ValueError as exc:
            self._bad_message(key, exc)
            return
        self._note_step(step)
        if transition is not None:
            with self.model_lock:
                _feed(self.model, transition)
            with self.work:
                self.work.notify_all()
            if self.ingest.stats.transitions - self._last_checkpoint_at >= self.cfg.checkpoint_every_steps:
                self._checkpoint_due = True

    def _note_step(self, step: Step) -> None:
        if not step.done:
            self.takeovers.append(bool(step.intervened))

    def _bad_message(self, key: str, exc: Exception) -> None:
        self.bad += 1
        if self.bad <= 10 or self.bad % 100 == 0:
            log.warning("dropped a malformed Step on %s (%d so far): %s", key, self.bad, exc)

    # ------------------------------------------------------------------ training thread
    def _owed(self) -> int:
        return int(self.cfg.utd * self.ingest.stats.transitions) - self.updates

    def _behind(self) -> bool:
        return self._owed() > 0 and self.ingest.stats.transitions > 0

    def _train_loop(self) -> None:
        while not self._stop_training.is_set():
            with self.work:
                if not self._behind():
                    self.work.wait(0.1)
            if self._behind():
                n = min(MAX_CHUNK, self._owed())
                with self.model_lock:
                    self.model.train(gradient_steps=n)
                self.updates += n
                self._maybe_publish()
            if self._checkpoint_due:
                self._checkpoint_due = False
                self.save_checkpoint()

    def _maybe_publish(self) -> None:
        since = self.updates - self._published_at_updates
        elapsed = time.monotonic() - self._last_publish
        if since >= self.cfg.publish_every_updates or elapsed >= self.cfg.publish_every_s:
            self._queue_weights()

    def _queue_weights(self) -> None:
        with self.model_lock:
            spec, params = self.model.export_policy()
        with self._publish_lock:
            self._to_publish = (spec, params, self.version)
            self.version += 1
        self._published_at_updates = self.updates
        self._last_publish = time.monotonic()
        self._weights_event.set()

    # ------------------------------------------------------------------ weights thread
    def _weights_loop(self) -> None:
        while True:
            self._weights_event.wait(0.05)
            self._weights_event.clear()
            with self._publish_lock:
                item, self._to_publish = self._to_publish, None
            if item is not None:
                self._publish(*item)
            self._answer_queries()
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

    def _answer_queries(self) -> None:
        while True:
            try:
                query = self.queries.get_nowait()
            except queue.Empty:
                return
            if self._latest_weights is not None:
                query.reply(topics.weights(self.cfg.policy), self._latest_weights)
            query.drop()

    # ------------------------------------------------------------------ checkpoints and stats
    def save_checkpoint(self) -> None:
        from pvp4real.common.policy_net import spec_hash

        with self.model_lock:
            spec, params = self.model.export_policy()
            weights = Weights(robot="learner", t=time.monotonic(), seq=0, policy=self.cfg.policy,
                              version=max(self.version - 1, 0), spec=spec, spec_hash=spec_hash(spec), params=params)
            meta = {"transitions": self.ingest.stats.transitions, "steps": self.ingest.stats.steps,
                    "updates": self.updates, "version": weights.version, "task": self.cfg.task,
                    "variant": self.cfg.variant, "time": time.time()}
            checkpoint.save(self.run_dir, self.model, weights, meta)
        self._last_checkpoint_at = meta["transitions"]

    def report(self) -> dict[str, Any]:
        s = self.ingest.stats
        recent = self.takeovers[-500:]
        return {"steps": s.steps, "transitions": s.transitions, "duplicates": s.duplicates, "gaps": s.gaps,
                "missing_steps": s.missing_steps, "episodes": s.episodes, "finished": s.finished,
                "bad_messages": self.bad, "updates": self.updates, "weights_version": self.published_version,
                "queued": self.inbox.qsize(), "takeover_rate_recent": float(np.mean(recent)) if recent else 0.0,
                "takeover_history": _windowed(self.takeovers, 100), "resumed_from": self.resumed_from,
                "recorded": self.recorder.count}

    def write_stats(self) -> None:
        checkpoint.write_json_atomic(self.run_dir / STATS, self.report())


def _windowed(flags: list[bool], window: int) -> list[float]:
    return [float(np.mean(flags[i:i + window])) for i in range(0, len(flags) - window + 1, window)]


def _live_view(cfg: LearnerConfig, session: Any, run_dir: Path, version: Any) -> Any:
    """The Foxglove live view (issue 16) when `--view`: its own subscribers, never in the ingest path."""
    if not cfg.view:
        return None
    from pvp4real.learner.live_view import LiveView

    return LiveView(session, cfg, weights_version=version, run_dir=run_dir)


def _feed(model: Any, t: Transition) -> None:
    model.add_transition(t.obs, t.next_obs, t.a_n, t.a_h, t.intervened, t.takeover_start, t.done, t.timeout)


def main(cfg: LearnerConfig, stop: threading.Event | None = None) -> int:
    """Serves until `stop` (or SIGINT/SIGTERM), then finishes owed updates, checkpoints and exits."""
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    run_dir = Path(cfg.run_dir) if cfg.run_dir else default_run_dir(cfg.task)
    with transport.open_session(cfg) as session:
        service = LearnerService(cfg, session, run_dir)
        log.info("learner: task %s, run folder %s, batch %d, utd %.1f", cfg.task, run_dir, cfg.batch_size, cfg.utd)
        try:
            service.run(stop)
        finally:
            service.close()
    return 0


def cli(argv: list[str]) -> int:
    cfg = parse_or_exit(LearnerConfig, argv, prog="pvp4real learner")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s learner %(levelname)s %(message)s")
    return main(cfg)
