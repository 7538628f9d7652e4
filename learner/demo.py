"""`pvp4real demo --task follow|nav`: learner, actor (fake robot) and teleop (simulated human) as three
processes on this machine, talking over Zenoh on loopback exactly as on a real deployment.

It trains for `--steps` actor ticks (the fake robot runs `--speedup` times faster than real time),
then evaluates the final policy on every sub-task, prints the table and writes the run folder:
config, checkpoint, MCAP record, `results.json`, `curves.png` (takeover rate and success) and logs.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Literal

from pvp4real.common.config import ConfigError, UserError, option, parse_or_exit, to_toml

PROGRESS_EVERY_S = 5.0


@dataclasses.dataclass
class DemoConfig:
    """pvp4real demo: learner + actor (fake robot) + teleop (simulated human) as three processes, then eval."""

    task: Literal["nav", "follow"] = option("follow", "task to learn")
    steps: int = option(2000, "actor ticks of training (the paper: about 2,000)")
    speedup: float = option(4.0, "fake robot's clock: this many times faster than real time")
    embodiment: Literal["coco", "go2"] = option("coco", "fake robot's embodiment profile")
    batch_size: int = option(0, "minibatch N (0: the paper's 1024 for follow, 64 for nav on a CPU)")
    utd: float = option(1.0, "learner updates per received transition")
    variant: Literal["pvp4real", "pvp", "bc"] = option("pvp4real", "learning method")
    eval_trials: int = option(20, "evaluation trials per sub-task")
    seed: int = option(0, "seed of the world and the networks")
    run_dir: str = option("", "run folder (empty: runs/<time>-<task>)")
    device: str = option("auto", "learner's torch device")
    view: bool = option(True, "serve the learner's live Foxglove view on loopback (--no-view: off)")
    view_port: int = option(8765, "live view's port (taken: any free one; the demo prints which)")

    def validate(self) -> None:
        from pvp4real.common.config import check_device

        if self.steps < 10:
            raise ConfigError(f"steps: at least 10, got {self.steps}")
        check_device(self.device)


class DemoError(UserError):
    """A process of the demo did not start; the message quotes its log's last line."""


def _last_line(log: Path) -> str:
    try:
        lines = [line for line in log.read_text(errors="replace").splitlines() if line.strip()]
    except OSError:
        return "no log"
    return lines[-1][-300:] if lines else "its log is empty"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _batch(cfg: DemoConfig) -> int:
    if cfg.batch_size:
        return cfg.batch_size
    return 1024 if cfg.task == "follow" else 64  # design §10: the CNN update at N=1024 needs a GPU


def view_port(cfg: DemoConfig) -> int:
    """The live view's port: the asked one if nobody listens there, else any free one (0 when the view is off)."""
    if not cfg.view:
        return 0
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", cfg.view_port))
        except OSError:
            return free_port()
    return cfg.view_port


def commands(cfg: DemoConfig, run_dir: Path, port: int, view: int = 0) -> dict[str, list[str]]:
    """The three processes' command lines (the real entry points, through the `pvp4real` dispatcher)."""
    hub = f"tcp/127.0.0.1:{port}"
    base = [sys.executable, "-m", "pvp4real.common.cli"]
    return {
        "learner": [*base, "learner", "--task", cfg.task, "--listen", hub, "--run-dir", str(run_dir),
                    "--batch-size", str(_batch(cfg)), "--utd-max", str(cfg.utd), "--variant", cfg.variant,
                    "--seed", str(cfg.seed), "--device", cfg.device,
                    *(["--view", "--view-port", str(view)] if view else [])],
        "teleop": [*base, "teleop", "--device", "simulated", "--connect", hub],
        "actor": [*base, "actor", "--driver", "fake", "--task", cfg.task, "--embodiment", cfg.embodiment,
                  "--connect", hub, "--speedup", str(cfg.speedup), "--max-steps", str(cfg.steps),
                  "--seed", str(cfg.seed), "--wait-learner-s", "30",
                  "--stats-file", str(run_dir / "actor-stats.json"), "--spool-dir", str(run_dir / "spool")],
    }


