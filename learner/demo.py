"""`pvp4real demo --task follow|nav`: learner, actor (fake robot) and teleop (simulated human) as three
processes on this machine, talking over Zenoh on loopback exactly as on a real deployment.

It trains for `--steps` actor ticks, then evaluates the final policy on every sub-task, prints the table and
writes the run folder: config, checkpoint, MCAP record, `results.json`, `curves.png` (takeover rate and success)
and logs.

`--robots N` (a fleet): N fake robots `r0 .. r{N-1}` (world seeds seed, seed+1, ...), each with
its own simulated-human teleop process, share the one learner; `--steps` is their total (each robot
makes steps/N). Per-robot logs and stats are `actor-<id>.log`, `teleop-<id>.log`, `actor-stats-<id>.json`;
`results.json` adds per-robot transitions, takeover rates and weights lag (from the learner's report).
With one robot (the default) the robot is `robot0` and its files have no suffix: `actor.log`, `actor-stats.json`.

The clock (docs/how-it-works.md, the paced clock): by default the learner and the actors run paced
(`--paced`): the fake world advances only once the learner has made each transition's `--utd` updates (by
network and device unless given; at most `--speedup` times real time), so the same seed gives the same
learning whatever the machine's speed or load; the summary says what speed-up that achieved. `--realtime`
runs the fake robots free at `--speedup` (what a real robot does: the learner falls behind on a busy machine;
for latency work).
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
from typing import Any, Literal, NamedTuple

from pvp4real.common.config import ConfigError, Section, UserError, check_device, option, parse_or_exit, to_toml

PROGRESS_EVERY_S = 5.0
MAX_ROBOTS = 16  # processes on one machine: 2 per robot
TELEOP_UP_S = 60.0  # a robot's teleop must show its liveliness token within this before its actor starts


@dataclasses.dataclass
class DemoConfig(Section):
    """pvp4real demo: learner + actor (fake robot) + teleop (simulated human) as three processes, then eval."""

    task: Literal["nav", "follow"] = option("follow", "task to learn")
    steps: int = option(2000, "actor ticks of training, all robots together (the paper: about 2,000)")
    robots: int = option(1, "fake robots, each with its own simulated human, sharing the learner (steps/N each)",
                         ge=1, le=MAX_ROBOTS)
    speedup: float = option(4.0, "fake robot's clock: this many times faster than real time (paced: at most)")
    realtime: bool = option(False, "fake robots run free at --speedup whatever the learner does (a real robot's "
                                   "clock; latency work), not paced by the learner's training")
    embodiment: Literal["coco", "go2"] = option("coco", "fake robot's embodiment profile")
    batch_size: int = option(0, "minibatch N (0: the learner picks by device: the paper's 1024; 64 for nav on a CPU)")
    utd: float = option(0.0, "learner updates per transition: exactly this many when paced, each transition's "
                        "before the clock moves on (a seed's run on any load), at most this many with --realtime "
                        "(0: by network and device, as many as fit in 3/4 of the 200 ms period: learner.log says)",
                        ge=0)
    variant: Literal["pvp4real", "pvp", "bc"] = option("pvp4real", "learning method")
    eval_trials: int = option(20, "evaluation trials per sub-task (nav static and dynamic: hazards met, the paper's)")
    seed: int = option(0, "seed of the world and the networks")
    run_dir: str = option("", "run folder (empty: runs/<time>-<task>)")
    device: str = option("auto", "learner's torch device")
    view: bool = option(True, "serve the learner's live Foxglove view on loopback (--no-view: off)")
    view_port: int = option(8765, "live view's port (taken: any free one; the demo prints which)")

    def rules(self) -> None:
        if self.steps < 10:
            raise ConfigError(f"steps: at least 10, got {self.steps}")
        if self.steps < 10 * self.robots:
            raise ConfigError(f"steps: at least 10 per robot ({10 * self.robots} for {self.robots}), got {self.steps}")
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


class Robot(NamedTuple):
    """One fake robot of the demo: its id, Steps, world seed, and the suffix of its files and processes."""

    id: str
    steps: int
    seed: int
    suffix: str

    def stats_file(self, run_dir: Path) -> Path:
        return run_dir / f"actor-stats{self.suffix}.json"


def fleet(cfg: DemoConfig) -> list[Robot]:
    """`robot0` alone, or r0 .. r{N-1} sharing `steps` (the first ones take the remainder), seeds seed + i."""
    if cfg.robots == 1:
        return [Robot("robot0", cfg.steps, cfg.seed, "")]
    share, extra = divmod(cfg.steps, cfg.robots)
    return [Robot(f"r{i}", share + (i < extra), cfg.seed + i, f"-r{i}") for i in range(cfg.robots)]


def commands(cfg: DemoConfig, run_dir: Path, port: int, view: int = 0) -> dict[str, list[str]]:
    """Every process's command line (the real entry points, through the `pvp4real` dispatcher): the learner,
    then per robot its teleop (`teleop<suffix>`) and its actor (`actor<suffix>`)."""
    hub = f"tcp/127.0.0.1:{port}"
    base = [sys.executable, "-m", "pvp4real.common.cli"]
    paced = [] if cfg.realtime else ["--paced"]
    argv = {"learner": [*base, "learner", "--task", cfg.task, "--listen", hub, "--run-dir", str(run_dir),
                        "--batch-size", str(cfg.batch_size), *utd_flags(cfg), "--variant", cfg.variant,
                        "--seed", str(cfg.seed), "--device", cfg.device, *paced,
                        *(["--view", "--view-port", str(view)] if view else [])]}
    for robot in fleet(cfg):
        argv[f"teleop{robot.suffix}"] = [*base, "teleop", "--device", "simulated", "--robot", robot.id,
                                         "--connect", hub]
        argv[f"actor{robot.suffix}"] = [
            *base, "actor", "--driver", "fake", "--robot", robot.id, "--task", cfg.task, "--embodiment",
            cfg.embodiment, "--connect", hub, "--speedup", str(cfg.speedup), "--max-steps", str(robot.steps),
            "--seed", str(robot.seed), "--wait-learner-s", "30", "--stats-file", str(robot.stats_file(run_dir)),
            "--spool-dir", str(run_dir / f"spool{robot.suffix}"), *paced]
    return argv


def utd_flags(cfg: DemoConfig) -> list[str]:
    """The learner's flags for `--utd`: paced, its own `--utd` (0: it chooses and logs why); free-running
    (`--realtime`), the bound `--utd-max`, the device's default when 0."""
    if not cfg.realtime:
        return ["--utd", f"{cfg.utd:g}"]
    if cfg.utd:
        return ["--utd-max", f"{cfg.utd:g}"]
    from pvp4real.common.config import resolve_device
    from pvp4real.learner.settings import choose

    return ["--utd-max", f"{choose(cfg.task, resolve_device(cfg.device)).utd:g}"]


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


