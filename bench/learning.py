"""`pvp4real bench learning`: learning with the simulated human on the fake robot, the paper's way.

For each seed: PVP4Real, PVP (λ_BC = 0) and the online `bc` variant (HG-DAgger-like) learn for `--steps`
env steps with the simulated human taking over, from scratch, no reward; the paper's BC baseline gets
the same number of steps of the expert driving alone, then MSE training offline (`--bc-epochs`; the
paper used 5,000). Each final policy, as exported to the robot (`common.policy_net`), is evaluated on
every sub-task (`--trials` each, counted as the paper counts them: nav's static and dynamic sub-tasks one trial
per hazard met, `common.sim.evaluate`; the stricter whole-corridor rate in a second table). Prints the
paper-style table, the takeover rates, the checks against the paper's and this repository's targets
(docs/benchmarks.md), and writes the figures (`--json`) and a PNG of the takeover-rate and success curves.

`--obs state` trains and evaluates every method on nav's privileged state vector (`common.sim.state_obs`, a
256-256 MLP) instead of the camera's frames: an upper bound that tells perception from the task
(docs/benchmarks.md). `--look` picks the corridor's appearance; `--augment` trains every learned method (not TD3) on
randomly shifted images (DrQ's random shift, `learner.augment`).
"""

from __future__ import annotations

import dataclasses
import textwrap
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback

from pvp4real.bench.common import Column, json_option, learner_option, options, print_table, read_json, write_json
from pvp4real.common.config import ConfigError, UserError, option, resolve_device
from pvp4real.common.policy_net import build_policy, load_params
from pvp4real.common.sim.evaluate import PER_HAZARD, SUBTASKS, evaluate, scoring_note
from pvp4real.learner.algorithm import PVP4Real
from pvp4real.learner.baselines import collect_expert, make_env, offline_bc, reward_td3
from pvp4real.learner.config import LearnerConfig
from pvp4real.learner.networks import policy_spec
from pvp4real.learner.settings import TrainingSettings, choose
from pvp4real.learner.training import model_kwargs

ONLINE = ("pvp4real", "pvp", "bc")
METHODS = (*ONLINE, "bc_offline", "td3")
DEFAULT_METHODS = ("pvp4real", "pvp", "bc", "bc_offline")
LABELS = {"pvp4real": "PVP4Real", "pvp": "PVP", "bc": "BC online (HG-DAgger-like)",
          "bc_offline": "BC offline (expert data)", "td3": "TD3 (task reward)"}
# the paper's real-robot success rates after 2,000 steps (following: no sharp turn on coco; docs/benchmarks.md)
PAPER = {
    ("follow", "coco"): {"BC": {"straight": 1.0, "left_curve": 0.6, "right_curve": 0.6, "sudden_stop": 0.45},
                         "PVP4Real": {"straight": 1.0, "left_curve": 0.8, "right_curve": 1.0, "sudden_stop": 0.85}},
    ("follow", "go2"): {"BC": {"straight": 0.8, "left_curve": 0.6, "right_curve": 1.0, "sharp_turn": 0.0,
                               "sudden_stop": 0.8},
                        "PVP4Real": dict.fromkeys(SUBTASKS["follow"], 1.0)},
    ("nav", "coco"): {"BC": {"straight": 0.25, "static": 0.5, "dynamic": 0.45, "estop": 0.6},
                      "PVP4Real": {"straight": 1.0, "static": 0.85, "dynamic": 0.9, "estop": 1.0}},
}
TAKEOVER_TARGET = 0.15  # this repository's target over the last 500 steps (docs/benchmarks.md)
PAPER_BC_EPOCHS = 5000
CPU_CNN_BC_EPOCHS = 200  # about 1 s an epoch of 2,000 RGB-D stacks at batch 256 on a 2-core CPU


