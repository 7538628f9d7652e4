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

from .envs import make_sim, observer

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
    result: dict[str, Any] = {"task": task, "embodiment": embodiment, "policy": label, "subtasks": {}}
    for subtask in names:
        start = time.perf_counter()
        row = _run_subtask(policy_fn, task, embodiment, subtask, trials, look, profile_overrides, obs)
        result["subtasks"][subtask] = row
        if progress is not None:
            progress(f"{task}/{subtask} ({embodiment}, {label}): success {row['success_rate']:.2f} over {trials} "
                     f"trials, {_reasons_text(row['reasons'])} [{time.perf_counter() - start:.1f} s]")
    return result


def _run_subtask(policy_fn: PolicyFn | str, task: str, embodiment: str, subtask: str, trials: int,
                 look: str | None, overrides: dict[str, float], obs_kind: str = "image") -> dict[str, Any]:
    sim = make_sim(task, embodiment, seed=eval_seed(task, subtask, 0), scenario=subtask, look=look, **overrides)
    stack = observer(task, obs_kind, sim)
    if obs_kind == "state":
        sim.camera = False  # the policy reads the state vector: frames would be drawn for nothing
    reasons: collections.Counter[str] = collections.Counter()
    scores, steps, outcomes = [], [], []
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
        outcomes.append(sim.outcome)
    return {"success_rate": float(np.mean(scores)), "trials": trials, "reasons": dict(sorted(reasons.items())),
            "episodes_succeeded": reasons["success"], "mean_steps": float(np.mean(steps)),
            "scores": [float(x) for x in scores], "outcomes": outcomes}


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
    """The one table of `pvp4real eval` and `pvp4real demo`: a row per sub-task, its success rate, the paper's
    PVP4Real figure beside it ("-": the paper did not run it), the trials and how the episodes ended."""
    subs = result["subtasks"]
    paper = paper_column(result["task"], result["embodiment"])
    width = max(14, *(len(s) + 2 for s in subs))
    lines = [f"{result['task']} / {result['embodiment']} / policy {result['policy']}",
             f"{'sub-task':<{width}}{'success':>8}{'paper':>7}{'trials':>8}  how the episodes ended"]
    for name, row in subs.items():
        ref = f"{paper[name]:.2f}" if name in paper else "-"
        lines.append(f"{name:<{width}}{row['success_rate']:>8.2f}{ref:>7}{row['trials']:>8d}  "
                     f"{_reasons_text(row['reasons'])}")
    return "\n".join(lines)
