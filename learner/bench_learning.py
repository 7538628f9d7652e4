"""`pvp4real bench learning`: learning with the simulated human on the fake robot, the paper's way (design §10).

For each seed: PVP4Real, PVP (λ_BC = 0) and the online `bc` variant (HG-DAgger-like) learn for `--steps`
env steps with the simulated human taking over, from scratch, no reward; the paper's BC baseline gets
the same number of steps of the expert driving alone, then MSE training offline (`--bc-epochs`; the
paper used 5,000). Each final policy, as exported to the robot (`common.policy_net`), is evaluated on
every sub-task (`--trials` each). Prints the paper-style table, the takeover rates, the design §10
checks, and writes the figures (`--json`) and a PNG of the takeover-rate and success curves.

`--obs state` trains and evaluates every method on nav's privileged state vector (`common.sim.state_obs`, a
256-256 MLP) instead of the camera's frames: an upper bound that tells perception from the task
(docs/benchmarks.md). `--look` picks the corridor's appearance; `--augment` trains every learned method (not TD3) on
randomly shifted images (DrQ's random shift, `learner.augment`).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback

from pvp4real.common.config import UserError, resolve_device
from pvp4real.common.policy_net import build_policy, load_params
from pvp4real.common.sim.envs import OBS_KINDS
from pvp4real.common.sim.evaluate import SUBTASKS, evaluate
from pvp4real.common.sim.nav_world import LOOKS
from pvp4real.learner.algorithm import PVP4Real
from pvp4real.learner.baselines import collect_expert, make_env, offline_bc, reward_td3
from pvp4real.learner.networks import policy_spec
from pvp4real.learner.settings import choose

ONLINE = ("pvp4real", "pvp", "bc")
METHODS = (*ONLINE, "bc_offline", "td3")
DEFAULT_METHODS = ("pvp4real", "pvp", "bc", "bc_offline")
LABELS = {"pvp4real": "PVP4Real", "pvp": "PVP", "bc": "BC online (HG-DAgger-like)",
          "bc_offline": "BC offline (expert data)", "td3": "TD3 (task reward)"}
# design §6: the paper's real-robot success rates after 2,000 steps (following: no sharp turn on coco)
PAPER = {
    ("follow", "coco"): {"BC": {"straight": 1.0, "left_curve": 0.6, "right_curve": 0.6, "sudden_stop": 0.45},
                         "PVP4Real": {"straight": 1.0, "left_curve": 0.8, "right_curve": 1.0, "sudden_stop": 0.85}},
    ("follow", "go2"): {"BC": {"straight": 0.8, "left_curve": 0.6, "right_curve": 1.0, "sharp_turn": 0.0,
                               "sudden_stop": 0.8},
                        "PVP4Real": dict.fromkeys(SUBTASKS["follow"], 1.0)},
    ("nav", "coco"): {"BC": {"straight": 0.25, "static": 0.5, "dynamic": 0.45, "estop": 0.6},
                      "PVP4Real": {"straight": 1.0, "static": 0.85, "dynamic": 0.9, "estop": 1.0}},
}
TAKEOVER_TARGET = 0.15  # design §10: over the last 500 steps
PAPER_BC_EPOCHS = 5000
CPU_CNN_BC_EPOCHS = 200  # about 1 s an epoch of 2,000 RGB-D stacks at batch 256 on a 2-core CPU


@dataclass
class RunResult:
    method: str
    seed: int
    final: dict[str, float]
    eval_detail: dict[str, Any]
    takeovers: list[int] = field(default_factory=list)
    curve: list[tuple[int, float]] = field(default_factory=list)
    train_episodes: dict[str, int] = field(default_factory=dict)
    wall_s: float = 0.0


def exported_policy(model: BaseAlgorithm) -> Callable[[np.ndarray], np.ndarray]:
    """The policy exactly as the robot would run it: spec + float32 arrays into the plain-torch net."""
    if isinstance(model, PVP4Real):
        spec, params = model.export_policy()
    else:  # the TD3 baseline: same networks, same export
        spec = policy_spec(model.actor, model.observation_space, 2)
        state = model.actor.state_dict()
        params = {k: state[k].detach().cpu().numpy().astype(np.float32) for k in build_policy(spec).state_dict()}
    net = build_policy(spec)
    load_params(net, params)

    def act(obs: np.ndarray) -> np.ndarray:
        with th.inference_mode():
            return net(th.as_tensor(obs[None])).numpy()[0]

    return act


def evaluate_model(model: BaseAlgorithm, task: str, embodiment: str, trials: int, **options: Any) -> dict[str, Any]:
    """Every sub-task's row of the exported policy; `options`: `evaluate`'s `obs` and `look`."""
    return evaluate(exported_policy(model), task, embodiment, trials, **options)["subtasks"]


def sim_options(args: argparse.Namespace) -> dict[str, Any]:
    """What the policy observes and how the corridor looks, the same in training, expert data and evaluation."""
    return {"obs": args.obs, "look": args.look}


class Recorder(BaseCallback):
    """Per-step takeover flags, training-episode ends, periodic evaluation and a status line."""

    def __init__(self, label: str, task: str, embodiment: str, eval_every: int, curve_trials: int,
                 total: int, human: bool = True, options: dict[str, Any] | None = None) -> None:
        super().__init__()
        self.human, self.options = human, options or {}
        self.label, self.task, self.embodiment = label, task, embodiment
        self.eval_every, self.curve_trials, self.total = eval_every, curve_trials, total
        self.takeovers: list[int] = []
        self.curve: list[tuple[int, float]] = []
        self.ends: dict[str, int] = {}
        self.start = time.perf_counter()

    def _on_step(self) -> bool:
        info = self.locals["infos"][0]
        if self.human:
            self.takeovers.append(int(bool(info.get("takeover", False))))
        if "reason" in info:
            self.ends[info["reason"]] = self.ends.get(info["reason"], 0) + 1
        step = self.num_timesteps
        if self.eval_every and step % self.eval_every == 0 and step < self.total:
            rows = evaluate_model(self.model, self.task, self.embodiment, self.curve_trials, **self.options)
            self.curve.append((step, float(np.mean([r["success_rate"] for r in rows.values()]))))
        if step % 250 == 0:
            recent = f"{np.mean(self.takeovers[-250:]):.2f}" if self.takeovers else "n/a"
            ups = self.model.logger.name_to_value.get("train/updates_per_s", float("nan"))
            print(f"  [{self.label}] step {step}/{self.total}: takeover rate (last 250) {recent}, "
                  f"{ups:.1f} updates/s, {time.perf_counter() - self.start:.0f} s", flush=True)
        return True


class ContinuousTraining:
    """`--utd continuous`: what the learner service does beside a robot at `rate_hz`: after each env step it
    trains until one control period (wall clock) has passed since the previous step, at most `utd_max`
    updates. The updates a step gets depend on this machine's speed: that is the point of the variant."""

    def __init__(self, model: PVP4Real, rate_hz: float = 5.0, utd_max: int = 16) -> None:
        self.model, self.period, self.utd_max = model, 1.0 / rate_hz, utd_max
        self.train_one = model.train
        self.steps = self.updates = 0
        self.last = time.perf_counter()

    def __call__(self, gradient_steps: int = 1, batch_size: int | None = None) -> None:
        deadline, done = self.last + self.period, 0
        while done < self.utd_max and (done == 0 or time.perf_counter() < deadline):
            self.train_one(1, batch_size)
            done += 1
        self.steps, self.updates, self.last = self.steps + 1, self.updates + done, time.perf_counter()