@dataclass
class LearningBench:
    """pvp4real bench learning: learning with the simulated human on the fake robot, the paper's way."""

    task: Literal["follow", "nav"] = learner_option("task", doc="task to learn")
    embodiment: Literal["coco", "go2"] = option("coco", "fake robot's embodiment profile")
    obs: Literal["image", "state"] = option("image", "what every method observes: the camera's frame stack, or "
                                            "(nav) the privileged state vector, an upper bound (256-256 MLP)")
    look: Literal["building", "random"] = option("building", "nav: one building's corridor, or materials and "
                                                 "lighting drawn per episode (a harder benchmark)")
    augment: bool = learner_option("augment", doc="nav images: every learned method trains on randomly shifted "
                                   "images (DrQ: pad 4 by edge replication, random 84x84 crop per sample)")
    steps: int = option(2000, "env steps of training (and of expert data for BC)")
    seeds: int = option(3, "seeds of PVP4Real and offline BC")
    first_seed: int = option(0, "the first seed (runs seeds first_seed .. first_seed + seeds - 1: a long benchmark "
                             "split over processes)")
    methods: list[str] = option(list(DEFAULT_METHODS), f"methods to run, of {', '.join(METHODS)}")
    trials: int = option(20, "evaluation trials per sub-task (final policies)")
    eval_every: int = option(500, "steps between curve evaluations (0: none)")
    curve_trials: int = option(5, "trials per sub-task of a curve evaluation")
    batch_size: int = learner_option("batch_size")
    baseline_seeds: int | None = option(None, "seeds of PVP, online BC and TD3 (default: --seeds)")
    # At PVP4Real's lr 1e-4 and N = 1024 (2 steps an epoch) the BC fit was still far from converged after
    # 5,000 epochs (train MSE 0.13 of a 0.16 action variance, success 0 everywhere): an unfair baseline.
    bc_epochs: int = option(0, f"offline BC epochs over the expert data (0: the paper's 5,000; {CPU_CNN_BC_EPOCHS} "
                            "for the CNN on a CPU, where 5,000 take hours)")
    bc_batch_size: int = option(256, "offline BC minibatch size")
    bc_lr: float = option(1e-3, "offline BC learning rate")
    utd: str = option("auto", "updates per env step, as the paced learner's --utd (SB3's gradient_steps): a whole "
                      "number, 'auto' (by network and device, as many as fit in 3/4 of the 200 ms control period: "
                      "learner.settings), or 'continuous': as many as fit in each period on this machine now "
                      "(at most 16; not the same run on another load)")
    tau: float = learner_option("tau")
    bc_weight: float = learner_option("bc_weight")
    learning_rate: float = learner_option("learning_rate")
    policy_delay: int = option(1, "critic updates per actor update (PVP4Real's: 1)")
    share_features: bool = option(False, "one CNN for actor and critic (SB3's share_features_extractor; off: "
                                  "separate, as the learner's --cnn auto)")
    device: str = learner_option("device")
    threads: int = option(1, "torch threads (1 is fastest for these nets on CPU)")
    json: str = json_option()
    png: str = option("", "curves PNG (empty: next to --json, or ./bench_learning.png)")
    plot_trials: str = option("", "nav: folder for a PNG per final policy of its static and dynamic trials from "
                              "above (failures, two successes, the expert's path, both steerings; empty: none)")
    save_models: str = option("", "folder to save each final model in (METHOD_seedN.zip; empty: none)")
    resume: bool = option(False, "skip the runs --json FILE already holds (written after every run) and add the rest")

    def validate(self) -> None:
        if self.utd not in ("auto", "continuous") and not (self.utd.isdigit() and int(self.utd) >= 1):
            raise ConfigError(f"utd: a whole number >= 1, 'auto' or 'continuous', got {self.utd!r}")
        if self.resume and not self.json:
            raise ConfigError("resume: needs --json FILE (the partial results to resume from)")
        unknown = [m for m in self.methods if m not in METHODS]
        if unknown:
            raise ConfigError(f"methods: unknown method {unknown[0]!r}: choose from {', '.join(METHODS)}")
        if self.task != "nav" and (self.obs == "state" or self.look != "building"):
            raise ConfigError("obs: state, and --look random, are nav only (follow observes a detector's boxes)")
        if self.augment and (self.task != "nav" or self.obs != "image"):
            raise ConfigError("augment: shifts images: nav with --obs image only")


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


def sim_options(args: LearningBench) -> dict[str, Any]:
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


def run_online(method: str, seed: int, args: LearningBench) -> RunResult:
    env = make_env(args.task, args.embodiment, human=method != "td3", **sim_options(args))
    policy = "CnnPolicy" if args.task == "nav" and args.obs == "image" else "MlpPolicy"
    if method == "td3":
        model: BaseAlgorithm = reward_td3(env, seed=seed, batch_size=args.batch_size, device=args.device)
    else:
        model = PVP4Real(policy, env, **algorithm_kwargs(args, method, seed))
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
    keep_model(model, method, seed, args)
    rows = evaluate_model(model, args.task, args.embodiment, args.trials, **sim_options(args))
    final = {name: row["success_rate"] for name, row in rows.items()}
    curve = [*recorder.curve, (args.steps, float(np.mean(list(final.values()))))]
    env.close()
    return RunResult(method, seed, final, rows, recorder.takeovers, curve, recorder.ends, wall)