def _progress(cfg: DemoConfig, run_dir: Path, views: dict[str, Any], started: float) -> str:
    from pvp4real.common.protocol import weights_label

    learner = _read_json(run_dir / "stats.json")
    robots = fleet(cfg)
    if len(robots) == 1:
        s = views[robots[0].id].latest
        paced = f" ({s.reason})" if s is not None and s.reason.startswith("paced:") else ""
        shown = (f"robot: {s.steps:5d}/{cfg.steps} steps, {s.mode:7s}, takeover {s.takeover_rate:4.0%}, "
                 f"weights {weights_label(s.weights_version)}{paced}" if s else "robot: not yet")
    else:
        shown = "robots: " + ", ".join(_robot_progress(r, views[r.id].latest, learner.get("robots") or {})
                                       for r in robots)
    return (f"[{time.monotonic() - started:6.1f} s] {shown} | learner: {learner.get('transitions', 0)} transitions, "
            f"{learner.get('updates', 0)} updates, {learner.get('gaps', 0)} gaps")


def _robot_progress(robot: Robot, status: Any, learned: dict[str, Any]) -> str:
    if status is None:
        return f"{robot.id} not yet"
    lag = learned.get(robot.id, {}).get("weights_lag_steps")
    return (f"{robot.id} {status.steps}/{robot.steps} {status.mode} takeover {status.takeover_rate:.0%}"
            + ("" if lag is None else f" lag {lag}"))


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


def _wait_delivered(run_dir: Path, robots: list[Robot], timeout: float) -> None:
    """Until the learner has every Step the actors sent (in flight or spooled at their exit), or `timeout`."""
    sent = sum(_read_json(r.stats_file(run_dir)).get("steps", 0) for r in robots)
    deadline = time.monotonic() + timeout
    while _read_json(run_dir / "stats.json").get("steps", 0) < sent and time.monotonic() < deadline:
        time.sleep(0.2)


