"""`pvp4real bench latency`: the control path's latencies against their targets, over real processes on loopback.

A learner (nav task: the CNN policy) and an actor (fake robot, real time) run as processes; this process
plays the teleop (liveliness token, Takeover at 20 Hz, an engage every `--period-s`) and listens to the
Step stream. Measured (all on this host's monotonic clock, so only valid on loopback):
- takeover engage → velocity command at the fake driver (the actor logs it when the engage is applied);
- weights published (learner's stamp) → swapped in at the actor (live samples only);
- tick jitter: a tick's start minus its schedule;
- Step size on the wire (nav: JPEG RGB + PNG-16 depth of the newest frame);
- Step published → durable at the learner (recorded, flushed: the learner's own stamp), with "published" the
  Step's first arrival at this process (a subscriber on the same host, so a few tenths of a ms late at most);
- the durable watermark's delay: the Step durable at the learner → the first watermark covering it here.
On a deployment the learner runs on another machine; sharing this one, it gets one torch thread and a lower
priority so that its training does not stand in for the robot's own CPU load.
"""

from __future__ import annotations

import json
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pvp4real.bench.common import (
    Column,
    free_endpoint,
    json_option,
    launch,
    learner_option,
    options,
    percentile,
    print_table,
    stop_process,
    write_json,
)
from pvp4real.common.config import option

TARGETS = {"engage_p99_ms": 10.0, "weights_max_ms": 100.0, "jitter_p99_ms": 5.0, "step_mean_kb": 12.0}


@dataclass
class LatencyBench:
    """pvp4real bench latency: the control path's latencies against their targets, over real processes."""

    duration: float = option(40.0, "seconds of measurement")
    period_s: float = option(0.25, "mean time between engage and release")
    batch_size: int = learner_option("batch_size", default=16, doc="learner minibatch (CPU: small)")
    publish_every_s: float = learner_option("publish_every_s", default=0.5, doc="learner's weights period")
    realtime_priority: int = option(0, "the actor's SCHED_FIFO priority (0: normal scheduling, as by default)")
    keep: str = option("", "keep logs and the actor's stats in this folder (empty: a temporary one)")
    json: str = json_option()


class Teleop:
    """A scripted person: engaged for `period_s`, released for `period_s`, re-sent at 20 Hz, changes at once."""

    def __init__(self, session: Any, robot: str, period_s: float) -> None:
        from pvp4real.common import topics, transport

        self.pub = transport.declare_publisher(session, topics.takeover(robot), transport.TAKEOVER)
        self.token = transport.declare_token(session, topics.teleop_alive(robot, "bench-latency"))
        self.robot, self.period_s = robot, period_s
        self.engages = 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _send(self, engaged: bool, seq: int) -> None:
        from pvp4real.common.protocol import Takeover, encode

        a_h = np.array([0.3, 0.1], np.float32) if engaged else np.zeros(2, np.float32)
        self.pub.put(encode(Takeover(robot=self.robot, t=time.monotonic(), seq=seq, engaged=engaged, a_h=a_h,
                                     device="bench", teleop="bench-latency")))

    def _run(self) -> None:
        seq, engaged, next_toggle = 0, False, time.monotonic() + self.period_s
        while not self.stop.is_set():
            now = time.monotonic()
            if now >= next_toggle:
                engaged, next_toggle = not engaged, now + self.period_s * (0.8 + 0.4 * np.random.rand())
                self.engages += int(engaged)
            self._send(engaged, seq)
            seq += 1
            self.stop.wait(min(0.05, max(0.0, next_toggle - time.monotonic())))
        self._send(False, seq)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2)
        self.pub.undeclare()
        self.token.undeclare()