def run_online(method: str, seed: int, args: argparse.Namespace) -> RunResult:
    env = make_env(args.task, args.embodiment, human=method != "td3", **sim_options(args))
    policy = "CnnPolicy" if args.task == "nav" and args.obs == "image" else "MlpPolicy"
    if method == "td3":
        model: BaseAlgorithm = reward_td3(env, seed=seed, batch_size=args.batch_size, device=args.device)
    else:
        model = PVP4Real(policy, env, variant=method, seed=seed, batch_size=args.batch_size, device=args.device,
                         **algorithm_kwargs(args))
    recorder = Recorder(f"{method} seed {seed}", args.task, args.embodiment, args.eval_every, args.curve_trials,
                        args.steps, human=method != "td3", options=sim_options(args))
    continuous = ContinuousTraining(model) if args.utd == "continuous" and method != "td3" else None
    if continuous is not None:
        model.train = continuous  # type: ignore[method-assign]
    start = time.perf_counter()
    model.learn(args.steps, callback=recorder)
    wall = time.perf_counter() - start
    if continuous is not None:
        print(f"  [{method} seed {seed}] continuous: {continuous.updates} updates over {continuous.steps} steps "
              f"(utd {continuous.updates / max(1, continuous.steps):.2f})", flush=True)
    rows = evaluate_model(model, args.task, args.embodiment, args.trials, **sim_options(args))
    final = {name: row["success_rate"] for name, row in rows.items()}
    curve = [*recorder.curve, (args.steps, float(np.mean(list(final.values()))))]
    env.close()
    return RunResult(method, seed, final, rows, recorder.takeovers, curve, recorder.ends, wall)


