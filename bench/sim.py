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

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from pvp4real.bench.common import Column, json_option, log_line, options, print_table, write_json
from pvp4real.common.config import option
from pvp4real.common.sim.envs import ENV_IDS, Pvp4RealEnv, make_sim
from pvp4real.common.sim.human import REASONS

TARGET_RENDER_MS = 3.0


@dataclass
class SimBench:
    """pvp4real bench sim: how fast the fake robot is, and what the simulated human's rule costs reference policies."""

    frames: int = option(500, "nav frames to render")
    steps: int = option(1000, "env steps per task")
    takeover_steps: int = option(1000, "training steps per reference policy, seed and task (0: skip the takeover "
                                 "table)")
    takeover_seeds: int = option(3, "seeds of each reference policy")
    json: str = json_option()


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


def print_takeovers(rows: list[dict[str, Any]], steps: int, seeds: int) -> None:
    print(f"simulated human on reference policies ({steps} steps x {seeds} seeds): takeover rate, and the share "
          "of steps engaged for each reason")
    columns = [Column("task", "task"), Column("policy", "policy", align="<"), Column("takeover", "takeover"),
               *(Column(why, why, ".3f") for why in REASONS)]
    print_table(columns, [{**r, "takeover": f"{r['takeover_rate']:.3f}±{r['takeover_std']:.3f}"} for r in rows])


def bench_follow_expert(steps: int) -> float:
    sim = make_sim("follow")
    times = []
    while len(times) < steps:
        if sim.done:
            sim.reset()
        times.append(_timed(sim.expert_action))
        sim.step(sim.expert_action())
    return float(np.median(times) * 1e3)


def print_speed(r: dict[str, Any]) -> None:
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
    columns = (Column("what", "what"), Column("measured", "measured"), Column("target / note", "note", align="<"))
    print_table(columns, [{"what": a, "measured": b, "note": c} for a, b, c in rows])
    verdict = "meets" if render["median_ms"] <= TARGET_RENDER_MS else "MISSES"
    print(f"render {verdict} the {TARGET_RENDER_MS:.0f} ms target (wall clock on a shared machine: noisy)")


def env_rows(result: dict[str, Any]) -> list[dict[str, Any]]:
    return [{"what": "env", "task": task, **figures} for task, figures in result["env"].items()]


def takeover_rows(takeovers: dict[str, dict[str, dict[str, float]]]) -> list[dict[str, Any]]:
    return [{"what": "takeovers", "task": task, "policy": policy, **row}
            for task, rows in takeovers.items() for policy, row in rows.items()]


def cli(argv: list[str]) -> int:
    cfg = options(SimBench, "sim", argv)
    log_line(f"rendering {cfg.frames} nav frames ...")
    result: dict[str, Any] = {"render": bench_render(cfg.frames)}
    log_line("timing the follow expert ...")
    result["follow_expert_median_ms"] = bench_follow_expert(min(cfg.steps, 500))
    result["env"] = {}
    for task in ("nav", "follow"):
        log_line(f"stepping {ENV_IDS[task]} {cfg.steps} times ...")
        result["env"][task] = bench_env(task, cfg.steps)
    print_speed(result)
    rows = env_rows(result)
    if cfg.takeover_steps > 0:
        log_line(f"the simulated human on {len(REFERENCES)} reference policies, both tasks ...")
        takeovers = takeover_rows(bench_takeovers(cfg.takeover_steps, cfg.takeover_seeds))
        print_takeovers(takeovers, cfg.takeover_steps, cfg.takeover_seeds)
        rows += takeovers
    figures = {"render": result["render"], "follow_expert_median_ms": result["follow_expert_median_ms"],
               "target_render_ms": TARGET_RENDER_MS}
    write_json(cfg.json, "sim", cfg, rows, figures)
    return 0
