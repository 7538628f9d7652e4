"""The paper's sub-task evaluation on the fake robot: fixed seeds, 20 trials each, success rates and end reasons.

`evaluate(policy_fn, task, embodiment, trials)` drives `policy_fn(obs) -> action` (observations exactly as the
actor stacks them) through every sub-task, or the privileged expert when `policy_fn` is `EXPERT`. Trials are the
paper's: in nav's static and dynamic sub-tasks a trial is one hazard met (the paper: "We place static obstacles at
an interval of 5 m along the path, and the robot succeeds each time it passes an obstacle without collision"),
so a sub-task runs corridors until `trials` hazards are scored; every other sub-task scores one trial per
episode. Beside it, each nav row has the stricter whole-corridor score: the fraction of its corridors that
reached the end, every hazard passed in a row.
"""

from __future__ import annotations

import collections
import textwrap
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from .envs import make_sim, observer

SUBTASKS = {
    "nav": ("straight", "static", "dynamic", "estop"),
    "follow": ("straight", "left_curve", "right_curve", "sharp_turn", "sudden_stop"),
}
EXPERT = "expert"
EVAL_SEED_BASE = 1_000_000  # training draws its seeds elsewhere (below 2**31, from a generator)
STRAIGHT_ACTION = (0.6, 0.0)  # the expert's cruising throttle, no steering
PER_HAZARD = {"nav": ("static", "dynamic")}  # sub-tasks whose trial is one hazard met, not one episode
PAPER_TRIAL = ("We place static obstacles at an interval of 5 m along the path, and the robot succeeds each time "
               "it passes an obstacle without collision")

PolicyFn = Callable[[np.ndarray], np.ndarray]


def per_hazard(task: str, subtask: str) -> bool:
    """True when a trial of the sub-task is one hazard met (nav static, dynamic); else one episode."""
    return subtask in PER_HAZARD.get(task, ())


def scoring_note(task: str) -> list[str]:
    """How the task's trials are counted, in the paper's words: the table's footnote (a paragraph each) and
    `"scoring"` in its JSON."""
    if task not in PER_HAZARD:
        return ["trials: one per episode, a success when the episode succeeds."]
    subtasks = " and ".join(PER_HAZARD[task])
    return [f'trials, as the paper\'s: {subtasks} count one trial per hazard met, "{PAPER_TRIAL}"; a collision or '
            "a stall is that hazard's failure and ends the corridor, whose hazards not reached are no trial, so the "
            "number of corridors varies; the other sub-tasks count one trial per corridor.",
            "corridor: the stricter whole-corridor score, the fraction of the corridors run that reached the end "
            "with every hazard passed in a row."]


def eval_seed(task: str, subtask: str, trial: int) -> int:
    """The fixed seed of one trial of one sub-task."""
    return EVAL_SEED_BASE + 100_000 * tuple(SUBTASKS).index(task) + 10_000 * SUBTASKS[task].index(subtask) + trial


class RandomPolicy:
    """Uniform actions in [-1, 1]², reseeded per episode so a table is reproducible."""

    def __init__(self, seed: int = 0) -> None:
        self.seed = seed
        self.episodes = 0
        self.rng = np.random.default_rng(seed)

    def reset(self) -> None:
        self.rng = np.random.default_rng([self.seed, self.episodes])
        self.episodes += 1

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, 2).astype(np.float32)


def straight_policy(obs: np.ndarray) -> np.ndarray:
    """Drives straight ahead at cruising speed, whatever it sees."""
    return np.array(STRAIGHT_ACTION, np.float32)


def evaluate(policy_fn: PolicyFn | str, task: str, embodiment: str = "coco", trials: int = 20,
             subtasks: Sequence[str] | None = None, name: str | None = None,
             progress: Callable[[str], None] | None = None, look: str | None = None, obs: str = "image",
             **profile_overrides: float) -> dict[str, Any]:
    """Runs every sub-task `trials` times; returns {"task", "embodiment", "policy", "subtasks": {...}}; `look`:
    the nav corridor's appearance (`make_sim`); `obs`: what `policy_fn` observes, "image" (the actor's frame
    stack) or "state" (nav's privileged state, `state_obs.privileged_obs`)."""
    names = tuple(subtasks) if subtasks else SUBTASKS[task]
    unknown = [s for s in names if s not in SUBTASKS[task]]
    if unknown:
        raise ValueError(f"{task} sub-task {unknown[0]!r}: must be one of {SUBTASKS[task]}")
    label = name or (policy_fn if isinstance(policy_fn, str) else getattr(policy_fn, "__name__", "policy"))
    result: dict[str, Any] = {"task": task, "embodiment": embodiment, "policy": label, "scoring": scoring_note(task),
                              "subtasks": {}}
    for subtask in names:
        start = time.perf_counter()
        row = _run_subtask(policy_fn, task, embodiment, subtask, trials, look, profile_overrides, obs)
        result["subtasks"][subtask] = row
        if progress is not None:
            unit = f" (hazards met, in {row['episodes']} corridors)" if row["trial_unit"] == "hazard" else ""
            progress(f"{task}/{subtask} ({embodiment}, {label}): success {row['success_rate']:.2f} over {trials} "
                     f"trials{unit}, {_reasons_text(row['reasons'])} [{time.perf_counter() - start:.1f} s]")
    return result