def _wait_teleop(session: Any, robot: Robot, run_dir: Path, learner: subprocess.Popen) -> None:
    """Until the robot's teleop holds its liveliness token (an actor may refuse to move without one); the
    learner (the hub the token goes through) must stay up meanwhile."""
    from pvp4real.common import topics
    from pvp4real.common.transport import LivelinessWatch

    keys = [topics.teleop_alive(robot.id, topics.ANY)]
    with contextlib.suppress(ValueError):  # the older per-robot token, while teleops still declare it
        keys.append(topics.robot_alive(robot.id, "teleop"))
    watches = [LivelinessWatch(session, key) for key in keys]
    try:
        deadline = time.monotonic() + TELEOP_UP_S
        while not any(w.alive() for w in watches):
            if learner.poll() is not None:
                raise DemoError(f"the learner exited ({learner.returncode}): {_last_line(run_dir / 'learner.log')} "
                                f"(see {run_dir / 'learner.log'})")
            if time.monotonic() >= deadline:
                log = run_dir / f"teleop{robot.suffix}.log"
                raise DemoError(f"the teleop of {robot.id} did not come up: {_last_line(log)} (see {log})")
            time.sleep(0.05)
    finally:
        for w in watches:
            w.close()


def _start_robots(cfg: DemoConfig, run_dir: Path, argv: dict[str, list[str]], procs: Processes,
                  session: Any) -> dict[str, subprocess.Popen]:
    """Each robot's teleop, then (once the teleop is up) its actor."""
    actors = {}
    for robot in fleet(cfg):
        procs.start(f"teleop{robot.suffix}", argv[f"teleop{robot.suffix}"])
        _wait_teleop(session, robot, run_dir, procs.procs["learner"])
        actors[robot.id] = procs.start(f"actor{robot.suffix}", argv[f"actor{robot.suffix}"])
    return actors


def train(cfg: DemoConfig, run_dir: Path) -> dict[str, Any]:
    """Runs the processes until every actor has made its steps and the learner its updates."""
    from pvp4real.common import topics
    from pvp4real.common.config import NetConfig
    from pvp4real.common.transport import LivelinessWatch, open_session

    port, view = free_port(), view_port(cfg)
    argv = commands(cfg, run_dir, port, view)
    (run_dir / "commands.json").write_text(json.dumps(argv, indent=1))  # how each process was started
    started = time.monotonic()
    robots = fleet(cfg)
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
        views = {r.id: StatusView(session, r.id) for r in robots}
        actors = _start_robots(cfg, run_dir, argv, procs, session)
        driving = time.monotonic()
        next_print = 0.0
        lags: dict[str, list[int]] = {r.id: [] for r in robots}
        while any(a.poll() is None for a in actors.values()):
            if time.monotonic() >= next_print:
                print(_progress(cfg, run_dir, views, started), flush=True)
                _sample_lags(run_dir, lags)
                next_print = time.monotonic() + PROGRESS_EVERY_S
            time.sleep(0.2)
        drive_s = time.monotonic() - driving
        for status in views.values():
            status.close()
        exits = {rid: a.returncode for rid, a in actors.items()}
        print(f"actors done (exit {_exit(exits)}); the learner finishes its updates ...", flush=True)
        _wait_delivered(run_dir, robots, 60.0)
        for robot in robots:
            procs.stop(f"teleop{robot.suffix}", 10.0)
        code = procs.stop("learner", 1800.0)
        print(_progress(cfg, run_dir, views, started), flush=True)
    return {"train_wall_s": time.monotonic() - started, "drive_wall_s": drive_s, "actor_exit": _exit(exits),
            "actor_exits": exits, "learner_exit": code, "lag_samples": lags}


def _sample_lags(run_dir: Path, lags: dict[str, list[int]]) -> None:
    """Each robot's weights lag (Steps) as the learner's stats.json says now (one sample per progress line)."""
    heard = _read_json(run_dir / "stats.json").get("robots") or {}
    for rid, samples in lags.items():
        if rid in heard:
            samples.append(int(heard[rid].get("weights_lag_steps", 0)))


def _exit(codes: dict[str, int | None]) -> int | None:
    """0 when every actor exited 0, else the first other code."""
    return next((c for c in codes.values() if c != 0), 0)