def algorithm_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """The variant's settings that differ from PVP4Real's defaults (utd, tau, policy delay, shared CNN, augment)."""
    kwargs: dict[str, Any] = {"gradient_steps": 1 if args.utd == "continuous" else int(args.utd)}
    if args.tau is not None:
        kwargs["tau"] = args.tau
    if args.learning_rate is not None:
        kwargs["learning_rate"] = args.learning_rate
    if args.policy_delay is not None:
        kwargs["policy_delay"] = args.policy_delay
    kwargs["policy_kwargs"] = {"share_features_extractor": args.share_features}
    kwargs["augment"] = args.augment
    return kwargs


def run_offline_bc(seed: int, args: argparse.Namespace) -> RunResult:
    start = time.perf_counter()
    obs, actions = collect_expert(args.task, args.embodiment, args.steps, seed, **sim_options(args))
    env = make_env(args.task, args.embodiment, **sim_options(args))
    print(f"  [bc_offline seed {seed}] {len(obs)} expert steps; {args.bc_epochs} epochs of MSE "
          f"(batch {args.bc_batch_size}, lr {args.bc_lr}) ...", flush=True)
    model = offline_bc(obs, actions, env.observation_space, epochs=args.bc_epochs, batch_size=args.bc_batch_size,
                       learning_rate=args.bc_lr, seed=seed, device=args.device, augment=args.augment)
    env.close()
    wall = time.perf_counter() - start
    fn = exported_policy(model)
    mse = float(np.mean([np.sum((fn(o) - a) ** 2) for o, a in zip(obs, actions, strict=True)]))
    print(f"  [bc_offline seed {seed}] train MSE {mse:.4f} (action variance {actions.var(0).sum():.4f})", flush=True)
    rows = evaluate_model(model, args.task, args.embodiment, args.trials, **sim_options(args))
    final = {name: row["success_rate"] for name, row in rows.items()}
    return RunResult("bc_offline", seed, final, rows, [], [(args.steps, float(np.mean(list(final.values()))))],
                     {}, wall)


# ------------------------------------------------------------------------------------------------ report
def takeover_stats(flags: list[int]) -> dict[str, float]:
    if not flags:
        return {}
    f = np.asarray(flags, dtype=float)
    return {"overall": float(f.mean()), "first_500": float(f[:500].mean()), "last_500": float(f[-500:].mean())}


def summarize(results: list[RunResult], task: str) -> dict[str, Any]:
    summary: dict[str, Any] = {}
    for method in dict.fromkeys(r.method for r in results):
        runs = [r for r in results if r.method == method]
        per_sub = {s: [r.final[s] for r in runs] for s in SUBTASKS[task]}
        stats = [takeover_stats(r.takeovers) for r in runs if r.takeovers]
        summary[method] = {
            "success_mean": {s: float(np.mean(v)) for s, v in per_sub.items()},
            "success_std": {s: float(np.std(v)) for s, v in per_sub.items()},
            "takeover": {k: float(np.mean([s[k] for s in stats])) for k in stats[0]} if stats else {},
            "wall_s": float(np.mean([r.wall_s for r in runs])),
            "seeds": len(runs),
        }
    return summary


