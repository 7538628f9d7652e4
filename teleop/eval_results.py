"""The scored trials of a live evaluation session: `results.json`, rewritten atomically after every trial.

A session that is interrupted (Ctrl-C, a crash, a kill) loses at most the trial it was running: the next
start with the same results folder reads the file back and goes on from the first trial not scored. The
summary has the keys of `pvp4real eval --json` per sub-task (success_rate, trials, reasons,
episodes_succeeded, mean_steps), so a world-scored session on the fake robot compares with it directly.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from pvp4real.common.config import UserError
from pvp4real.common.files import write_json_atomic
from pvp4real.common.sim.evaluate import SUBTASKS, format_table, paper_column
from pvp4real.teleop.eval_config import EvalLiveConfig

RESULTS = "results.json"
LETTERS = {"takeover": "T", "e-stop": "E"}  # a failure's letter by its reason (else F)
SETTINGS = ("task", "embodiment", "robot", "score", "trials")


@dataclasses.dataclass
class Trial:
    """One scored trial."""

    subtask: str
    trial: int
    outcome: str  # success | failure
    reason: str  # success | failure (the person's buttons) | takeover | e-stop | the fake world's end reason
    score: float  # 1 / 0, or the fake world's sub-task score
    takeovers: int
    duration_s: float
    steps: int
    seed: int
    policy_hash: str
    at: float = dataclasses.field(default_factory=time.time)  # wall clock when it was scored

    def letter(self) -> str:
        if self.outcome == "success":
            return "S"
        return LETTERS.get(self.reason, "F")


class Results:
    """Every scored trial of one session's settings, and the order of the trials still to run."""

    def __init__(self, cfg: EvalLiveConfig, folder: Path) -> None:
        self.cfg, self.path = cfg, folder / RESULTS
        self.order = list(cfg.subtasks) or list(SUBTASKS[cfg.task])
        self.settings = {k: getattr(cfg, k) for k in SETTINGS} | {"subtasks": self.order}
        self.policy: dict[str, str] = {}
        self.trials: list[Trial] = []
        if self.path.is_file():
            self._load()

    def _load(self) -> None:
        try:
            data = json.loads(self.path.read_text())
            trials = [Trial(**t) for t in data["trials"]]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise UserError(f"--results-dir {self.path.parent}: cannot resume from {RESULTS} ({exc}): give "
                            "another --results-dir") from None
        theirs = {k: data.get("settings", {}).get(k) for k in self.settings}
        if theirs != self.settings:
            diff = next(k for k in self.settings if theirs[k] != self.settings[k])
            raise UserError(f"--results-dir {self.path.parent}: its session ran with {diff} {theirs[diff]!r}, this "
                            f"one with {self.settings[diff]!r}: use the same settings to resume, or another folder")
        self.policy, self.trials = data.get("policy", {}), trials

    @property
    def resumed(self) -> int:
        return len(self.trials)

    def check_policy(self, source: str, digest: str) -> None:
        """The robot must run the policy the trials so far scored (a resumed session), then it is recorded."""
        if self.trials and self.policy.get("hash") not in ("", None, digest):
            raise UserError(f"--results-dir {self.path.parent}: its trials scored policy {self.policy['hash']}, the "
                            f"robot runs {digest}: restart the actor with that policy, or use another folder")
        self.policy = {"source": source, "hash": digest}

    def next_trial(self) -> tuple[str, int] | None:
        done = {(t.subtask, t.trial) for t in self.trials}
        return next(((s, i) for s in self.order for i in range(self.cfg.trials) if (s, i) not in done), None)

    def add(self, trial: Trial) -> None:
        self.trials.append(trial)
        self.save()

    def save(self) -> None:
        write_json_atomic(self.path, self.document())

    def document(self) -> dict[str, Any]:
        trials = [dataclasses.asdict(t) for t in self.trials]
        return {"settings": self.settings, "policy": self.policy, "trials": trials,
                "summary": self.summary(), "paper": paper_column(self.cfg.task, self.cfg.embodiment),
                "complete": self.next_trial() is None}

    def summary(self) -> dict[str, Any]:
        """`pvp4real eval --json`'s layout: task, embodiment, policy and a row per sub-task scored so far."""
        rows = {}
        for name in self.order:
            trials = [t for t in self.trials if t.subtask == name]
            if trials:
                rows[name] = _row(trials)
        label = f"{self.policy.get('source', '?')} ({self.policy.get('hash', '?')}, frozen) on {self.cfg.robot}"
        return {"task": self.cfg.task, "embodiment": self.cfg.embodiment, "policy": label, "subtasks": rows}

    def table(self) -> str:
        """The paper's table (eval's format, the paper's figures beside), then every trial: outcome and seconds."""
        summary = self.summary()
        if not summary["subtasks"]:
            return "no trial scored yet"
        lines = [format_table(summary), "per trial (S success, F failure, T takeover, E e-stop; seconds):"]
        width = max(14, *(len(s) + 2 for s in summary["subtasks"]))
        for name, row in summary["subtasks"].items():
            trials = sorted((t for t in self.trials if t.subtask == name), key=lambda t: t.trial)
            cells = "  ".join(f"{t.letter()} {t.duration_s:.1f}" for t in trials)
            lines.append(f"{name:<{width}}{cells}  (takeovers {row['takeovers']})")
        return "\n".join(lines)


def _row(trials: list[Trial]) -> dict[str, Any]:
    reasons: dict[str, int] = {}
    for t in trials:
        reasons[t.reason] = reasons.get(t.reason, 0) + 1
    return {"success_rate": float(np.mean([t.score for t in trials])), "trials": len(trials),
            "reasons": dict(sorted(reasons.items())), "episodes_succeeded": sum(t.outcome == "success" for t in trials),
            "mean_steps": float(np.mean([t.steps for t in trials])), "takeovers": sum(t.takeovers for t in trials),
            "mean_duration_s": round(float(np.mean([t.duration_s for t in trials])), 2)}
