"""`pvp4real eval`: the paper's sub-task table of a policy on the fake robot.

    pvp4real eval --task nav|follow [--embodiment coco|go2] --policy expert|random|straight|PATH --trials 20
                  [--json FILE]

PATH is a stable-baselines3 .zip saved by the learner (PVP4Real, or any TD3-compatible model). The table is
printed; `--json FILE` also writes {"task", "embodiment", "policy", "subtasks": {name: {"success_rate",
"trials", "reasons": {reason: count}, ...}}}.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from pvp4real.common.sim.evaluate import EXPERT, SUBTASKS, RandomPolicy, evaluate, format_table, straight_policy

BUILTIN = ("expert", "random", "straight")


def model_class() -> Any:
    """The SB3 class that loads the learner's checkpoints: PVP4Real once it exists, TD3 until then."""
    try:
        from pvp4real.learner.algorithm import PVP4Real
    except ModuleNotFoundError as exc:
        if exc.name not in ("pvp4real.learner.algorithm",):
            raise
        from stable_baselines3 import TD3

        return TD3
    return PVP4Real


def load_policy(path: Path, device: str = "cpu"):
    """A `policy_fn(obs) -> action` from an SB3 .zip (deterministic actions), or a run folder's policy.zip."""
    if path.is_dir():  # a run folder of `pvp4real learner` / `pvp4real demo`
        path = path / "policy.zip"
    if not path.is_file():
        raise FileNotFoundError(f"--policy {path}: no such file (or use one of {', '.join(BUILTIN)})")
    model = model_class().load(str(path), device=device)

    def policy_fn(obs: np.ndarray) -> np.ndarray:
        action, _ = model.predict(obs, deterministic=True)
        return np.asarray(action, np.float32).reshape(2)

    policy_fn.__name__ = path.name
    return policy_fn


def resolve_policy(spec: str, seed: int, device: str):
    if spec == "expert":
        return EXPERT
    if spec == "random":
        return RandomPolicy(seed)
    if spec == "straight":
        return straight_policy
    return load_policy(Path(spec), device)


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="pvp4real eval", description="the paper's sub-task table on the fake robot")
    parser.add_argument("--task", choices=tuple(SUBTASKS), required=True)
    parser.add_argument("--embodiment", choices=("coco", "go2"), default="coco")
    parser.add_argument("--policy", default=None, help=f"{' | '.join(BUILTIN)} | PATH to an SB3 .zip")
    parser.add_argument("--checkpoint", default=None, help="same as --policy PATH")
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--subtasks", default="", help="comma-separated subset (default: all of the task's)")
    parser.add_argument("--json", type=Path, default=None, help="write the table's figures to this file")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random policy")
    parser.add_argument("--device", default="cpu", help="torch device for a loaded model")
    args = parser.parse_args(argv)
    if (args.policy is None) == (args.checkpoint is None):
        parser.error("give exactly one of --policy and --checkpoint")
    if args.trials < 1:
        parser.error("--trials must be >= 1")
    return args


def cli(argv: list[str]) -> int:
    args = parse_args(argv)
    spec = args.policy or args.checkpoint
    try:
        policy = resolve_policy(spec, args.seed, args.device)
        subtasks = [s for s in args.subtasks.split(",") if s] or None
        result = evaluate(policy, args.task, args.embodiment, args.trials, subtasks, name=Path(spec).name,
                          progress=lambda line: print(line, file=sys.stderr, flush=True))
    except (FileNotFoundError, ValueError) as exc:
        print(f"pvp4real eval: {exc}", file=sys.stderr)
        return 2
    print(format_table(result))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0
