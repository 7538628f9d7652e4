"""The scored trials of a live evaluation session: `results.json`, rewritten atomically after every trial.

A session that is interrupted (Ctrl-C, a crash, a kill) loses at most the trial it was running: the next
start with the same results folder reads the file back and goes on from the first trial not scored. The
summary has the keys of `pvp4real eval --json` per sub-task (success_rate, trials, reasons, episodes,
episodes_succeeded, whole_rate, mean_steps), so a world-scored session on the fake robot compares with it directly.

Trials are the paper's: in nav's static and dynamic sub-tasks a trial is one hazard met (a verdict per obstacle
or person), and the corridors its trials came from give the stricter whole-corridor rate. A results.json of an
older pvp4real, which scored a whole corridor as one trial, resumes only where that meant the same (no static or
dynamic trial in it); otherwise it is refused with a line that says so.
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
from pvp4real.common.sim.evaluate import SUBTASKS, format_table, paper_column, per_hazard, scoring_note, trial_row
from pvp4real.teleop.eval_config import EvalLiveConfig

RESULTS = "results.json"
LETTERS = {"takeover": "T", "e-stop": "E"}  # a failure's letter by its reason (else F)
SETTINGS = ("task", "embodiment", "robot", "score", "trials")
FORMAT = 2  # results.json's layout: 2 counts static and dynamic per hazard (absent: one trial per corridor)


@dataclasses.dataclass
class Trial:
    """One scored trial."""

    subtask: str
    trial: int
    outcome: str  # success | failure
    reason: str  # success | failure (the person's buttons) | takeover | e-stop | the fake world's end reason
    score: float  # 1 / 0, or the fake world's sub-task score
    takeovers: int
    duration_s: float  # from the start of its corridor (episode) to the verdict
    steps: int  # control periods, likewise
    seed: int  # its corridor's episode seed
    policy_hash: str
    at: float = dataclasses.field(default_factory=time.time)  # wall clock when it was scored
    corridor: int = 0  # the run of the sub-task it was scored in (a static or dynamic one holds several trials)
    hazard: int = 0  # the hazard of that corridor it scores, in the order met (0 for one trial per corridor)
    episode_end: str = ""  # how the corridor ended when the world scored it ("" when a person did)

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
            old = data.get("format") != FORMAT  # one trial per corridor, its `trial` the corridor's number
            trials = [Trial(**({"corridor": t["trial"]} if old else {}), **t) for t in data["trials"]]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise UserError(f"--results-dir {self.path.parent}: cannot resume from {RESULTS} ({exc}): give "
                            "another --results-dir") from None
        theirs = {k: data.get("settings", {}).get(k) for k in self.settings}
        if theirs != self.settings:
            diff = next(k for k in self.settings if theirs[k] != self.settings[k])
            raise UserError(f"--results-dir {self.path.parent}: its session ran with {diff} {theirs[diff]!r}, this "
                            f"one with {self.settings[diff]!r}: use the same settings to resume, or another folder")
        if old and any(per_hazard(self.cfg.task, t.subtask) for t in trials):
            raise UserError(f"--results-dir {self.path.parent}: its {RESULTS} scored a whole corridor as one trial "
                            "(an older pvp4real); static and dynamic now score one trial per hazard met: give "
                            "another --results-dir")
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

    def next_corridor(self, subtask: str) -> int:
        """The number of the sub-task's next corridor (its seed's index): one past the last scored."""
        return 1 + max((t.corridor for t in self.trials if t.subtask == subtask), default=-1)

    def add(self, *trials: Trial) -> None:
        """Records trials (a corridor's verdicts together: one write)."""
        self.trials += trials
        self.save()

    def save(self) -> None:
        write_json_atomic(self.path, self.document())

    def document(self) -> dict[str, Any]:
        trials = [dataclasses.asdict(t) for t in self.trials]
        return {"format": FORMAT, "scoring": scoring_note(self.cfg.task), "settings": self.settings,
                "policy": self.policy, "trials": trials,
                "summary": self.summary(), "paper": paper_column(self.cfg.task, self.cfg.embodiment),
                "complete": self.next_trial() is None}

    def summary(self) -> dict[str, Any]:
        """`pvp4real eval --json`'s layout: task, embodiment, policy and a row per sub-task scored so far."""
        rows = {}
        for name in self.order:
            trials = [t for t in self.trials if t.subtask == name]
            if trials:
                rows[name] = _row(trials, "hazard" if per_hazard(self.cfg.task, name) else "episode")
        label = f"{self.policy.get('source', '?')} ({self.policy.get('hash', '?')}, frozen) on {self.cfg.robot}"
        return {"task": self.cfg.task, "embodiment": self.cfg.embodiment, "policy": label, "subtasks": rows}

    def table(self) -> str:
        """The paper's table (eval's format, the paper's figures beside), then every trial: outcome and seconds."""
        summary = self.summary()
        if not summary["subtasks"]:
            return "no trial scored yet"
        lines = [format_table(summary), "per trial (S success, F failure, T takeover, E e-stop; seconds from the start "
                 "of its corridor; | between corridors):"]
        width = max(14, *(len(s) + 2 for s in summary["subtasks"]))
        for name, row in summary["subtasks"].items():
            trials = sorted((t for t in self.trials if t.subtask == name), key=lambda t: t.trial)
            cells = _cells(trials, row["trial_unit"] == "hazard")
            lines.append(f"{name:<{width}}{cells}  (takeovers {row['takeovers']})")
        return "\n".join(lines)


def _cells(trials: list[Trial], by_hazard: bool) -> str:
    """E.g. "S 4.1  S 9.8  F 12.0  |  S 4.3" (corridors marked off where a corridor holds several trials)."""
    out = ""
    for i, t in enumerate(trials):
        if i:
            out += "  |  " if by_hazard and t.corridor != trials[i - 1].corridor else "  "
        out += f"{t.letter()} {t.duration_s:.1f}"
    return out


def _row(trials: list[Trial], unit: str) -> dict[str, Any]:
    """`pvp4real eval`'s row of these trials (`common.sim.evaluate.trial_row`), with the takeovers and durations."""
    corridors: dict[int, list[Trial]] = {}
    for t in sorted(trials, key=lambda t: t.trial):
        corridors.setdefault(t.corridor, []).append(t)
    ends: dict[str, int] = {}
    for scored in corridors.values():
        end = _corridor_end(scored)
        ends[end] = ends.get(end, 0) + 1
    row = trial_row([(t.score, t.reason) for t in trials], ends, [max(t.steps for t in c) for c in corridors.values()],
                    unit)
    return {**row, "takeovers": sum(t.takeovers for t in trials),
            "mean_duration_s": round(float(np.mean([t.duration_s for t in trials])), 2)}


def _corridor_end(trials: list[Trial]) -> str:
    """How a corridor ended: the world's end reason when it scored it, else its failed verdict's reason, else
    "success" (a person scored every hazard of it passed)."""
    if trials[-1].episode_end:
        return trials[-1].episode_end
    failed = [t.reason for t in trials if t.outcome != "success"]
    return failed[0] if failed else "success"
