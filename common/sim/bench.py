"""`pvp4real bench sim`: how fast the fake robot is (an 84×84 RGB-D frame in ≤ 3 ms), and what the simulated
human's rule costs reference policies.

Measures the median time to render one nav frame (scene, ray casting, shading, sensor noise) along an expert's
drive through the corridor, the experts' time per action, and Gymnasium env steps per second for both tasks with
the simulated human inside and random novice actions. Wall-clock numbers: on a shared machine they are noisy.
Then the takeover rate the simulated human gives reference policies (the expert, the expert plus noise, zero,
constant throttle, random) on both tasks, with why it took over: a takeover rate alone shows competence only if
doing nothing costs a lot of takeovers (docs/benchmarks.md, "The simulated human").
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np

from .envs import ENV_IDS, Pvp4RealEnv, make_sim
from .human import REASONS

TARGET_RENDER_MS = 3.0


def _timed(fn: Callable[[], object]) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def bench_render(frames: int, seed: int = 0) -> dict[str, float]:
    """Per-frame render times (ms) while the expert drives training corridors."""
    sim = make_sim("nav", seed=seed)
    times, experts = [], []
    while len(times) < frames:
        if sim.done:
            sim.reset()
        experts.append(_timed(sim.expert_action))
        sim.step(sim.expert_action())
        times.append(_timed(sim._observe))
    ms = np.array(times) * 1e3
    return {"frames": frames, "median_ms": float(np.median(ms)), "p90_ms": float(np.percentile(ms, 90)),
            "expert_median_ms": float(np.median(experts) * 1e3)}


def bench_env(task: str, steps: int, embodiment: str = "coco", seed: int = 0) -> dict[str, float]:
    """Env steps per second (simulated human deciding every step, random novice actions)."""
    env = gym.make(ENV_IDS[task], embodiment=embodiment)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    episodes, takeovers = 0, 0
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, info = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        takeovers += bool(info["takeover"])
        if terminated or truncated:
            episodes += 1
            env.reset()
    elapsed = time.perf_counter() - start
    env.close()
    return {"steps": steps, "steps_per_s": steps / elapsed, "ms_per_step": 1e3 * elapsed / steps,
            "episodes": episodes, "takeover_rate": takeovers / steps}


Reference = Callable[[Pvp4RealEnv, np.random.Generator], np.ndarray]
REFERENCES: dict[str, Reference] = {
    "expert": lambda env, rng: env.sim.expert_action(),
    "expert + noise 0.1": lambda env, rng: np.clip(env.sim.expert_action() + rng.normal(0.0, 0.1, 2), -1, 1),
    "zero": lambda env, rng: np.zeros(2, np.float32),
    "constant (0.6, 0)": lambda env, rng: np.array([0.6, 0.0], np.float32),
    "random": lambda env, rng: rng.uniform(-1.0, 1.0, 2).astype(np.float32),
}


def reference_takeovers(task: str, policy: str, steps: int, seed: int) -> dict[str, float]:
    """Takeover rate of one reference policy over `steps` training steps, and the engaged steps by reason."""
    env = Pvp4RealEnv(task)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    engaged = 0
    for _ in range(steps):
        _, _, terminated, truncated, info = env.step(REFERENCES[policy](env, rng))
        engaged += bool(info["takeover"])
        if terminated or truncated:
            env.reset()
    reasons = {why: env.human.reasons.get(why, 0) / steps for why in REASONS}
    return {"takeover_rate": engaged / steps, **reasons}


def bench_takeovers(steps: int, seeds: int) -> dict[str, dict[str, dict[str, float]]]:
    """{task: {policy: mean and std of the takeover rate over seeds, and the mean share of each reason}}."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    for task in ("nav", "follow"):
        out[task] = {}
        for policy in REFERENCES:
            runs = [reference_takeovers(task, policy, steps, seed) for seed in range(seeds)]
            row = {key: float(np.mean([r[key] for r in runs])) for key in runs[0]}
            row["takeover_std"] = float(np.std([r["takeover_rate"] for r in runs]))
            out[task][policy] = row
    return out


def format_takeovers(t: dict[str, dict[str, dict[str, float]]], steps: int, seeds: int) -> str:
    lines = [f"simulated human on reference policies ({steps} steps x {seeds} seeds): takeover rate, and the share "
             "of steps engaged for each reason",
             f"{'task':<8}{'policy':<20}{'takeover':>16}" + "".join(f"{why:>11}" for why in REASONS)]
    for task, rows in t.items():
        for policy, row in rows.items():
            rate = f"{row['takeover_rate']:.3f}±{row['takeover_std']:.3f}"
            lines.append(f"{task:<8}{policy:<20}{rate:>16}" + "".join(f"{row[why]:>11.3f}" for why in REASONS))
    return "\n".join(lines)


def bench_follow_expert(steps: int) -> float:
    sim = make_sim("follow")
    times = []
    while len(times) < steps:
        if sim.done:
            sim.reset()
        times.append(_timed(sim.expert_action))
        sim.step(sim.expert_action())
    return float(np.median(times) * 1e3)


def format_table(r: dict) -> str:
    render = r["render"]
    rows = [
        ("nav RGB-D frame 84x84, median", f"{render['median_ms']:.2f} ms", f"<= {TARGET_RENDER_MS:.0f} ms"),
        ("nav RGB-D frame 84x84, p90", f"{render['p90_ms']:.2f} ms", ""),
        ("nav expert action, median", f"{render['expert_median_ms']:.2f} ms", ""),
        ("follow expert action, median", f"{r['follow_expert_median_ms']:.3f} ms", ""),
    ]
    for task in ("nav", "follow"):
        e = r["env"][task]
        rows.append((f"{ENV_IDS[task]} env steps/s (sim. human)", f"{e['steps_per_s']:.0f} /s",
                     f"{e['ms_per_step']:.2f} ms/step"))
    width = max(len(a) for a, _, _ in rows) + 2
    lines = [f"{'what':<{width}}{'measured':>14}   target / note"]
    lines += [f"{a:<{width}}{b:>14}   {c}" for a, b, c in rows]
    verdict = "meets" if render["median_ms"] <= TARGET_RENDER_MS else "MISSES"
    lines.append(f"render {verdict} the {TARGET_RENDER_MS:.0f} ms target (wall clock on a shared machine: noisy)")
    return "\n".join(lines)


def cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="pvp4real bench sim", description=__doc__.strip().splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--frames", type=int, default=500, help="nav frames to render")
    parser.add_argument("--steps", type=int, default=1000, help="env steps per task")
    parser.add_argument("--takeover-steps", type=int, default=1000, help="training steps per reference policy, seed "
                        "and task (0: skip the takeover table)")
    parser.add_argument("--takeover-seeds", type=int, default=3, help="seeds of each reference policy")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    log = lambda line: print(line, file=sys.stderr, flush=True)  # noqa: E731
    log(f"rendering {args.frames} nav frames ...")
    result = {"render": bench_render(args.frames)}
    log("timing the follow expert ...")
    result["follow_expert_median_ms"] = bench_follow_expert(min(args.steps, 500))
    result["env"] = {}
    for task in ("nav", "follow"):
        log(f"stepping {ENV_IDS[task]} {args.steps} times ...")
        result["env"][task] = bench_env(task, args.steps)
    print(format_table(result))
    if args.takeover_steps > 0:
        log(f"the simulated human on {len(REFERENCES)} reference policies, both tasks ...")
        result["takeovers"] = bench_takeovers(args.takeover_steps, args.takeover_seeds)
        print(format_takeovers(result["takeovers"], args.takeover_steps, args.takeover_seeds))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0
