"""A saved policy (`policy.weights` in a run folder) as a callable, and its evaluation on every sub-task.

The file is an encoded `Weights` message, read back through the same strict decoder and checks as weights
received by the actor (no pickle). `evaluate_policy_file` runs the fake robot's evaluation helper
(`common.sim.evaluate`): fixed seeds, every sub-task.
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
                         progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """The fake robot's sub-task evaluation (`common.sim.evaluate`) of the policy saved at `path`."""
    from pvp4real.common.sim.evaluate import evaluate

    act, _ = load_policy(path)
    return evaluate(act, task, embodiment, trials, name=str(path), progress=progress)