class StepSizes:
    """Every Step's size and first arrival (by delivery seq), and every durable watermark's arrival."""

    def __init__(self, session: Any) -> None:
        from pvp4real.common import topics

        self.sizes: list[int] = []
        self.first_seen: dict[int, float] = {}
        self.marks: list[tuple[float, int]] = []
        self.sub = session.declare_subscriber(topics.step("robot0"), self._on_step)
        self.mark_sub = session.declare_subscriber(topics.durable("default", "robot0"), self._on_mark)

    def _on_step(self, sample: Any) -> None:
        import msgpack

        now = time.monotonic()
        data = sample.payload.to_bytes()
        self.sizes.append(len(data))
        seq = msgpack.unpackb(data, raw=False).get("seq")
        if isinstance(seq, int):
            self.first_seen.setdefault(seq, now)

    def _on_mark(self, sample: Any) -> None:
        import msgpack

        seq = msgpack.unpackb(sample.payload.to_bytes(), raw=False).get("seq")
        if isinstance(seq, int):
            self.marks.append((time.monotonic(), seq))

    def close(self) -> None:
        self.sub.undeclare()
        self.mark_sub.undeclare()


def durability(sizes: StepSizes, learner_stats: dict[str, Any]) -> dict[str, Any]:
    """Published → durable and durable → watermark seen, per Step, in ms (one host: one monotonic clock)."""
    log = learner_stats.get("durable_log", {})
    durable_at = {seq: t for robot, seq, t in zip(log.get("robot", []), log.get("seq", []), log.get("durable", []),
                                                   strict=False) if robot == "robot0"}
    to_durable = [(t - sizes.first_seen[seq]) * 1000 for seq, t in durable_at.items() if seq in sizes.first_seen]
    delays, marks, i, covered = [], sorted(sizes.marks), 0, -1
    for seq in sorted(durable_at):
        while covered < seq and i < len(marks):
            arrived, covered = marks[i][0], max(covered, marks[i][1])
            i += 1
        if covered >= seq:
            delays.append((arrived - durable_at[seq]) * 1000)
    return {"durable_p50_ms": percentile(to_durable, 50), "durable_p99_ms": percentile(to_durable, 99),
            "durable_n": len(to_durable), "watermark_p50_ms": percentile(delays, 50),
            "watermark_p99_ms": percentile(delays, 99), "watermark_n": len(delays)}


def measure(args: LatencyBench, tmp: Path) -> dict[str, Any]:
    from pvp4real.common import topics
    from pvp4real.common.config import NetConfig
    from pvp4real.common.transport import LivelinessWatch, open_session

    hub = free_endpoint()
    learner = launch(["learner", "--task", "nav", "--listen", hub, "--run-dir", str(tmp / "run"), "--batch-size",
                      str(args.batch_size), "--publish-every-s", str(args.publish_every_s), "--device", "cpu"],
                     tmp / "learner.log", background=True)
    try:
        with open_session(NetConfig(connect=[hub])) as session:
            watch = LivelinessWatch(session, topics.learner_alive("default"))
            if not watch.wait(bool, 120):
                raise RuntimeError(f"learner did not start: {(tmp / 'learner.log').read_text()[-2000:]}")
            watch.close()
            sizes, teleop = StepSizes(session), Teleop(session, "robot0", args.period_s)
            actor = launch(["actor", "--driver", "fake", "--task", "nav", "--connect", hub, "--wait-learner-s", "60",
                            "--stats-file", str(tmp / "actor.json"), "--spool-dir", str(tmp / "spool"),
                            "--realtime-priority", str(args.realtime_priority)], tmp / "actor.log")
            teleop.thread.start()
            _progress(args.duration, sizes)
            teleop.close()
            stop_process(actor, timeout=60)
            time.sleep(1.5)  # the last watermarks
            sizes.close()
    finally:
        stop_process(learner, timeout=120)
    figures = _figures(json.loads((tmp / "actor.json").read_text()), sizes.sizes, teleop.engages)
    return {**figures, **durability(sizes, json.loads((tmp / "run" / "stats.json").read_text()))}