def design_checks(summary: dict[str, Any], task: str, embodiment: str) -> list[tuple[str, bool]]:
    paper = PAPER.get((task, embodiment), {}).get("PVP4Real", {})
    checks = []
    if "pvp4real" in summary:
        ours = summary["pvp4real"]["success_mean"]
        for sub, target in paper.items():
            checks.append((f"PVP4Real {sub} {ours[sub]:.2f} >= paper {target:.2f}", ours[sub] >= target))
        last = summary["pvp4real"]["takeover"].get("last_500", float("nan"))
        checks.append((f"PVP4Real takeover rate, last 500 steps {last:.3f} <= {TAKEOVER_TARGET}",
                       last <= TAKEOVER_TARGET))
    if "bc_offline" in summary and paper:
        bc = summary["bc_offline"]["success_mean"]
        below = [s for s in paper if bc[s] < paper[s]]
        checks.append((f"offline BC below the paper's PVP4Real row on {len(below)}/{len(paper)} sub-tasks "
                       f"({', '.join(below) or 'none'})", len(below) == len(paper)))
    return checks


def print_report(summary: dict[str, Any], args: argparse.Namespace) -> list[tuple[str, bool]]:
    subs = SUBTASKS[args.task]
    width = max(12, *(len(s) + 2 for s in subs))
    print(f"\nSuccess rate, {args.task} / {args.embodiment}: {args.steps} steps, {args.seeds} seeds (mean ± std), "
          f"{args.trials} trials per sub-task, N = {args.batch_size}, {observed(args)}")
    print(f"{'':30}" + "".join(f"{s:>{width}}" for s in subs))
    for method, row in summary.items():
        cells = "".join(f"{row['success_mean'][s]:>{width - 5}.2f}±{row['success_std'][s]:.2f}" for s in subs)
        print(f"{LABELS[method]:30}{cells}")
    for name, row in PAPER.get((args.task, args.embodiment), {}).items():
        cells = "".join(f"{row[s]:>{width}.2f}" if s in row else f"{'-':>{width}}" for s in subs)
        print(f"{'paper ' + name:30}{cells}")
    print("\nTakeover rate during training (mean over seeds): overall / first 500 / last 500 steps")
    for method, row in summary.items():
        t = row["takeover"]
        text = f"{t['overall']:.3f} / {t['first_500']:.3f} / {t['last_500']:.3f}" if t else "n/a (no human)"
        print(f"  {LABELS[method]:30} {text}   [{row['wall_s']:.0f} s a run, {row['seeds']} seeds]")
    checks = design_checks(summary, args.task, args.embodiment)
    print("\nDesign §10 targets:")
    for text, ok in checks:
        print(f"  [{'pass' if ok else 'FAIL'}] {text}")
    return checks


def observed(args: argparse.Namespace) -> str:
    """The observation and appearance of a run, for its table and plot titles."""
    if args.task != "nav":
        return "detector boxes"
    if args.obs == "state":
        return "privileged state (MLP)"
    return f"images ({args.look} look{', random-shift augmentation' if args.augment else ''})"


def rolling(flags: list[int], window: int = 100) -> np.ndarray:
    f = np.asarray(flags, dtype=float)
    kernel = np.ones(window) / window
    return np.convolve(f, kernel, mode="valid")


