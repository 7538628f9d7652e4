"""`pvp4real eval`: the paper's sub-task table of a policy on the fake robot.

    pvp4real eval --policy RUN_FOLDER|policy.weights|policy.zip|expert|random|straight [--task nav|follow]
                  [--embodiment coco|go2] [--trials 20] [--json FILE] [--obs image|state] [--plot FILE]
    pvp4real eval --live --robot ID [--task follow] [--device gamepad] [--score person|world] [...]

`--live` is a scored session on a robot running a frozen policy (`teleop/eval_live.py`; `--live --help`).

A run folder of `pvp4real learner` / `pvp4real demo` evaluates its `policy.weights` (the file the actor runs),
else its `policy.zip` (the SB3 model). The task comes from the run's `checkpoint.json`, or from the policy's
input shape; `--task` is needed only for the built-in policies and must agree with a saved one. The table is
`pvp4real demo`'s (a row per sub-task, the paper's PVP4Real column). Trials are the paper's: nav's static and
dynamic sub-tasks count one trial per hazard met and run corridors until `--trials` are scored, beside the
stricter whole-corridor rate (`common.sim.evaluate`). `--json FILE` also writes {"task", "embodiment", "policy",
"scoring", "subtasks": {name: {"success_rate", "trials", "trial_unit", "reasons": {reason: count}, "episodes",
"whole_rate", ...}}}.
A policy trained on nav's privileged state (`bench learning --obs state --save-models DIR`) is recognised by its
input shape. `--plot FILE` (nav) also draws its static and dynamic trials from above: failures and two successes
beside the expert's path from the same start, and both steerings along each (`common.sim.trial_plot`).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from pvp4real.common.config import ConfigError, UserError, check_device, device_available
from pvp4real.common.sim.evaluate import EXPERT, SUBTASKS, RandomPolicy, evaluate, format_table, straight_policy
from pvp4real.common.sim.state_obs import STATE_DIM

BUILTIN = ("expert", "random", "straight")
WEIGHTS, MODEL, META = "policy.weights", "policy.zip", "checkpoint.json"


class PolicyError(UserError):
    """--policy names no file, or a file that is not a policy of pvp4real; the message says which."""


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


def policy_file(path: Path) -> Path:
    """The file to load: a run folder's policy.weights (else its policy.zip), or the file named."""
    if path.is_dir():
        for name in (WEIGHTS, MODEL):
            if (path / name).is_file():
                return path / name
        raise PolicyError(f"--policy {path}: the folder holds neither {WEIGHTS} nor {MODEL} (is it a run folder?)")
    if not path.is_file():
        raise PolicyError(f"--policy {path}: no such file (give a run folder, {WEIGHTS}, {MODEL}, or one of "
                          f"{', '.join(BUILTIN)})")
    if path.suffix not in (".weights", ".zip"):
        raise PolicyError(f"--policy {path}: expected a run folder, a .weights or a .zip file of pvp4real learner")
    return path


def _task_of_shape(shape: tuple[int, ...]) -> str:
    # RGB-D frames (84, 84, 20) or nav's privileged state vector vs follow's box vector (25,)
    return "nav" if len(shape) == 3 or shape == (STATE_DIM,) else "follow"


def obs_of_shape(shape: tuple[int, ...]) -> str:
    """What a saved policy observes: nav's privileged state vector, else the actor's frames or boxes."""
    return "state" if shape == (STATE_DIM,) else "image"


def load_weights_policy(path: Path) -> tuple[Callable[[np.ndarray], np.ndarray], str]:
    from pvp4real.common.protocol import DecodeError
    from pvp4real.learner.policy_file import load_policy as load_file

    try:
        act, spec = load_file(path)
    except (DecodeError, ValueError, KeyError, TypeError) as exc:
        raise PolicyError(f"--policy {path}: not a policy.weights file of pvp4real ({exc})") from None
    act.obs = obs_of_shape(tuple(spec["obs_shape"]))
    return act, _task_of_shape(tuple(spec["obs_shape"]))


def load_model_policy(path: Path, device: str = "cpu") -> tuple[Callable[[np.ndarray], np.ndarray], str]:
    """(policy_fn, task) of an SB3 .zip saved by the learner (deterministic actions)."""
    try:
        model = model_class().load(str(path), device=device)
    except Exception as exc:  # SB3 raises whatever its unzip/unpickle hits: all mean "not a model"
        why = " ".join(str(exc).split())[:120]
        raise PolicyError(f"--policy {path}: not a stable-baselines3 model saved by pvp4real learner "
                          f"({type(exc).__name__}: {why})") from None

    def policy_fn(obs: np.ndarray) -> np.ndarray:
        action, _ = model.predict(obs, deterministic=True)
        return np.asarray(action, np.float32).reshape(2)

    policy_fn.obs = obs_of_shape(tuple(model.observation_space.shape))  # type: ignore[attr-defined]
    return policy_fn, _task_of_shape(tuple(model.observation_space.shape))


