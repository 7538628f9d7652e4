"""`pvp4real bench fleet`: N fake robots, each with its own simulated human, teach one learner.

Part 1 (follow): `--robots` robots at real time (5 Hz, `--speedup 1`) share one learner for `--steps`
Steps in total (steps/N each), exactly as `pvp4real demo --robots N` runs them (real processes on
loopback); the final policy is evaluated once (`--trials` per sub-task) and set against the
single-robot PVP4Real rows (the paper's, docs/benchmarks.md; and this project's `bench learning` figure, from
docs/benchmarks.md); the robots' driving time is set against one robot making all the Steps at 5 Hz
(steps / 5 s: 400 s for 2,000).

Part 2 (nav, `--nav-steps` per robot, 0 to skip): the same fleet on the RGB-D task, sped up, with a
learner that trains little (`--nav-utd`), for the replay memory per stored step with the robots'
Steps interleaved in one learner (the learner's own `buffers.bytes_per_step`; target ≤ 30 KB).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pvp4real.bench.common import json_option, learner_option, options, write_json
from pvp4real.common.config import option
from pvp4real.learner.demo import DemoConfig, run, train

RATE_HZ = 5.0
TARGET_BYTES = 30 * 1024  # ≤ 30 KB a stored RGB-D step (KB as docs/benchmarks.md counts it: KiB)
# This project's single-robot PVP4Real row: `bench learning --task follow --steps 2000 --seeds 3` (mean, std over
# seeds; docs/benchmarks.md, the utd 1 row of 2026-12-15), takeover rate over the last 500 steps 0.012. A fleet
# meets it where it is within the seed spread: at least mean - 2 std - one trial (0.05 of 20).
MEASURED_SINGLE = {"straight": (1.0, 0.0), "left_curve": (1.0, 0.0), "right_curve": (0.98, 0.02),
                   "sharp_turn": (0.97, 0.05), "sudden_stop": (0.98, 0.02)}
MEASURED_SINGLE_TAKEOVER_LAST_500 = 0.012
ONE_TRIAL = 0.05


@dataclass
class FleetBench:
    """pvp4real bench fleet: N fake robots, each with its own simulated human, teach one learner."""

    robots: int = option(4, "fake robots sharing the learner")
    steps: int = option(2000, "follow: Steps of all robots together")
    speedup: float = option(1.0, "follow: the robots' clock (1: real time)")
    trials: int = option(20, "evaluation trials per sub-task")
    batch_size: int = learner_option("batch_size", default=1024, doc="follow: minibatch N")
    nav_steps: int = option(100, "nav: Steps per robot for the memory figure")
    nav_speedup: float = option(2.0, "nav: the robots' clock")
    nav_utd: float = option(0.05, "nav: learner updates per transition")
    device: str = learner_option("device")
    seed: int = learner_option("seed")
    run_dir: str = option("", "folder of both runs (empty: runs/bench-fleet-<time>)")
    json: str = json_option()


def follow_fleet(args: FleetBench, root: Path) -> dict[str, Any]:
    cfg = DemoConfig(task="follow", steps=args.steps, robots=args.robots, speedup=args.speedup,
                     batch_size=args.batch_size, utd=1.0, eval_trials=args.trials, seed=args.seed,  # as MEASURED_SINGLE
                     run_dir=str(root / "follow"), device=args.device, view=False,
                     realtime=True)  # its point: robots at 5 Hz x speedup, not paced by the learner
    cfg.validate()
    print(f"== follow: {args.robots} robots x {args.steps // args.robots} Steps at x{args.speedup:g} "
          f"({RATE_HZ * args.speedup:g} Hz each), one learner, N = {args.batch_size}", flush=True)
    results = run(cfg)
    single_s = args.steps / (RATE_HZ * args.speedup)
    results["single_robot_drive_s"] = single_s
    results["steps_span_s"] = round(steps_span_s(Path(cfg.run_dir)), 1)
    results["drive_ratio"] = round(results["drive_wall_s"] / single_s, 3)
    results["steps_span_ratio"] = round(results["steps_span_s"] / single_s, 3)
    results["meets_paper"] = all(results["eval"].get(k, 0.0) >= v for k, v in results["paper_pvp4real"].items())
    results["meets_measured_single"] = all(results["eval"].get(k, 0.0) >= mean - 2 * std - ONE_TRIAL
                                           for k, (mean, std) in MEASURED_SINGLE.items() if k in results["eval"])
    return results


def steps_span_s(run_dir: Path) -> float:
    """Seconds from the first Step the learner recorded to the last (its MCAP log times): the fleet's driving."""
    from pvp4real.common.recording import read_records, record_files

    times = [rec.log_time_ns for rec in read_records(record_files(run_dir), schema="Step")]
    return (max(times) - min(times)) / 1e9 if times else 0.0