def plot(results: list[RunResult], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_t, ax_s) = plt.subplots(1, 2, figsize=(12, 4.5))
    for method in dict.fromkeys(r.method for r in results):
        runs = [r for r in results if r.method == method]
        if runs[0].takeovers:
            curves = np.stack([rolling(r.takeovers) for r in runs])
            steps = np.arange(curves.shape[1]) + 100
            ax_t.plot(steps, curves.mean(0), label=LABELS[method])
            ax_t.fill_between(steps, curves.min(0), curves.max(0), alpha=0.15)
        xs = [s for s, _ in runs[0].curve]
        ys = np.array([[v for _, v in r.curve] for r in runs])
        ax_s.plot(xs, ys.mean(0), marker="o", label=LABELS[method])
    ax_t.axhline(TAKEOVER_TARGET, color="grey", ls="--", lw=1, label="design target (last 500)")
    ax_t.set(xlabel="env step", ylabel="takeover rate (rolling 100 steps)", ylim=(0, 1), title="Takeover rate")
    ax_s.set(xlabel="env step", ylabel="mean success over sub-tasks", ylim=(0, 1.05), title="Evaluation success")
    for ax in (ax_t, ax_s):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="pvp4real bench learning", description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--task", choices=("follow", "nav"), default="follow")
    parser.add_argument("--embodiment", choices=("coco", "go2"), default="coco")
    parser.add_argument("--obs", choices=OBS_KINDS, default="image", help="what every method observes: the camera's "
                        "frame stack, or (nav) the privileged state vector, an upper bound (256-256 MLP)")
    parser.add_argument("--look", choices=LOOKS, default="building", help="nav: one building's corridor, or "
                        "materials and lighting drawn per episode (a harder benchmark)")
    parser.add_argument("--augment", action=argparse.BooleanOptionalAction, default=False, help="nav images: every "
                        "learned method trains on randomly shifted images (DrQ: pad 4 by edge replication, random "
                        "84x84 crop per sample)")
    parser.add_argument("--steps", type=int, default=2000, help="env steps of training (and of expert data for BC)")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--methods", default=",".join(DEFAULT_METHODS), help=f"comma-separated, of {METHODS}")
    parser.add_argument("--trials", type=int, default=20, help="evaluation trials per sub-task (final policies)")
    parser.add_argument("--eval-every", type=int, default=500, help="steps between curve evaluations (0: none)")
    parser.add_argument("--curve-trials", type=int, default=5, help="trials per sub-task of a curve evaluation")
    parser.add_argument("--batch-size", type=int, default=0, help="N (0: by device, as the learner: the paper's 1024; "
                        "64 for nav on a CPU)")
    parser.add_argument("--baseline-seeds", type=int, default=None, help="seeds of PVP, online BC and TD3 (default: "
                        "--seeds)")
    parser.add_argument("--bc-epochs", type=int, default=0, help="offline BC epochs over the expert data (0: the "
                        f"paper's 5,000; {CPU_CNN_BC_EPOCHS} for the CNN on a CPU, where 5,000 take hours)")
    # At PVP4Real's lr 1e-4 and N = 1024 (2 steps an epoch) the BC fit was still far from converged after
    # 5,000 epochs (train MSE 0.13 of a 0.16 action variance, success 0 everywhere): an unfair baseline.
    parser.add_argument("--bc-batch-size", type=int, default=256, help="offline BC minibatch size")
    parser.add_argument("--bc-lr", type=float, default=1e-3, help="offline BC learning rate")
    parser.add_argument("--utd", default="1", help="updates per env step (SB3's gradient_steps), or 'continuous': "
                        "as many as fit in each 200 ms control period on this machine (at most 16)")
    parser.add_argument("--tau", type=float, default=None, help="Polyak coefficient (default: PVP4Real's)")
    parser.add_argument("--learning-rate", type=float, default=None, help="Adam's learning rate (default: PVP4Real's)")
    parser.add_argument("--policy-delay", type=int, default=None, help="critic updates per actor update (default: "
                        "PVP4Real's)")
    parser.add_argument("--share-features", action=argparse.BooleanOptionalAction, default=None,
                        help="one CNN for actor and critic (SB3's share_features_extractor; default: by device, as "
                        "the learner: separate)")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest for these nets on CPU)")
    parser.add_argument("--json", type=Path, default=None, help="write the figures to this file")
    parser.add_argument("--png", type=Path, default=None, help="curves PNG (default: next to --json, or ./)")
    parser.add_argument("--resume", action="store_true", help="skip the runs --json FILE already holds (written after "
                        "every run) and add the rest")
    args = parser.parse_args(argv)
    if args.utd != "continuous" and not (args.utd.isdigit() and int(args.utd) >= 1):
        parser.error(f"--utd: a whole number >= 1 or 'continuous', got {args.utd!r}")
    if args.resume and args.json is None:
        parser.error("--resume needs --json FILE (the partial results to resume from)")
    args.methods = [m for m in args.methods.split(",") if m]
    unknown = [m for m in args.methods if m not in METHODS]
    if unknown:
        parser.error(f"unknown method {unknown[0]!r}: choose from {METHODS}")
    _check_observation(parser, args)
    cnn = "auto" if args.share_features is None else ("shared" if args.share_features else "separate")
    settings = choose(args.task, resolve_device(args.device), args.batch_size, cnn, images=args.obs == "image")
    args.batch_size, args.share_features = settings.batch_size, settings.share_features
    args.settings = settings.describe()
    args.baseline_seeds = args.seeds if args.baseline_seeds is None else args.baseline_seeds
    if not args.bc_epochs:
        cnn_on_cpu = args.task == "nav" and args.obs == "image" and settings.device == "cpu"
        args.bc_epochs = CPU_CNN_BC_EPOCHS if cnn_on_cpu else PAPER_BC_EPOCHS
    if args.png is None:
        args.png = (args.json.with_suffix(".png") if args.json else Path("bench_learning.png"))
    return args