def _progress(duration: float, sizes: StepSizes) -> None:
    start = time.monotonic()
    while time.monotonic() - start < duration:
        time.sleep(min(5.0, duration))
        print(f"  [{time.monotonic() - start:5.0f} s / {duration:.0f} s] {len(sizes.sizes)} Steps seen", flush=True)


def _figures(actor: dict[str, Any], sizes: list[int], engages_sent: int) -> dict[str, Any]:
    engage, weights, jitter = actor["engage_latency_ms"], actor["weights_latency_ms"], actor["jitter_ms"][5:]
    return {
        "engage_p50_ms": percentile(engage, 50), "engage_p99_ms": percentile(engage, 99),
        "engage_max_ms": percentile(engage, 100), "engages": len(engage), "engages_sent": engages_sent,
        "weights_p50_ms": percentile(weights, 50), "weights_max_ms": percentile(weights, 100),
        "weights_swaps": len(weights),
        "jitter_p50_ms": percentile(jitter, 50), "jitter_p99_ms": percentile(jitter, 99), "ticks": len(jitter),
        "tick_p50_ms": percentile(actor["tick_ms"], 50), "tick_p99_ms": percentile(actor["tick_ms"], 99),
        "step_mean_kb": float(np.mean(sizes)) / 1000 if sizes else float("nan"), "steps": len(sizes),
    }


COLUMNS = (Column("what", "what"), Column("value", "value"), Column("target", "target"), Column("ok", "ok"),
           Column("detail", "detail", align="<"))


def target_rows(figures: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per figure with a target: its value, the target, and whether it is met."""
    rows = [
        ("takeover engage → driver command p99", "engage_p99_ms", "ms",
         f"p50 {figures['engage_p50_ms']:.2f}, n={figures['engages']}"),
        ("weights published → in use (CNN), max", "weights_max_ms", "ms",
         f"p50 {figures['weights_p50_ms']:.1f}, n={figures['weights_swaps']}"),
        ("tick jitter p99 (5 Hz)", "jitter_p99_ms", "ms", f"p50 {figures['jitter_p50_ms']:.2f}, n={figures['ticks']}"),
        ("Step size on the wire, nav, mean", "step_mean_kb", "KB", f"n={figures['steps']}"),
    ]
    return [{"what": name, "key": key, "value": f"{figures[key]:.2f} {unit}", "target": f"{TARGETS[key]:.0f} {unit}",
             "ok": "yes" if figures[key] <= TARGETS[key] else "NO", "detail": detail}
            for name, key, unit, detail in rows]


def print_report(figures: dict[str, Any]) -> None:
    print_table(COLUMNS, target_rows(figures))
    print(f"Step published → durable at the learner: p50 {figures['durable_p50_ms']:.1f} ms, "
          f"p99 {figures['durable_p99_ms']:.1f} ms (n={figures['durable_n']})")
    print(f"durable → its watermark seen on the robot's host: p50 {figures['watermark_p50_ms']:.1f} ms, "
          f"p99 {figures['watermark_p99_ms']:.1f} ms (n={figures['watermark_n']})")
    print(f"actor tick (sim render + CNN + encode): p50 {figures['tick_p50_ms']:.1f} ms, "
          f"p99 {figures['tick_p99_ms']:.1f} ms")


def cli(argv: list[str]) -> int:
    cfg = options(LatencyBench, "latency", argv)
    print(f"bench latency: learner + actor (nav, CNN, fake robot at 5 Hz) on loopback for {cfg.duration:.0f} s, "
          f"actor {'SCHED_FIFO ' + str(cfg.realtime_priority) if cfg.realtime_priority else 'normal scheduling'}")
    if cfg.keep:
        Path(cfg.keep).mkdir(parents=True, exist_ok=True)
        figures = measure(cfg, Path(cfg.keep))
    else:
        with tempfile.TemporaryDirectory(prefix="pvp4real-bench-") as tmp:
            figures = measure(cfg, Path(tmp))
    print_report(figures)
    write_json(cfg.json, "latency", cfg, figures={**figures, "targets": TARGETS})
    return 0