def keep_model(model: BaseAlgorithm, method: str, seed: int, args: LearningBench) -> None:
    """`--save-models DIR`: the final model, for a later look (`pvp4real eval --policy FILE --plot PNG`)."""
    if args.save_models:
        Path(args.save_models).mkdir(parents=True, exist_ok=True)
        model.save(str(Path(args.save_models) / f"{method}_seed{seed}.zip"))
    if args.plot_trials and args.task == "nav":
        from pvp4real.common.sim.trial_plot import plot_policy

        png = Path(args.plot_trials) / f"{method}_seed{seed}_trials.png"
        plot_policy(exported_policy(model), png, args.trials, args.obs, args.embodiment,
                    title=f"{LABELS[method]}, seed {seed}, {args.steps} steps, {observed(args)}")
        print(f"  [{method} seed {seed}] trials from above: {png}", flush=True)


def learner_config(args: LearningBench, method: str = "pvp4real", seed: int = 0) -> LearnerConfig:
    """The learner's config of one run: its hyperparameters are the learner's, as the benchmark sets them."""
    cnn = "shared" if args.share_features else "auto"
    return LearnerConfig(task=args.task, variant=method, device=args.device, batch_size=args.batch_size, cnn=cnn,
                         augment=args.augment, learning_rate=args.learning_rate, tau=args.tau,
                         bc_weight=args.bc_weight, seed=seed)


def algorithm_kwargs(args: LearningBench, method: str = "pvp4real", seed: int = 0) -> dict[str, Any]:
    """PVP4Real's arguments as the learner builds them, plus the benchmark's own: utd and policy delay."""
    return {**model_kwargs(learner_config(args, method, seed)),
            "gradient_steps": 1 if args.utd == "continuous" else int(args.utd), "policy_delay": args.policy_delay}


def run_offline_bc(seed: int, args: LearningBench) -> RunResult:
    start = time.perf_counter()
    obs, actions = collect_expert(args.task, args.embodiment, args.steps, seed, **sim_options(args))
    env = make_env(args.task, args.embodiment, **sim_options(args))
    print(f"  [bc_offline seed {seed}] {len(obs)} expert steps; {args.bc_epochs} epochs of MSE "
          f"(batch {args.bc_batch_size}, lr {args.bc_lr}) ...", flush=True)
    model = offline_bc(obs, actions, env.observation_space, epochs=args.bc_epochs, batch_size=args.bc_batch_size,
                       learning_rate=args.bc_lr, seed=seed, device=args.device, augment=args.augment)
    env.close()
    wall = time.perf_counter() - start
    keep_model(model, "bc_offline", seed, args)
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
        whole = {s: [r.eval_detail[s]["whole_rate"] for r in runs] for s in SUBTASKS[task]}
        stats = [takeover_stats(r.takeovers) for r in runs if r.takeovers]
        summary[method] = {
            "success_mean": {s: float(np.mean(v)) for s, v in per_sub.items()},
            "success_std": {s: float(np.std(v)) for s, v in per_sub.items()},
            "whole_mean": {s: float(np.mean(v)) for s, v in whole.items()},
            "whole_std": {s: float(np.std(v)) for s, v in whole.items()},
            "takeover": {k: float(np.mean([s[k] for s in stats])) for k in stats[0]} if stats else {},
            "wall_s": float(np.mean([r.wall_s for r in runs])),
            "seeds": len(runs),
            "per_seed": [{"seed": r.seed, "success": dict(r.final), "wall_s": r.wall_s,
                          "whole": {s: r.eval_detail[s]["whole_rate"] for s in SUBTASKS[task]},
                          "takeover": takeover_stats(r.takeovers)} for r in runs],
        }
    return summary


def target_checks(summary: dict[str, Any], args: LearningBench) -> list[tuple[str, bool]]:
    """The paper's PVP4Real success row and this repository's takeover target, for the methods that ran."""
    paper = PAPER.get((args.task, args.embodiment), {}).get("PVP4Real", {})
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