class Processes:
    """Child processes with their logs in the run folder; all stopped on exit (SIGINT, then SIGKILL)."""

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = run_dir
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, argv: list[str]) -> subprocess.Popen:
        log = open(self.run_dir / f"{name}.log", "wb")  # noqa: SIM115 - the child owns it
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.procs[name] = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                            env=env)
        log.close()
        return self.procs[name]

    def stop(self, name: str, timeout: float) -> int | None:
        proc = self.procs.get(name)
        if proc is None or proc.poll() is not None:
            return None if proc is None else proc.returncode
        proc.send_signal(signal.SIGINT)
        try:
            return proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            return proc.wait()

    def __enter__(self) -> Processes:
        return self

    def __exit__(self, *exc: object) -> None:
        for name in list(self.procs):
            self.stop(name, 5.0)


def _read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _progress(cfg: DemoConfig, run_dir: Path, status: Any, started: float) -> str:
    learner = _read_json(run_dir / "stats.json")
    s = status.latest
    robot = (f"robot: {s.steps:5d}/{cfg.steps} steps, {s.mode:7s}, takeover {s.takeover_rate:4.0%}, "
             f"weights v{s.weights_version}" if s else "robot: not yet")
    return (f"[{time.monotonic() - started:6.1f} s] {robot} | learner: {learner.get('transitions', 0)} transitions, "
            f"{learner.get('updates', 0)} updates, {learner.get('gaps', 0)} gaps")


class StatusView:
    """The newest Status of the robot, from the demo's own Zenoh session (how a person would watch it)."""

    def __init__(self, session: Any, robot: str = "robot0") -> None:
        from pvp4real.common import topics

        self.latest: Any = None
        self._sub = session.declare_subscriber(topics.status(robot), self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        from pvp4real.common.protocol import DecodeError, Status, decode

        with contextlib.suppress(DecodeError):
            self.latest = decode(sample.payload.to_bytes(), Status)

    def close(self) -> None:
        self._sub.undeclare()


def _wait_delivered(run_dir: Path, timeout: float) -> None:
    """Until the learner has every Step the actor sent (in flight or spooled at its exit), or `timeout`."""
    sent = _read_json(run_dir / "actor-stats.json").get("steps", 0)
    deadline = time.monotonic() + timeout
    while _read_json(run_dir / "stats.json").get("steps", 0) < sent and time.monotonic() < deadline:
        time.sleep(0.2)


def train(cfg: DemoConfig, run_dir: Path) -> dict[str, Any]:
    """Runs the three processes until the actor has made its steps and the learner its updates."""
    from pvp4real.common import topics
    from pvp4real.common.config import NetConfig
    from pvp4real.common.transport import LivelinessWatch, open_session

    port, view = free_port(), view_port(cfg)
    argv = commands(cfg, run_dir, port, view)
    (run_dir / "commands.json").write_text(json.dumps(argv, indent=1))  # how each process was started
    started = time.monotonic()
    with Processes(run_dir) as procs, open_session(NetConfig(connect=[f"tcp/127.0.0.1:{port}"])) as session:
        procs.start("learner", argv["learner"])
        watch = LivelinessWatch(session, topics.learner_alive("default"))
        if not watch.wait(bool, 120.0):
            raise DemoError(f"the learner did not come up: {_last_line(run_dir / 'learner.log')} "
                            f"(see {run_dir / 'learner.log'})")
        watch.close()
        if view:
            print(f"live view: ws://127.0.0.1:{view} (Foxglove: Open connection > Foxglove WebSocket; "
                  "layout docs/foxglove-layout.json)", flush=True)
        procs.start("teleop", argv["teleop"])
        actor = procs.start("actor", argv["actor"])
        status = StatusView(session)
        next_print = 0.0
        while actor.poll() is None:
            if time.monotonic() >= next_print:
                print(_progress(cfg, run_dir, status, started), flush=True)
                next_print = time.monotonic() + PROGRESS_EVERY_S
            time.sleep(0.2)
        status.close()
        print(f"actor done (exit {actor.returncode}); the learner finishes its updates ...", flush=True)
        _wait_delivered(run_dir, 60.0)
        procs.stop("teleop", 10.0)
        code = procs.stop("learner", 1800.0)
        print(_progress(cfg, run_dir, status, started), flush=True)
    return {"train_wall_s": time.monotonic() - started, "actor_exit": actor.returncode, "learner_exit": code}


def run(cfg: DemoConfig) -> dict[str, Any]:
    from pvp4real.learner.curves import curves_from_records, plot
    from pvp4real.learner.policy_file import evaluate_policy_file
    from pvp4real.learner.service import default_run_dir, record_files

    started = time.monotonic()
    run_dir = Path(cfg.run_dir) if cfg.run_dir else default_run_dir(cfg.task)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "demo.toml").write_text(to_toml(cfg))
    print(f"pvp4real demo: task {cfg.task}, {cfg.steps} steps at x{cfg.speedup}, run folder {run_dir}", flush=True)
    timing = train(cfg, run_dir)
    curves = curves_from_records(record_files(run_dir))
    plot(curves, run_dir / "curves.png", f"PVP4Real demo: {cfg.task}, simulated human")
    print(f"evaluating {run_dir / 'policy.weights'}: {cfg.eval_trials} trials per sub-task ...", flush=True)
    evaluation = evaluate_policy_file(run_dir / "policy.weights", cfg.task, cfg.embodiment, cfg.eval_trials,
                                      progress=lambda line: print("  " + line, flush=True))
    table = {name: row["success_rate"] for name, row in evaluation["subtasks"].items()}
    results = _results(cfg, run_dir, timing, curves, table, time.monotonic() - started)
    results["eval_detail"] = evaluation["subtasks"]
    (run_dir / "results.json").write_text(json.dumps(results, indent=1))
    print(format_table(results))
    print(f"run folder: {run_dir}  (results.json, curves.png, view.png, policy.zip, policy.weights, record-*.mcap)")
    return results