def _check_observation(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    if args.task != "nav" and (args.obs == "state" or args.look != "building"):
        parser.error("--obs state and --look random: nav only (follow observes a detector's boxes)")
    if args.augment and (args.task != "nav" or args.obs != "image"):
        parser.error("--augment shifts images: nav with --obs image only")


# Settings that make runs comparable: a resumed file must have been written with the same ones.
RUN_KEYS = ("task", "embodiment", "steps", "batch_size", "trials", "eval_every", "curve_trials", "bc_epochs",
            "bc_batch_size", "bc_lr", "utd", "tau", "policy_delay", "share_features",
            "learning_rate", "obs", "look", "augment")
RUN_DEFAULTS = {"obs": "image", "look": "building", "augment": False}  # of files written before these existed


def plan(args: argparse.Namespace) -> list[tuple[str, int]]:
    """(method, seed) of every run, seed by seed: PVP4Real and offline BC get `--seeds`, the other
    baselines `--baseline-seeds`."""
    main = ("pvp4real", "bc_offline")
    return [(m, seed) for seed in range(args.seeds) for m in args.methods
            if m in main or seed < args.baseline_seeds]


def _config(args: argparse.Namespace) -> dict[str, Any]:
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}


def finished_runs(args: argparse.Namespace) -> list[RunResult]:
    """With `--resume`: the runs `--json FILE` already holds (same settings), which this invocation skips."""
    if not args.resume or args.json is None or not args.json.exists():
        return []
    data = json.loads(args.json.read_text())
    before = data.get("config", {})
    differ = [k for k in RUN_KEYS if before.get(k, RUN_DEFAULTS.get(k)) != _config(args).get(k)]
    if differ:
        raise UserError(f"--resume: {args.json} was written with other settings ({', '.join(differ)}); "
                        "use another --json file or the same settings")
    planned = set(plan(args))
    return [RunResult(**r) for r in data.get("runs", []) if (r["method"], r["seed"]) in planned]


def write_json(args: argparse.Namespace, results: list[RunResult], summary: dict[str, Any] | None = None,
               checks: list[tuple[str, bool]] | None = None) -> None:
    """The figures so far (after every run, `partial`: true), then the whole table; atomic (tmp + rename)."""
    if args.json is None:
        return
    payload = {"config": _config(args), "partial": summary is None, "summary": summary or {},
               "checks": [{"check": c, "pass": ok} for c, ok in checks or []], "runs": [asdict(r) for r in results]}
    tmp = args.json.with_name(args.json.name + ".tmp")
    tmp.write_text(json.dumps(payload, indent=1))
    tmp.replace(args.json)


def cli(argv: list[str]) -> int:
    args = parse(argv)
    if args.threads:
        th.set_num_threads(args.threads)
    results = finished_runs(args)
    done = {(r.method, r.seed) for r in results}
    todo = [run for run in plan(args) if run not in done]
    if done:
        print(f"--resume: {len(done)} runs already in {args.json}, {len(todo)} to go", flush=True)
    print(f"training: {args.settings}", flush=True)
    started = time.perf_counter()
    for i, (method, seed) in enumerate(todo):
        print(f"[run {len(done) + i + 1}/{len(done) + len(todo)}] {LABELS[method]}, seed {seed} "
              f"({time.perf_counter() - started:.0f} s so far)", flush=True)
        result = run_offline_bc(seed, args) if method == "bc_offline" else run_online(method, seed, args)
        print(f"  -> success {result.final} in {result.wall_s:.0f} s", flush=True)
        results.append(result)
        write_json(args, results)  # partial results: a stopped benchmark resumes from here (--resume)
    order = {run: i for i, run in enumerate(plan(args))}
    results.sort(key=lambda r: order[(r.method, r.seed)])
    summary = summarize(results, args.task)
    checks = print_report(summary, args)
    plot(results, args.png, f"{args.task} / {args.embodiment}, simulated human, {args.seeds} seeds, "
                            f"N = {args.batch_size}, {observed(args)}")
    print(f"\ncurves: {args.png}")
    write_json(args, results, summary, checks)
    return 0
