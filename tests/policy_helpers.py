"""A real policy for deploy and evaluation tests: PVP4Real trained briefly on the fake robot's follow task.

The run folder is what the learner leaves: an atomic checkpoint set behind `current`, with `policy.weights`,
`policy.zip` and `checkpoint.json` naming the task.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

TRAIN_STEPS = 300
BATCH = 32
VERSION = 7  # the weights version the saved policy carries


def train_follow_run(run_dir: Path, steps: int = TRAIN_STEPS) -> Path:
    """Trains PVP4Real with the simulated human for `steps` fake-robot steps and saves it as a run folder."""
    from pvp4real.common.policy_net import spec_hash
    from pvp4real.common.protocol import Weights
    from pvp4real.learner import PVP4Real, checkpoint
    from pvp4real.learner.baselines import make_env

    env = make_env("follow", "coco")
    model = PVP4Real("MlpPolicy", env, batch_size=BATCH, seed=0, device="cpu")
    model.learn(steps)
    env.close()
    spec, params = model.export_policy()
    weights = Weights(robot="learner", policy="default", version=VERSION, spec=spec, spec_hash=spec_hash(spec),
                      params=params)
    checkpoint.save(run_dir, model, weights, {"task": "follow", "transitions": steps, "updates": steps})
    return run_dir


def file_hash(path: Path) -> str:
    """What Status says of a saved policy: sha256 of the policy.weights file, 16 hex."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]
