"""`pvp4real learner`: the training service, a composition of small parts on one Zenoh session.

Threads, each driving one part:
- drain (`learner/intake.py`): the Zenoh Step callback only fills its robot's bounded queue; the drain
  thread decodes, drops what it already has, checks labels, records to MCAP, acknowledges (each robot's
  durable watermark, `learner/acks.py`), rebuilds transitions and hands them to training;
- training (`learner/training.py`): the schedule picked at start, free-running or paced (`--paced`,
  lockstep with paced fake robots), moves ready transitions into the buffers and makes the updates they are
  owed; a checkpoint set every `checkpoint_every_steps` transitions (`learner/checkpointing.py`);
- weights (`learner/publication.py`): versions and publishes the weights the schedule queued, then the
  Trained marks that name them (paced), and answers queries: the newest weights, each robot's watermark,
  each robot's Trained mark.

`report()` (what `stats.json` holds, rewritten every second) also has, per robot heard from, `robots`:
{id: {steps, transitions, takeover_rate, takeover_rate_last_500, weights_version, weights_lag_steps,
weights_lag_versions}} (`learner/robot_stats.py` defines the weights lag in Steps), and `buffers`: {human,
novice, frames, bytes_per_step} (rows of D_h and D_n, frames stored, replay bytes per stored step).

`--resume` loads the run folder's current checkpoint set and replays its MCAP records into fresh buffers
(and the watermarks). The run folder is created only once the model exists (a learner that fails at start
leaves none).
"""

from __future__ import annotations

import logging
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from pvp4real.common import topics, transport
from pvp4real.common.config import parse_or_exit, to_toml
from pvp4real.common.diskstate import DiskState
from pvp4real.common.protocol import weights_label
from pvp4real.common.ratelog import RateLimitedLog
from pvp4real.common.recording import Recorder, record_files
from pvp4real.learner import checkpoint
from pvp4real.learner.acks import Acknowledger
from pvp4real.learner.checkpointing import Checkpointer, Resume
from pvp4real.learner.config import LearnerConfig
from pvp4real.learner.delivery import RobotInbox, Watermarks
from pvp4real.learner.ingest import Ingest
from pvp4real.learner.intake import IntakeCounts, IntakeParts, StepIntake
from pvp4real.learner.labels import TakeoverLedger
from pvp4real.learner.publication import QueryDesk, WeightsPublisher, WeightsVersions, weights_version
from pvp4real.learner.training import Training, per_transition, schedule_for, training_settings

log = logging.getLogger("pvp4real.learner")
STATS = "stats.json"
STATS_EVERY_S = 1.0


def default_run_dir(task: str) -> Path:
    return Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}-{task}"