def _results(cfg: DemoConfig, run_dir: Path, timing: dict, curves: Any, table: dict, wall_s: float) -> dict:
    from pvp4real.common.sim.evaluate import paper_column

    learner = _read_json(run_dir / "stats.json")
    actor = _read_json(run_dir / "actor-stats.json")
    return {
        "task": cfg.task, "embodiment": cfg.embodiment, "policy": str(run_dir / "policy.weights"), "steps": cfg.steps,
        "speedup": cfg.speedup, "batch_size": _batch(cfg), "variant": cfg.variant,
        "wall_s": round(wall_s, 1), **{k: round(v, 1) if isinstance(v, float) else v for k, v in timing.items()},
        "training": {"transitions": learner.get("transitions"), "updates": learner.get("updates"),
                     "gaps": learner.get("gaps"), "duplicates": learner.get("duplicates"),
                     "episodes": len(curves.episode_success),
                     "takeover_rate_overall": round(curves.takeover_rate(len(curves.takeover)), 3),
                     "takeover_rate_last_500": round(curves.takeover_rate(500), 3),
                     "weights_version_at_robot": actor.get("weights_version")},
        "eval": table, "paper_pvp4real": paper_column(cfg.task, cfg.embodiment),
    }


def format_table(results: dict) -> str:
    """`pvp4real eval`'s table (a row per sub-task, the paper's column), then the training's figures."""
    from pvp4real.common.sim.evaluate import format_table as eval_table

    evaluation = {"task": results["task"], "embodiment": results.get("embodiment", "coco"),
                  "policy": results.get("policy", "policy.weights"), "subtasks": results["eval_detail"]}
    t = results["training"]
    return (eval_table(evaluation) + "\n"
            f"takeover rate, last 500 steps: {t['takeover_rate_last_500']:.1%} (overall "
            f"{t['takeover_rate_overall']:.1%}); {t['transitions']} transitions, {t['updates']} updates; "
            f"wall {results['wall_s']:.0f} s")


def cli(argv: list[str]) -> int:
    cfg = parse_or_exit(DemoConfig, argv, prog="pvp4real demo")
    results = run(cfg)
    return 0 if results.get("actor_exit") == 0 and results.get("learner_exit") == 0 else 1
