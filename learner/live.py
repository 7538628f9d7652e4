"""The learner's live status for a person at its terminal, and its run folder's curves and results.

`LearnerProgress(service, cfg, run_dir, log).start()` logs one line every few seconds (transitions and
takeover rate, per robot when the report has them; updates/s; buffer sizes; weights version; device) and
rewrites `curves.png` and `results.json` in the run folder every `files_every_s` and at `close()`, as the
demo does, so a run started by hand leaves the same pictures and figures.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

from pvp4real.common import progress
from pvp4real.common.config import resolve_device
from pvp4real.common.files import write_atomic, write_json_atomic
from pvp4real.common.reach import ReachWatch
from pvp4real.common.recording import record_files
from pvp4real.learner.config import LearnerConfig

FILES_EVERY_S = 60.0


def write_run_files(run_dir: Path, cfg: LearnerConfig, report: dict[str, Any]) -> None:
    """`curves.png` (takeover rate, training success) from the run's MCAP records, and `results.json`."""
    from pvp4real.learner.curves import curves_from_records, plot

    curves = curves_from_records(record_files(run_dir))  # a record being written reads up to its last message
    title = f"PVP4Real learner: {cfg.task}, policy {cfg.policy}, {len(curves.takeover)} steps"
    write_atomic(run_dir / "curves.png", lambda f: plot(curves, f, title))
    results = {"task": cfg.task, "variant": cfg.variant, "policy": cfg.policy, "written": time.time(),
               "training": {"transitions": report.get("transitions"), "updates": report.get("updates"),
                            "gaps": report.get("gaps"), "duplicates": report.get("duplicates"),
                            "episodes": len(curves.episode_success),
                            "takeover_rate_overall": round(curves.takeover_rate(len(curves.takeover)), 3),
                            "takeover_rate_last_500": round(curves.takeover_rate(500), 3),
                            "weights_version": report.get("weights_version")}}
    write_json_atomic(run_dir / "results.json", results)


class LearnerProgress:
    """A progress line every `every_s`; curves.png and results.json every `files_every_s` and at close."""

    def __init__(self, service: Any, cfg: LearnerConfig, run_dir: Path, log: logging.Logger,
                 every_s: float = progress.EVERY_S, files_every_s: float = FILES_EVERY_S) -> None:
        self.service, self.cfg, self.run_dir, self.log = service, cfg, run_dir, log
        self.device = resolve_device(cfg.device)
        self.rate = progress.Rate()
        self.files_every_s = files_every_s
        self.next_files = time.monotonic() + files_every_s
        self.ticker = progress.Ticker(every_s, self.line, log, self.summary)
        session = getattr(service, "session", None)
        self.reach = ReachWatch(session, cfg, log) if session is not None else None

    def start(self) -> LearnerProgress:
        self.ticker.start()
        if self.reach is not None:
            self.reach.start()  # a peer learner pointed at nothing says so
        return self

    def line(self) -> str:
        report = self.service.report()
        if time.monotonic() >= self.next_files:
            self.next_files = time.monotonic() + self.files_every_s
            self._write_files(report)
        return progress.learner_line(report, self.rate(report.get("updates", 0)), self.device)

    def _write_files(self, report: dict[str, Any]) -> None:
        try:
            write_run_files(self.run_dir, self.cfg, report)
        except Exception:  # the pictures must never stop the training
            self.log.exception("writing curves.png / results.json failed")

    def summary(self) -> str:
        report = self.service.report()
        self._write_files(report)
        return progress.learner_summary(report, self.run_dir)

    def close(self) -> None:
        if self.reach is not None:
            self.reach.close()
        self.ticker.close()
