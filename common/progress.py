"""Live status for a process started by hand: one line every few seconds, and a summary at exit.

`Ticker(every_s, line, log, summary)` runs `line()` on a daemon thread every `every_s` seconds and logs
what it returns (nothing when it returns ""); `close()` stops it and logs `summary()` once. The line
builders below turn a process's counters into plain words; they take plain dicts so each process can
hand over what it has (missing keys are left out of the line, never guessed).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

from pvp4real.common.protocol import weights_label

EVERY_S = 5.0


class Ticker:
    """Logs `line()` every `every_s` seconds (a daemon thread); `close()` logs `summary()` once."""

    def __init__(self, every_s: float, line: Callable[[], str], log: logging.Logger,
                 summary: Callable[[], str] | None = None) -> None:
        self.every_s, self.line, self.log, self.summary = every_s, line, log, summary
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="progress", daemon=True)
        self._closed = False

    def start(self) -> Ticker:
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(self.every_s):
            self._emit(self.line)

    def _emit(self, make: Callable[[], str]) -> None:
        try:
            text = make()
        except Exception:  # a progress line must never take the process down
            self.log.exception("progress line failed")
            return
        if text:
            self.log.info("%s", text)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        if self.summary is not None:
            self._emit(self.summary)


class Rate:
    """Events per second between two readings of a counter."""

    def __init__(self) -> None:
        self.last: tuple[float, float] | None = None

    def __call__(self, count: float, now: float | None = None) -> float | None:
        """The rate since the previous call (None on the first)."""
        now = time.monotonic() if now is None else now
        last, self.last = self.last, (now, count)
        if last is None or now <= last[0]:
            return None
        return (count - last[1]) / (now - last[0])


def per_s(rate: float | None) -> str:
    return "" if rate is None else f" ({rate:.1f}/s)"


def count(value: Any) -> int:
    """A counter that may be a number or a {reason: count} mapping."""
    return int(sum(value.values())) if isinstance(value, Mapping) else int(value or 0)


def pct(x: float) -> str:
    return f"{100 * x:.0f}%"


def alive_text(name: str, alive: bool | None) -> str:
    return "" if alive is None else f"{name} {'alive' if alive else 'NONE'}"


def actor_line(status: Any, report: Mapping[str, Any], learner_alive: bool | None, teleop_alive: bool | None,
               steps_per_s: float | None, weights_age_s: float | None = None) -> str:
    """steps (and their rate), mode, takeover rate, weights version and how long since it changed (the lag,
    on this machine's clock only), the learner and teleop links."""
    if status is None:
        return "actor: no tick yet"
    paused = status.reason.startswith("paced:")  # a paced fake robot whose world waits (actor/pace.py)
    mode = f"{status.mode} ({status.reason})" if (status.mode == "stopped" or paused) and status.reason else status.mode
    initial = status.weights_version < 0
    version = "weights: initial (random)" if initial else f"weights {weights_label(status.weights_version)}"
    age = f", new {weights_age_s:.0f} s ago" if weights_age_s is not None and status.weights_version >= 0 else ""
    if status.frozen:  # a saved policy kept whatever arrives: its file's hash says which
        version, age = f"weights frozen {status.policy_hash}", ""
    parts = [f"step {status.steps}{per_s(steps_per_s)}", mode, f"takeover {pct(status.takeover_rate)}",
             version + age, alive_text("learner", learner_alive), alive_text("teleop", teleop_alive)]
    if report.get("spool_pending"):
        parts.append(f"{report['spool_pending']} Steps spooled")
    if report.get("weights_rejected"):
        parts.append(f"{report['weights_rejected']} weights refused")
    pace = report.get("pace") or {}
    if pace:
        parts.append(f"paced: waited {pace.get('wait_s', 0.0):.0f} s" +
                     (f", human late x{pace['human_late']}" if pace.get("human_late") else ""))
    return " | ".join(p for p in parts if p)


def actor_summary(report: Mapping[str, Any]) -> str:
    episodes = report.get("episodes") or []
    bad = count(report.get("bad_messages"))
    return (f"actor summary: {report.get('steps', 0)} steps in {len(episodes)} episodes, "
            f"{report.get('engages', 0)} takeovers, {report.get('stops', 0)} safety stops, weights "
            f"{weights_label(report.get('weights_version', -1))} ({report.get('weights_accepted', 0)} accepted, "
            f"{report.get('weights_rejected', 0)} refused), {report.get('spool_pending', 0)} Steps left in the "
            f"spool, {bad} bad messages dropped")


def learner_line(report: Mapping[str, Any], updates_per_s: float | None, device: str) -> str:
    """Per robot transitions, takeover rate and weights lag (when the report has `robots`), updates/s, buffers,
    weights."""
    robots = report.get("robots") or {}
    per_robot = ", ".join(f"{rid} {r.get('transitions', 0)} transitions, takeover {pct(r.get('takeover_rate', 0.0))}"
                          + (f", weights lag {r['weights_lag_steps']} steps" if "weights_lag_steps" in r else "")
                          for rid, r in sorted(robots.items()))
    buffers = report.get("buffers") or {}
    parts = [per_robot or f"{report.get('transitions', 0)} transitions, takeover "
                          f"{pct(report.get('takeover_rate_recent', 0.0))}",
             f"{report.get('updates', 0)} updates{per_s(updates_per_s)}",
             ", ".join(f"{name} {size}" for name, size in buffers.items()),
             f"weights {weights_label(report.get('weights_version', -1))}", f"device {device}"]
    if report.get("gaps"):
        parts.append(f"{report['gaps']} gaps")
    return " | ".join(p for p in parts if p)


def learner_summary(report: Mapping[str, Any], run_dir: Any) -> str:
    return (f"learner summary: {report.get('transitions', 0)} transitions from {report.get('steps', 0)} Steps, "
            f"{report.get('updates', 0)} updates, weights {weights_label(report.get('weights_version', -1))}, "
            f"{report.get('gaps', 0)} gaps, {count(report.get('bad_messages'))} bad messages; run folder {run_dir}")