def success_rows(summary: dict[str, Any], args: LearningBench, figure: str = "success") -> list[dict[str, Any]]:
    """Each method's per-trial success (`figure` "whole": whole-corridor rate) per sub-task, mean ± std over
    seeds, and with several seeds each seed's row under it (the spread a choice between settings must beat);
    then, for the per-trial rates, the paper's rows."""
    subs = SUBTASKS[args.task]
    rows = []
    for method, row in summary.items():
        rows.append({"method": LABELS[method],
                     **{s: f"{row[figure + '_mean'][s]:.2f}±{row[figure + '_std'][s]:.2f}" for s in subs}})
        rows += seed_rows(row.get("per_seed", []), subs, figure)
    if figure != "success":
        return rows
    rows += [{"method": f"paper {name}", **{s: f"{row[s]:.2f}" for s in subs if s in row}}
             for name, row in PAPER.get((args.task, args.embodiment), {}).items()]
    return rows


def seed_rows(per_seed: list[dict[str, Any]], subs: tuple[str, ...] | list[str],
              figure: str = "success") -> list[dict[str, Any]]:
    """One row per seed of a method (none for a single seed: its mean row is the seed)."""
    if len(per_seed) < 2:
        return []
    return [{"method": f"  seed {run['seed']}", **{s: f"{run[figure][s]:.2f}" for s in subs}} for run in per_seed]


def takeover_rows(summary: dict[str, Any]) -> list[dict[str, Any]]:
    """Each method's takeover rates (mean over seeds), and each seed's under it (with several seeds)."""
    rows = []
    for method, row in summary.items():
        t = row["takeover"] or {"overall": "n/a (no human)"}
        rows.append({"method": LABELS[method], **t, "wall_s": row["wall_s"], "seeds": row["seeds"]})
        per_seed = row.get("per_seed", [])
        if len(per_seed) > 1 and row["takeover"]:
            rows += [{"method": f"  seed {run['seed']}", **run["takeover"], "wall_s": run["wall_s"], "seeds": 1}
                     for run in per_seed]
    return rows


TAKEOVER_COLUMNS = (Column("method", "method", width=30), Column("overall", "overall", ".3f"),
                    Column("first 500", "first_500", ".3f"), Column("last 500", "last_500", ".3f"),
                    Column("s a run", "wall_s", ".0f"), Column("seeds", "seeds"))


def print_report(summary: dict[str, Any], args: LearningBench) -> list[tuple[str, bool]]:
    print(f"\nSuccess rate per trial, {args.task} / {args.embodiment}: {args.steps} steps, {args.seeds} seeds "
          f"(mean ± std over seeds, then each seed), {args.trials} trials per sub-task, N = {args.batch_size}, "
          f"utd {args.utd}, {observed(args)}")
    columns = [Column("", "method", width=30), *(Column(s, s) for s in SUBTASKS[args.task])]
    print_table(columns, success_rows(summary, args))
    for note in scoring_note(args.task)[:1]:
        print(textwrap.fill(note, 116, subsequent_indent="  "))
    if args.task in PER_HAZARD:
        print("\n" + textwrap.fill("Whole corridors (stricter): the fraction of the corridors run that reached the end "
                                   "with every hazard passed in a row (mean ± std over seeds, then each seed)", 116))
        print_table(columns, success_rows(summary, args, "whole"))
    print("\nTakeover rate during training (mean over seeds, then each seed), by steps")
    print_table(TAKEOVER_COLUMNS, takeover_rows(summary))
    checks = target_checks(summary, args)
    if checks:
        print("\nTargets (the paper's PVP4Real row, this repository's takeover rate; docs/benchmarks.md):")
    for text, ok in checks:
        print(f"  [{'pass' if ok else 'FAIL'}] {text}")
    return checks


def observed(args: LearningBench) -> str:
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
    ax_t.axhline(TAKEOVER_TARGET, color="grey", ls="--", lw=1, label="target (last 500)")
    ax_t.set(xlabel="env step", ylabel="takeover rate (rolling 100 steps)", ylim=(0, 1), title="Takeover rate")
    ax_s.set(xlabel="env step", ylabel="mean success over sub-tasks", ylim=(0, 1.05), title="Evaluation success")
    for ax in (ax_t, ax_s):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def resolve(args: LearningBench) -> TrainingSettings:
    """Fills in what the flags leave to the device (N, the CNN layout, BC epochs) and the file defaults."""
    cnn = "shared" if args.share_features else "auto"
    settings = choose(args.task, resolve_device(args.device), args.batch_size, cnn, images=args.obs == "image",
                      utd=int(args.utd) if args.utd.isdigit() else 0)
    args.batch_size, args.share_features = settings.batch_size, settings.share_features
    if args.utd == "continuous":
        settings = dataclasses.replace(settings, utd=0, utd_why="utd continuous: as many updates as fit each "
                                       "200 ms period on this machine now, at most 16")
    else:
        args.utd = f"{settings.utd:g}"
    args.baseline_seeds = args.seeds if args.baseline_seeds is None else args.baseline_seeds
    if not args.bc_epochs:
        cnn_on_cpu = args.task == "nav" and args.obs == "image" and settings.device == "cpu"
        args.bc_epochs = CPU_CNN_BC_EPOCHS if cnn_on_cpu else PAPER_BC_EPOCHS
    if not args.png:
        args.png = str(Path(args.json).with_suffix(".png")) if args.json else "bench_learning.png"
    return settings