def _run_subtask(policy_fn: PolicyFn | str, task: str, embodiment: str, subtask: str, trials: int,
                 look: str | None, overrides: dict[str, float], obs_kind: str = "image") -> dict[str, Any]:
    """Episodes (corridors) with the sub-task's seeds, in order, until `trials` trials are scored; a corridor's
    verdicts past that number are left out (its end still counts in the episodes' figures)."""
    sim = make_sim(task, embodiment, seed=eval_seed(task, subtask, 0), scenario=subtask, look=look, **overrides)
    stack = observer(task, obs_kind, sim)
    if obs_kind == "state":
        sim.camera = False  # the policy reads the state vector: frames would be drawn for nothing
    by_hazard = per_hazard(task, subtask)
    verdicts: list[tuple[float, str]] = []  # (score, how it ended) of each trial
    ends: collections.Counter[str] = collections.Counter()
    steps, outcomes, scores = [], [], []  # per episode, as `trial_plot.replay` replays them
    while len(verdicts) < trials:
        obs = stack.reset(sim.reset(seed=eval_seed(task, subtask, len(steps))))
        if hasattr(policy_fn, "reset"):
            policy_fn.reset()
        while not sim.done:
            action = sim.expert_action() if policy_fn == EXPERT else policy_fn(obs)
            obs = stack.push(sim.step(action))
        ends[sim.outcome] += 1
        steps.append(sim.steps)
        outcomes.append(sim.outcome)
        scores.append(float(sim.score))
        verdicts += [(float(v == "success"), v) for v in sim.hazard_verdicts()] if by_hazard else \
            [(sim.score, sim.outcome)]
    row = trial_row(verdicts[:trials], ends, steps, "hazard" if by_hazard else "episode")
    return {**row, "outcomes": outcomes, "scores": scores}


def trial_row(verdicts: list[tuple[float, str]], ends: dict[str, int], steps: list[int],
              unit: str) -> dict[str, Any]:
    """A sub-task's row from its trials' (score, reason) and its episodes' end reasons and lengths: the
    per-trial success rate, how the trials ended, and the whole-corridor (whole-episode) rate beside it."""
    reasons = collections.Counter(reason for _, reason in verdicts)
    episodes = len(steps)
    return {"success_rate": float(np.mean([score for score, _ in verdicts])), "trials": len(verdicts),
            "trial_unit": unit, "reasons": dict(sorted(reasons.items())),
            "episodes": episodes, "episode_reasons": dict(sorted(ends.items())),
            "episodes_succeeded": int(ends.get("success", 0)),
            "whole_rate": float(ends.get("success", 0) / episodes) if episodes else 0.0,
            "mean_steps": float(np.mean(steps)) if steps else 0.0}


def _reasons_text(reasons: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in reasons.items())


PAPER_PVP4REAL = {  # the paper's real-robot PVP4Real success rates after about 2,000 steps (docs/tasks.md)
    ("nav", "coco"): {"straight": 1.00, "static": 0.85, "dynamic": 0.90, "estop": 1.00},
    ("nav", "go2"): {"straight": 1.00, "static": 0.85, "dynamic": 0.90, "estop": 1.00},
    ("follow", "coco"): {"straight": 1.00, "left_curve": 0.80, "right_curve": 1.00, "sudden_stop": 0.85},
    ("follow", "go2"): {"straight": 1.00, "left_curve": 1.00, "right_curve": 1.00, "sharp_turn": 1.00,
                        "sudden_stop": 1.00},
}


def paper_column(task: str, embodiment: str) -> dict[str, float]:
    """The paper's PVP4Real success rate per sub-task (a sub-task the paper did not run is absent)."""
    return PAPER_PVP4REAL.get((task, embodiment), {})


def format_table(result: dict[str, Any]) -> str:
    """The one table of `pvp4real eval` and `pvp4real demo`: a row per sub-task, its per-trial success rate, the
    paper's PVP4Real figure beside it ("-": the paper did not run it), the trials and how they ended; for nav
    also the stricter whole-corridor score and the corridors run, and a footnote on how trials are counted."""
    subs = result["subtasks"]
    paper = paper_column(result["task"], result["embodiment"])
    corridors = result["task"] in PER_HAZARD
    width = max(14, *(len(s) + 2 for s in subs))
    extra = f"{'corridor':>10}{'corridors':>11}  how the trials ended" if corridors else "  how the episodes ended"
    lines = [f"{result['task']} / {result['embodiment']} / policy {result['policy']}",
             f"{'sub-task':<{width}}{'success':>8}{'paper':>7}{'trials':>8}{extra}"]
    for name, row in subs.items():
        ref = f"{paper[name]:.2f}" if name in paper else "-"
        whole = _whole_cells(row) if corridors else ""
        lines.append(f"{name:<{width}}{row['success_rate']:>8.2f}{ref:>7}{row['trials']:>8d}{whole}  "
                     f"{_reasons_text(row['reasons'])}")
    if corridors:  # a trial is an episode elsewhere: nothing to explain
        lines += [textwrap.fill(note, 116, subsequent_indent="  ") for note in scoring_note(result["task"])]
    return "\n".join(lines)


def _whole_cells(row: dict[str, Any]) -> str:
    """The whole-corridor rate and the corridors run ("-": a row without them, e.g. from an older file)."""
    if "whole_rate" not in row:
        return f"{'-':>10}{'-':>11}"
    return f"{row['whole_rate']:>10.2f}{row['episodes']:>11d}"