def nav_memory(args: FleetBench, root: Path) -> dict[str, Any]:
    cfg = DemoConfig(task="nav", steps=args.nav_steps * args.robots, robots=args.robots, speedup=args.nav_speedup,
                     batch_size=8, utd=args.nav_utd, seed=args.seed, run_dir=str(root / "nav"), device=args.device,
                     view=False, realtime=True)
    cfg.validate()
    run_dir = Path(cfg.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    print(f"== nav memory: {args.robots} robots x {args.nav_steps} Steps at x{args.nav_speedup:g}, "
          f"interleaved into one learner (utd {args.nav_utd:g})", flush=True)
    timing = train(cfg, run_dir)
    learner = json.loads((run_dir / "stats.json").read_text())
    buffers = learner["buffers"]
    robots = {rid: r["transitions"] for rid, r in (learner.get("robots") or {}).items()}
    return {"robots": robots, "transitions": learner["fed"], "frames": buffers["frames"],
            "frames_per_step": round(buffers["frames"] / max(1, learner["fed"]), 3),
            "bytes_per_step": buffers["bytes_per_step"], "target_bytes": TARGET_BYTES,
            "meets_target": buffers["bytes_per_step"] <= TARGET_BYTES, "actor_exit": timing["actor_exit"],
            "learner_exit": timing["learner_exit"]}


def table(follow: dict[str, Any] | None, memory: dict[str, Any] | None) -> str:
    lines = []
    if follow:
        paper, ev = follow["paper_pvp4real"], follow["eval"]
        lines += ["", f"fleet of {follow['n_robots']} on follow, {follow['steps']} Steps in total, "
                  f"{follow['eval_detail'][next(iter(ev))]['trials']} trials per sub-task",
                  f"{'sub-task':14}{'fleet':>7}{'paper PVP4Real':>16}{'bench learning (1 robot)':>26}"]
        for name, value in ev.items():
            ref = f"{paper[name]:.2f}" if name in paper else "-"
            lines.append(f"{name:14}{value:>7.2f}{ref:>16}{MEASURED_SINGLE.get(name, (float('nan'), 0))[0]:>26.2f}")
        t = follow["training"]
        lines += [f"meets the paper's PVP4Real row: {follow['meets_paper']}; meets the single-robot bench "
                  f"learning row (within its seed spread): {follow['meets_measured_single']}",
                  f"takeover rate, last 500 Steps: {t['takeover_rate_last_500']:.3f} (overall "
                  f"{t['takeover_rate_overall']:.3f}; single robot, bench learning: "
                  f"{MEASURED_SINGLE_TAKEOVER_LAST_500:.3f})",
                  f"first to last Step at the learner: {follow['steps_span_s']:.0f} s against "
                  f"{follow['single_robot_drive_s']:.0f} s for one robot's {follow['steps']} Steps at 5 Hz (ratio "
                  f"{follow['steps_span_ratio']:.2f}); actors' processes start to exit {follow['drive_wall_s']:.0f} s "
                  f"(ratio {follow['drive_ratio']:.2f}); whole training incl. learner start and final updates "
                  f"{follow['train_wall_s']:.0f} s; {t['updates']} updates"]
        for rid, r in follow["robots"].items():
            lag = r["weights_lag_steps_while_driving"]
            lines.append(f"  {rid}: {r['ticks']} ticks, {r['transitions']} transitions, takeover "
                         f"{r['takeover_rate']:.3f} (last 500 {r['takeover_rate_last_500']:.3f}), weights lag while "
                         f"driving mean {lag['mean']} / max {lag['max']} Steps ({lag['samples']} samples)")
    if memory:
        lines += ["", f"nav, {len(memory['robots'])} robots interleaved: {memory['bytes_per_step'] / 1024:.1f} KiB "
                  f"({memory['bytes_per_step']:.0f} B) per stored step over {memory['transitions']} transitions "
                  f"({memory['frames_per_step']:.3f} frames a step); target <= {TARGET_BYTES / 1024:.0f} KiB: "
                  f"{'met' if memory['meets_target'] else 'NOT met'}"]
    return "\n".join(lines)


def cli(argv: list[str]) -> int:
    cfg = options(FleetBench, "fleet", argv)
    root = Path(cfg.run_dir) if cfg.run_dir else Path("runs") / f"bench-fleet-{time.strftime('%Y%m%d-%H%M%S')}"
    root.mkdir(parents=True, exist_ok=True)
    follow = follow_fleet(cfg, root) if cfg.steps else None  # prints the eval table as the demo does
    memory = nav_memory(cfg, root) if cfg.nav_steps else None
    print(table(follow, memory))
    rows = [{"robot": rid, **r} for rid, r in (follow or {}).get("robots", {}).items()]
    write_json(cfg.json, "fleet", cfg, rows, {"follow": follow, "nav_memory": memory})
    ok = [r for r in (follow, memory) if r]
    return 0 if all(r["actor_exit"] == 0 and r["learner_exit"] == 0 for r in ok) else 1