def parse(argv: list[str]) -> LearningBench:
    """The benchmark's options, resolved; a bad one exits 2."""
    args = options(LearningBench, "learning", argv)
    resolve(args)
    return args


# Settings that make runs comparable: a resumed file must have been written with the same ones.
RUN_KEYS = ("task", "embodiment", "steps", "batch_size", "trials", "eval_every", "curve_trials", "bc_epochs",
            "bc_batch_size", "bc_lr", "utd", "tau", "bc_weight", "policy_delay", "share_features",
            "learning_rate", "obs", "look", "augment")


def plan(args: LearningBench) -> list[tuple[str, int]]:
    """(method, seed) of every run, seed by seed: PVP4Real and offline BC get `--seeds`, the other
    baselines `--baseline-seeds`."""
    main = ("pvp4real", "bc_offline")
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    return [(m, seed) for seed in seeds for m in args.methods
            if m in main or seed < args.first_seed + args.baseline_seeds]


def finished_runs(args: LearningBench) -> list[RunResult]:
    """With `--resume`: the runs `--json FILE` already holds (same settings), which this invocation skips."""
    if not args.resume or not args.json or not Path(args.json).exists():
        return []
    data = read_json(args.json)
    before, now = data.get("config", {}), dataclasses.asdict(args)
    differ = [k for k in RUN_KEYS if before.get(k, now.get(k)) != now.get(k)]  # a key older files lack: its default
    if differ:
        raise UserError(f"--resume: {args.json} was written with other settings ({', '.join(differ)}); "
                        "use another --json file or the same settings")
    if any("trial_unit" not in row for r in data.get("rows", []) for row in r["eval_detail"].values()):
        raise UserError(f"--resume: {args.json} scored a corridor as one trial (an older pvp4real); its runs do not "
                        "compare with trials per hazard: use another --json file")
    planned = set(plan(args))
    return [RunResult(**r) for r in data.get("rows", []) if (r["method"], r["seed"]) in planned]


def save(args: LearningBench, results: list[RunResult], summary: dict[str, Any] | None = None,
         checks: list[tuple[str, bool]] | None = None) -> None:
    """The figures so far (after every run: partial), then the whole table."""
    figures = {"summary": summary or {}, "checks": [{"check": c, "pass": ok} for c, ok in checks or []]}
    write_json(args.json, "learning", args, [asdict(r) for r in results], figures, partial=summary is None)


def cli(argv: list[str]) -> int:
    args = options(LearningBench, "learning", argv)
    settings = resolve(args)
    if args.threads:
        th.set_num_threads(args.threads)
    results = finished_runs(args)
    done = {(r.method, r.seed) for r in results}
    todo = [run for run in plan(args) if run not in done]
    if done:
        print(f"--resume: {len(done)} runs already in {args.json}, {len(todo)} to go", flush=True)
    print(f"training: {settings.describe()}", flush=True)
    started = time.perf_counter()
    for i, (method, seed) in enumerate(todo):
        print(f"[run {len(done) + i + 1}/{len(done) + len(todo)}] {LABELS[method]}, seed {seed} "
              f"({time.perf_counter() - started:.0f} s so far)", flush=True)
        result = run_offline_bc(seed, args) if method == "bc_offline" else run_online(method, seed, args)
        print(f"  -> success {result.final} in {result.wall_s:.0f} s", flush=True)
        results.append(result)
        save(args, results)  # partial results: a stopped benchmark resumes from here (--resume)
    order = {run: i for i, run in enumerate(plan(args))}
    results.sort(key=lambda r: order[(r.method, r.seed)])
    summary = summarize(results, args.task)
    checks = print_report(summary, args)
    plot(results, Path(args.png), f"{args.task} / {args.embodiment}, simulated human, {args.seeds} seeds, "
                                  f"N = {args.batch_size}, {observed(args)}")
    print(f"\ncurves: {args.png}")
    save(args, results, summary, checks)
    return 0
