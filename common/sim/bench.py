"""`pvp4real bench sim`: how fast the fake robot is (design §10: an 84×84 RGB-D frame in ≤ 3 ms).

Measures the median time to render one nav frame (scene, ray casting, shading, sensor noise) along an expert's
drive through the corridor, the experts' time per action, and Gymnasium env steps per second for both tasks with
the simulated human inside and random novice actions. Wall-clock numbers: on a shared machine they are noisy.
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

from .envs import ENV_IDS, make_sim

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
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0