def run(cfg: DemoConfig) -> dict[str, Any]:
    from pvp4real.common.recording import record_files
    from pvp4real.common.sim.evaluate import PER_HAZARD
    from pvp4real.learner.curves import curves_from_records, plot
    from pvp4real.learner.policy_file import evaluate_policy_file
    from pvp4real.learner.service import default_run_dir

    started = time.monotonic()
    run_dir = Path(cfg.run_dir) if cfg.run_dir else default_run_dir(cfg.task)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "demo.toml").write_text(to_toml(cfg))
    fleet_text = f" ({cfg.robots} robots, {cfg.steps // cfg.robots} steps each)" if cfg.robots > 1 else ""
    clock = f"at x{cfg.speedup}" if cfg.realtime else f"paced by the learner (at most x{cfg.speedup})"
    print(f"pvp4real demo: task {cfg.task}, {cfg.steps} steps{fleet_text} {clock}, run folder {run_dir}", flush=True)
    timing = train(cfg, run_dir)
    curves = curves_from_records(record_files(run_dir))
    plot(curves, run_dir / "curves.png", f"PVP4Real demo: {cfg.task}, simulated human")
    print(f"evaluating {run_dir / 'policy.weights'}: {cfg.eval_trials} trials per sub-task ...", flush=True)
    evaluation = evaluate_policy_file(run_dir / "policy.weights", cfg.task, cfg.embodiment, cfg.eval_trials,
                                      progress=lambda line: print("  " + line, flush=True))
    table = {name: row["success_rate"] for name, row in evaluation["subtasks"].items()}
    results = _results(cfg, run_dir, timing, curves, table, time.monotonic() - started)
    results["eval_detail"], results["eval_scoring"] = evaluation["subtasks"], evaluation["scoring"]
    if cfg.task in PER_HAZARD:  # the stricter figure beside the paper's per-trial one
        results["eval_whole_corridor"] = {name: row["whole_rate"] for name, row in evaluation["subtasks"].items()}
    (run_dir / "results.json").write_text(json.dumps(results, indent=1))
    print(format_table(results))
    print(f"run folder: {run_dir}  (results.json, curves.png, view.png, policy.zip, policy.weights, record-*.mcap)")
    return results


def _results(cfg: DemoConfig, run_dir: Path, timing: dict, curves: Any, table: dict, wall_s: float) -> dict:
    from pvp4real.common.sim.evaluate import paper_column

    learner = _read_json(run_dir / "stats.json")
    timing = dict(timing)
    robots = per_robot(cfg, run_dir, learner, timing.pop("lag_samples", {}))
    return {
        "task": cfg.task, "embodiment": cfg.embodiment, "policy": str(run_dir / "policy.weights"), "steps": cfg.steps,
        "n_robots": cfg.robots, "speedup": cfg.speedup, "batch_size": learner.get("batch_size"),
        "share_features": learner.get("share_features"), "device": learner.get("device"),
        "utd": learner.get("utd", learner.get("utd_max")),
        "variant": cfg.variant, **clock(cfg, robots),
        "wall_s": round(wall_s, 1), **{k: round(v, 1) if isinstance(v, float) else v for k, v in timing.items()},
        "training": {"transitions": learner.get("transitions"), "updates": learner.get("updates"),
                     "gaps": learner.get("gaps"), "duplicates": learner.get("duplicates"),
                     "episodes": len(curves.episode_success),
                     "takeover_rate_overall": round(curves.takeover_rate(len(curves.takeover)), 3),
                     "takeover_rate_last_500": round(curves.takeover_rate(500), 3),
                     "weights_version_at_robot": min((r["weights_version_at_robot"] for r in robots.values()),
                                                     default=None),
                     "buffers": learner.get("buffers")},
        "robots": robots, "eval": table, "paper_pvp4real": paper_column(cfg.task, cfg.embodiment),
    }


def per_robot(cfg: DemoConfig, run_dir: Path, learner: dict[str, Any],
              lags: dict[str, list[int]]) -> dict[str, dict[str, Any]]:
    """Per robot: its ticks and Steps sent (ticks + terminal Steps, its actor's stats), and what the learner's
    report says of it."""
    out = {}
    for robot in fleet(cfg):
        actor = _read_json(robot.stats_file(run_dir))
        heard = (learner.get("robots") or {}).get(robot.id, {})
        out[robot.id] = {"ticks": actor.get("ticks"), "steps": actor.get("steps"), "seed": robot.seed,
                         "transitions": heard.get("transitions", 0),
                         "takeover_rate": heard.get("takeover_rate"),
                         "takeover_rate_last_500": heard.get("takeover_rate_last_500"),
                         "weights_lag_steps": heard.get("weights_lag_steps"),
                         "weights_lag_steps_while_driving": _mean_max(lags.get(robot.id, [])),
                         "weights_version_at_robot": actor.get("weights_version"),
                         "drive_s": actor.get("drive_s"), "speedup_achieved": actor.get("speedup_achieved"),
                         "wait_s": (actor.get("pace") or {}).get("wait_s"),
                         "human_late": (actor.get("pace") or {}).get("human_late")}
    return out


