"""A saved policy (`policy.weights` in a run folder) as a callable, and its evaluation on every sub-task.

The file is an encoded `Weights` message, read back through the same strict decoder and checks as weights
received by the actor (no pickle). `evaluate_policy_file` runs the fake robot's evaluation helper
(`common.sim.evaluate`) when it is there, else a plain loop over the task's evaluation scenarios.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pvp4real.common import policy_net
from pvp4real.learner.checkpoint import load_policy_weights

Policy = Callable[[np.ndarray], np.ndarray]


def load_policy(path: str | Path) -> tuple[Policy, dict[str, Any]]:
    """(obs → action, spec) of a `policy.weights` file or a run folder holding one."""
    msg = load_policy_weights(path)
    if policy_net.spec_hash(msg.spec) != msg.spec_hash:
        raise ValueError(f"{path}: spec_hash does not match its spec")
    module = policy_net.build_policy(msg.spec)
    policy_net.load_params(module, msg.params)

    def act(obs: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return module(torch.from_numpy(np.ascontiguousarray(obs)[None]))[0].numpy()

    return act, msg.spec


def evaluate_policy_file(path: str | Path, task: str, embodiment: str = "coco", trials: int = 20,
                         seed: int = 0) -> dict[str, float]:
    """Success rate per evaluation sub-task of the policy saved at `path`."""
    act, _ = load_policy(path)
    try:
        from pvp4real.common.sim.evaluate import evaluate
    except ImportError:
        return _evaluate_locally(act, task, embodiment, trials, seed)
    result = evaluate(act, task=task, embodiment=embodiment, trials=trials, seed=seed)
    return {name: float(getattr(v, "success_rate", v)) for name, v in dict(result).items()}


def _evaluate_locally(act: Policy, task: str, embodiment: str, trials: int, seed: int) -> dict[str, float]:
    from pvp4real.common.obs import FrameStack
    from pvp4real.common.sim import SCENARIOS, make_sim

    table = {}
    for scenario in (s for s in SCENARIOS[task] if s != "train"):
        sim, wins = make_sim(task, embodiment, seed=seed, scenario=scenario), 0
        for trial in range(trials):
            stack = FrameStack(task)
            obs = stack.reset(sim.reset(seed=seed * 1000 + trial))
            while sim.outcome is None:
                obs = stack.push(sim.step(act(obs)))
            wins += sim.outcome in ("success", "timeout")
        table[scenario] = wins / trials
    return table
