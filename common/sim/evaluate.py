"""The paper's sub-task evaluation on the fake robot: fixed seeds, 20 trials each, success rates and end reasons.

`evaluate(policy_fn, task, embodiment, trials)` drives `policy_fn(obs) -> action` (observations exactly as the
actor stacks them) through every sub-task, or the privileged expert when `policy_fn` is `EXPERT`. Nav's static
and dynamic sub-tasks score per hazard passed (paper: "succeeds each time it passes an obstacle"); every other
sub-task scores 1 per successful episode.
"""

from __future__ import annotations

import collections
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from ..obs import FrameStack
from .envs import make_sim

SUBTASKS = {
    "nav": ("straight", "static", "dynamic", "estop"),
    "follow": ("straight", "left_curve", "right_curve", "sharp_turn", "sudden_stop"),
}
EXPERT = "expert"
EVAL_SEED_BASE = 1_000_000  # training draws its seeds elsewhere (below 2**31, from a generator)
STRAIGHT_ACTION = (0.6, 0.0)  # the expert's cruising throttle, no steering

PolicyFn = Callable[[np.ndarray], np.ndarray]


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
             progress: Callable[[str], None] | None = None, **profile_overrides: float) -> dict[str, Any]:
    """Runs every sub-task `trials` times; returns {"task", "embodiment", "policy", "subtasks": {...}}."""
    names = tuple(subtasks) if subtasks else SUBTASKS[task]
    unknown = [s for s in names if s not in SUBTASKS[task]]
    if unknown:
        raise ValueError(f"{task} sub-task {unknown[0]!r}: must be one of {SUBTASKS[task]}")
    label = name or (policy_fn if isinstance(policy_fn, str) else getattr(policy_fn, "__name__", "policy"))
    result: dict[str, Any] = {"task": task, "embodiment": embodiment, "policy": label, "subtasks": {}}
    for subtask in names:
        start = time.perf_counter()
        row = _run_subtask(policy_fn, task, embodiment, subtask, trials, profile_overrides)
        result["subtasks"][subtask] = row
        if progress is not None:
            progress(f"{task}/{subtask} ({embodiment}, {label}): success {row['success_rate']:.2f} over {trials} "
                     f"trials, {_reasons_text(row['reasons'])} [{time.perf_counter() - start:.1f} s]")
    return result


def _run_subtask(policy_fn: PolicyFn | str, task: str, embodiment: str, subtask: str, trials: int,
                 overrides: dict[str, float]) -> dict[str, Any]:
    sim = make_sim(task, embodiment, seed=eval_seed(task, subtask, 0), scenario=subtask, **overrides)
    stack = FrameStack(task)
    reasons: collections.Counter[str] = collections.Counter()
    scores, steps = [], []
    for trial in range(trials):
        obs = stack.reset(sim.reset(seed=eval_seed(task, subtask, trial)))
        if hasattr(policy_fn, "reset"):
            policy_fn.reset()
        while not sim.done:
            action = sim.expert_action() if policy_fn == EXPERT else policy_fn(obs)
            obs = stack.push(sim.step(action))
        reasons[sim.outcome] += 1
        scores.append(sim.score)
        steps.append(sim.steps)
    return {"success_rate": float(np.mean(scores)), "trials": trials, "reasons": dict(sorted(reasons.items())),
            "episodes_succeeded": reasons["success"], "mean_steps": float(np.mean(steps))}


def _reasons_text(reasons: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in reasons.items())


def format_table(result: dict[str, Any]) -> str:
    """The paper-style table: one column per sub-task, the success rate, then how the episodes ended."""
    subs = result["subtasks"]
    width = max(16, *(len(s) + 2 for s in subs))
    head = f"{result['task']} / {result['embodiment']} / policy {result['policy']}"
    lines = [head, "".join(f"{s:>{width}}" for s in ["", *subs])]
    lines.append(f"{'success rate':>{width}}" + "".join(f"{r['success_rate']:>{width}.2f}" for r in subs.values()))
    lines.append(f"{'trials':>{width}}" + "".join(f"{r['trials']:>{width}d}" for r in subs.values()))
    for reason in sorted({k for r in subs.values() for k in r["reasons"]}):
        counts = "".join(f"{r['reasons'].get(reason, 0):>{width}d}" for r in subs.values())
        lines.append(f"{'ended ' + reason:>{width}}" + counts)
    return "\n".join(lines)