def clock(cfg: DemoConfig, robots: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The achieved clock, from the actors' own figures: simulated seconds (ticks / rate, per robot) over the
    longest time an actor's loop drove; with the time the actors waited for the learner and the human."""
    ticks = sum(r.get("ticks") or 0 for r in robots.values())
    drive_s = max((r.get("drive_s") or 0.0 for r in robots.values()), default=0.0)
    from pvp4real.actor.config import ActorConfig

    sim_s = ticks / max(len(robots), 1) / ActorConfig().rate_hz  # the demo's actors run at the default rate
    waits = [r["wait_s"] for r in robots.values() if r.get("wait_s") is not None]
    return {"paced": not cfg.realtime, "ticks": ticks, "actor_drive_s": round(drive_s, 1),
            "speedup_achieved": round(sim_s / drive_s, 2) if drive_s > 0 else None,
            "actor_wait_s": round(sum(waits), 1) if waits else None,
            "human_late": sum(r.get("human_late") or 0 for r in robots.values())}


def clock_line(results: dict[str, Any]) -> str:
    """E.g. "paced clock: 2,000 ticks in 143 s = x2.8 real time (learner-bound)"."""
    achieved = results.get("speedup_achieved")
    if achieved is None:
        return "clock: the actors reported no drive time"
    if not results.get("paced"):
        return f"free clock: {results['ticks']:,} ticks in {results['actor_drive_s']:.0f} s = x{achieved:.1f} real time"
    waited = results.get("actor_wait_s") or 0.0
    # learner-bound when a robot spent most of its drive waiting; else the --speedup cap set the pace
    held = waited / max(results.get("n_robots") or 1, 1) >= 0.5 * results["actor_drive_s"]
    bound = "learner-bound" if held else f"mostly the --speedup cap x{results['speedup']:g}"
    return (f"paced clock: {results['ticks']:,} ticks in {results['actor_drive_s']:.0f} s = x{achieved:.1f} real time "
            f"({bound}); the actors waited {waited:.0f} s for the learner and the human"
            + (f", the human was late {results['human_late']} times" if results.get("human_late") else ""))


def _mean_max(samples: list[int]) -> dict[str, Any]:
    """Mean and max of the lag samples taken while the robots drove (one per progress line)."""
    if not samples:
        return {"mean": None, "max": None, "samples": 0}
    return {"mean": round(sum(samples) / len(samples), 2), "max": max(samples), "samples": len(samples)}


def format_table(results: dict) -> str:
    """`pvp4real eval`'s table (a row per sub-task, the paper's column), then the training's figures."""
    from pvp4real.common.sim.evaluate import format_table as eval_table

    evaluation = {"task": results["task"], "embodiment": results.get("embodiment", "coco"),
                  "policy": results.get("policy", "policy.weights"), "subtasks": results["eval_detail"]}
    t = results["training"]
    robots = results.get("robots") or {}
    rows = "".join(_robot_row(rid, r) for rid, r in robots.items()) if len(robots) > 1 else ""
    return (eval_table(evaluation) + "\n"
            f"takeover rate, last 500 steps: {t['takeover_rate_last_500']:.1%} (overall "
            f"{t['takeover_rate_overall']:.1%}); {t['transitions']} transitions, {t['updates']} updates; "
            f"wall {results['wall_s']:.0f} s" + rows + ("\n" + clock_line(results) if "paced" in results else "")
            + _settings_line(results))


def _settings_line(results: dict) -> str:
    """The training settings the learner chose (by device unless asked), as its log says them."""
    if results.get("batch_size") is None:
        return ""
    cnn = " (one CNN shared by actor and critic)" if results.get("share_features") else ""
    device = results.get("device") or "?"
    utd = f", utd {results['utd']:g}" if results.get("utd") is not None else ""
    return f"\ntraining: N = {results['batch_size']}{cnn}{utd}, device {device} (learner.log says why)"


def _robot_row(rid: str, r: dict[str, Any]) -> str:
    rate = r.get("takeover_rate")
    return (f"\n  {rid}: {r.get('steps')} steps, {r.get('transitions')} transitions, takeover "
            + ("n/a" if rate is None else f"{rate:.1%} (last 500 {r.get('takeover_rate_last_500') or 0:.1%})")
            + f", weights lag {r.get('weights_lag_steps')} steps")


def cli(argv: list[str]) -> int:
    cfg = parse_or_exit(DemoConfig, argv, prog="pvp4real demo")
    results = run(cfg)
    return 0 if results.get("actor_exit") == 0 and results.get("learner_exit") == 0 else 1