class LearnerService:
    """The learner on an open session; `run(stop)` serves until `stop` is set, then finishes its updates."""

    def __init__(self, cfg: LearnerConfig, session: Any, run_dir: Path) -> None:
        self.cfg, self.session, self.run_dir = cfg, session, run_dir
        self.ingest, self.marks, self.inbox, self.counts = Ingest(cfg.task), Watermarks(), RobotInbox(), IntakeCounts()
        self.errors = 0  # unexpected exceptions caught in a loop (logged with their traceback)
        self.rlog = RateLimitedLog(log)
        self.disk = DiskState(log, run_dir, "Steps are not acknowledged, so the robots keep them in their spools; "
                              "no checkpoint or stats until then")
        self._stop_training, self._stop_weights = threading.Event(), threading.Event()
        self.resume = Resume(cfg, run_dir, self.marks, self.ingest, self.counts)
        stored_epoch, self.model = self.resume.load_or_create()
        run_dir.mkdir(parents=True, exist_ok=True)  # only once the model exists
        self.training = Training(self.model, per_transition(cfg), fed=self.resume.fed, updates=self.resume.updates)
        self.publisher = WeightsPublisher(cfg, session, self.training, WeightsVersions(run_dir, stored_epoch),
                                          self.counts.robot_stats.published)
        self.schedule = schedule_for(cfg, self.training, self.publisher)
        self.checkpointer = Checkpointer(cfg, run_dir, self.training, self.ingest, self.publisher, self.disk)
        self.recorder = Recorder(run_dir / f"record-{len(record_files(run_dir))}.mcap")
        (run_dir / "learner.toml").write_text(to_toml(cfg))
        self.labels = TakeoverLedger()  # the Takeovers that back human labels
        acks = Acknowledger(session, cfg.policy, self.marks, self.inbox, self.recorder)
        self.intake = StepIntake(cfg, IntakeParts(self.ingest, self.inbox, acks, self.recorder, self.disk,
                                                  self.labels, self.counts), self.schedule, self.rlog)
        self.desk = QueryDesk({"weights": self.publisher.answer, "durable": acks.answer,
                               "trained": self.publisher.trained.answer})
        self._declare()
        self.view = _live_view(cfg, session, run_dir, lambda: self.publisher.published_version)

    def _declare(self) -> None:
        policy, s = self.cfg.policy, self.session
        self.step_sub = s.declare_subscriber(topics.step(topics.ANY), self.intake.on_sample)
        self.lost_sub = s.declare_subscriber(topics.lost(topics.ANY), self.intake.on_sample)  # one inbox: one order
        self.publisher.pub = transport.declare_publisher(s, topics.weights(policy), transport.WEIGHTS)
        self.status_watch = self.publisher.watch(s)  # one Weights in flight: the robots' Status say when it is in use
        self.queryables = [s.declare_queryable(key, self.desk.callback(kind)) for kind, key in (
            ("weights", topics.weights(policy)), ("durable", topics.durable(policy, topics.ANY)),
            ("trained", topics.trained(policy, topics.ANY)))]
        self.token = transport.declare_token(s, topics.learner_alive(policy))
        self.takeover_sub = self.labels.subscribe(s)  # every robot's takeover key: labels come from the human

    # ------------------------------------------------------------------ run
    def run(self, stop: threading.Event) -> None:
        threads = [threading.Thread(target=f, args=a, name=n, daemon=True) for f, a, n in (
            (self.intake.loop, (self._guarded,), "drain"), (self._train_loop, (), "train"),
            (self.publisher.loop, (self._stop_weights, self.desk, self._guarded), "weights"))]
        for thread in threads:
            thread.start()
        self.publisher.queue()  # random-init weights at once: a late actor gets the same version everywhere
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
        self.training.wake()
        while (self.training.ready or self.schedule.finish_owed() > 0) and threads[1].is_alive():
            time.sleep(0.05)
        self._stop_training.set()
        self.training.wake()
        threads[1].join()
        self.publisher.queue()  # the final weights, then the weights thread may go
        self._stop_weights.set()
        threads[2].join(10.0)
        self._guarded("the last checkpoint", self.checkpointer.save)
        self.write_stats()

    def close(self) -> None:
        if self.view is not None:
            self.view.close()  # writes view.png into the run folder
        for entity in (*self.queryables, self.publisher.pub, self.token, self.takeover_sub):
            entity.undeclare()
        self.status_watch.close()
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

    def _train_loop(self) -> None:
        while not self._stop_training.is_set():
            self._guarded("training", self._train_once)

    def _train_once(self) -> None:
        self.schedule.step()
        if self.checkpointer.due():
            self.checkpointer.save()

    # ------------------------------------------------------------------ settings and stats

    def settings_text(self) -> str:
        """What the model trains with (a resumed model keeps the N and CNN layout it was made with)."""
        share = self.model.policy.share_features_extractor
        return (f"device {self.model.device}, N = {self.model.batch_size}, "
                + ("one CNN shared by actor and critic" if share else "separate networks")
                + ("" if self.resume.resumed_from else f" ({training_settings(self.cfg).why})"))

    def schedule_text(self) -> str:
        """How many updates a transition gets: paced, exactly utd and why; free-running, the bound."""
        if self.cfg.paced:
            settings = training_settings(self.cfg)
            return f"paced, utd {settings.utd:g} ({settings.utd_why})"
        return f"free-running, utd_max {self.cfg.utd_max:g} (continuous, at most utd_max x transitions)"

    def report(self) -> dict[str, Any]:
        return {**self.intake.report(), **self.training.report(), **self.schedule.report(),
                **self.publisher.report(), "errors": self.errors, "queries_dropped": self.desk.dropped,
                "damaged": self.resume.damaged, "resumed_from": self.resume.resumed_from,
                "disk_trouble": self.disk.trouble, "disk_errors": self.disk.errors}

    def write_stats(self) -> None:
        """`stats.json`, rewritten every second; on a full disk or read-only folder, skipped (the state says so)."""
        try:
            checkpoint.write_json_atomic(self.run_dir / STATS, self.report())
        except OSError as exc:
            if not self.disk.failed(exc):
                raise

    # ------------------------------------------------------------------ counts the entry point and tests read
    @property
    def fed(self) -> int:
        return self.training.fed

    @property
    def made(self) -> int:
        return self.training.made

    @property
    def updates(self) -> int:
        return self.training.updates

    @property
    def published_version(self) -> int:
        return self.publisher.published_version

    @property
    def bad(self) -> int:
        return self.counts.bad


def _live_view(cfg: LearnerConfig, session: Any, run_dir: Path, version: Any) -> Any:
    """The Foxglove live view when `--view`: its own subscribers, never in the ingest path."""
    if not cfg.view:
        return None
    from pvp4real.learner.live_view import LiveView

    return LiveView(session, cfg, weights_version=version, run_dir=run_dir)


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
        log.info("learner: task %s, run folder %s, %s, first weights %s; training: %s", cfg.task, run_dir,
                 service.schedule_text(), weights_label(weights_version(service.publisher.versions.epoch, 1)),
                 service.settings_text())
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