def load_policy(path: Path, device: str = "cpu") -> Callable[[np.ndarray], np.ndarray]:
    """A `policy_fn(obs) -> action` from a run folder, policy.weights or an SB3 .zip."""
    fn, _ = load_saved(path, device)
    return fn


def load_saved(path: Path, device: str = "cpu") -> tuple[Callable[[np.ndarray], np.ndarray], str]:
    """(policy_fn, task) of a saved policy; the task from the run's checkpoint.json when there is one."""
    path = policy_file(path)
    fn, task = load_weights_policy(path) if path.suffix == ".weights" else load_model_policy(path, device)
    meta = path.parent / META
    if meta.is_file():
        with contextlib.suppress(OSError, ValueError):  # unreadable: the policy's own shape told the task
            task = json.loads(meta.read_text()).get("task", task)
    fn.__name__ = str(path)
    return fn, task


def resolve_policy(spec: str, task: str | None, seed: int, device: str) -> tuple[Any, str]:
    """(policy, task): a built-in needs `task`; a saved policy brings its own, which `task` must match."""
    if spec in BUILTIN:
        if task is None:
            raise PolicyError(f"--policy {spec}: a built-in policy needs --task nav or --task follow")
        return {"expert": EXPERT, "random": RandomPolicy(seed), "straight": straight_policy}[spec], task
    fn, saved = load_saved(Path(spec), device)
    if task is not None and task != saved:
        raise PolicyError(f"--task {task}: the policy {spec} was trained for task {saved!r} (drop --task)")
    return fn, saved


def parse_args(argv: list[str]) -> argparse.Namespace:
    from pvp4real.common.config import ArgParser

    parser = ArgParser(prog="pvp4real eval", description="the paper's sub-task table of a policy on the fake robot",
                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--policy", default=None, help=f"run folder | {WEIGHTS} | {MODEL} | {' | '.join(BUILTIN)}")
    parser.add_argument("--checkpoint", default=None, help="same as --policy PATH")
    parser.add_argument("--task", choices=tuple(SUBTASKS), default=None,
                        help="needed for a built-in policy; a saved policy's run says its own")
    parser.add_argument("--embodiment", choices=("coco", "go2"), default="coco", help="fake robot's profile")
    parser.add_argument("--trials", type=int, default=20,
                        help="trials per sub-task (the paper: 20); nav static and dynamic: hazards met")
    parser.add_argument("--subtasks", default="", help="comma-separated subset (empty: all of the task's)")
    parser.add_argument("--json", type=Path, default=None, help="also write the table's figures to this file")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random policy")
    parser.add_argument("--device", default="cpu", help="torch device for a loaded SB3 model")
    parser.add_argument("--obs", choices=("image", "state"), default=None,
                        help="nav: what the policy observes (default: a saved policy's own, else image)")
    parser.add_argument("--plot", type=Path, default=None,
                        help="nav: also draw the static and dynamic trials from above (failures, two successes, "
                             "the expert's path from the same start, both steerings) into this PNG")
    parser.add_argument("--live", action="store_true",
                        help="instead: scored trials of a robot's frozen policy, with the pad (--live --help)")
    args = parser.parse_args(argv)
    if (args.policy is None) == (args.checkpoint is None):
        parser.error("give exactly one of --policy and --checkpoint")
    if args.trials < 1:
        parser.error(f"--trials must be >= 1, got {args.trials}")
    try:
        check_device(args.device)
        device_available(args.device)
    except ConfigError as exc:
        parser.error(f"--{exc}")
    return args


def cli(argv: list[str]) -> int:
    if "--live" in argv:  # a scored session on a robot: the laptop's teleop side, not the fake robot's table
        from pvp4real.teleop.eval_live import cli as live

        return live(argv)
    args = parse_args(argv)
    spec = args.policy or args.checkpoint
    try:
        policy, task = resolve_policy(spec, args.task, args.seed, args.device)
        subtasks = [s for s in args.subtasks.split(",") if s] or None
        obs = args.obs or getattr(policy, "obs", "image")
        if args.plot is not None and task != "nav":
            raise PolicyError("--plot: draws nav's corridor; the policy is for follow")
        result = evaluate(policy, task, args.embodiment, args.trials, subtasks, name=spec, obs=obs,
                          progress=lambda line: print(line, file=sys.stderr, flush=True))
    except (PolicyError, ValueError) as exc:
        print(f"pvp4real eval: {exc}", file=sys.stderr)
        return 2
    print(format_table(result))
    if args.plot is not None:
        from pvp4real.common.sim.trial_plot import plot_policy

        plot_policy(policy, args.plot, args.trials, obs, args.embodiment, title=f"{spec} ({obs})")
        print(f"wrote {args.plot}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0
