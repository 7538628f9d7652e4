"""`pvp4real bench link`: the demo's three processes with the robot on a host of its own, behind a shaped link.

The learner and the simulated human run here (the laptop); the actor with the fake robot runs in a network
namespace with a private /dev/shm (bench/netns.py), joined by a veth pair that tbf shapes to `--rate-mbit`
both ways (0: unshaped), with tbf's own byte FIFO (`--queue fifo`) or an fq_codel under it (`--queue
fq_codel`, as Linux's mac80211 queues a WiFi station's traffic). The topology is the README's quick trial:
the learner listens on the laptop's end of the pair, actor and teleop connect to it as clients. Measured:
- Takeover engage: the Takeover's stamp (the teleop's monotonic clock) → the velocity command at the fake
  driver (the actor's guard logs it); namespaces share the host's monotonic clock, so this spans the link;
- Weights: the learner's stamp → swapped in at the actor, and the weights' age while in use (the actor's
  Status stamp minus the publication stamp of the version it names, seen by a subscriber on the laptop);
- safety stops (the guard's), Steps published by the actor against Steps the learner received (lost), the
  actor's spool at the end, and the size and rate of the Weights messages.
Needs root (namespaces, tc); run it with `nice` on a shared box.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pvp4real.bench.common import (
    Column,
    json_option,
    launch,
    learner_option,
    log_line,
    options,
    percentile,
    print_table,
    stop_process,
    write_json,
)
from pvp4real.bench.latency import Teleop
from pvp4real.bench.netns import LaptopAndRobots, RobotHost, why_unavailable
from pvp4real.common.config import LINK_BUFFER_KIB, option

ROBOT = "r0"
PORT = 7447


@dataclass
class LinkBench:
    """pvp4real bench link: learner + simulated human here, the actor in a namespace behind a shaped link."""

    task: Literal["follow", "nav"] = option("follow", "task (nav: the CNN policy's 4.3 MB Weights)")
    rate_mbit: list[float] = option([0.0], "link rate both ways in Mbit/s, one run each (0: unshaped)")
    queue: Literal["fifo", "fq_codel"] = option("fifo", "the link's queue under tbf (fq_codel: where the kernel "
                                                "has it)")
    queue_ms: float = option(100.0, "fifo: tbf's queue in ms at the rate", gt=0)
    duration: float = option(60.0, "seconds of driving per run", gt=0)
    teleop: Literal["simulated", "scripted"] = option(
        "simulated", "simulated: the simulated human as a process (the demo's); scripted: this process engages and "
        "releases every --period-s (bench latency's probe: many engages, for the engage tail)")
    period_s: float = option(0.25, "scripted: mean time between engage and release", gt=0)
    buffer_kb: int = option(LINK_BUFFER_KIB, "every process's TCP send and receive buffers per link, KiB "
                            "(their --link-buffer-kib; 0: the system's autotuning)", ge=0)
    publish_every_s: float = learner_option("publish_every_s")
    batch_size: int = learner_option("batch_size", default=16, doc="learner minibatch (CPU: small)")
    keep: str = option("", "keep logs and stats in this folder (empty: a temporary one)")
    json: str = json_option()


class LaptopWatch:
    """A laptop-side subscriber: each Weights version's publication stamp, and the actor's Status."""

    def __init__(self, session: Any, policy: str = "default") -> None:
        from pvp4real.common import topics

        self.published: dict[int, float] = {}
        self.sizes: list[int] = []
        self.status: list[tuple[float, int, str]] = []  # (actor's stamp, weights version, mode)
        self._lock = threading.Lock()
        self.subs = [session.declare_subscriber(topics.weights(policy), self._on_weights),
                     session.declare_subscriber(topics.status(ROBOT), self._on_status)]

    def _on_weights(self, sample: Any) -> None:
        import msgpack

        data = sample.payload.to_bytes()
        head = msgpack.unpackb(data, raw=False)
        with self._lock:
            self.sizes.append(len(data))
            if isinstance(head.get("version"), int) and isinstance(head.get("t"), float):
                self.published.setdefault(head["version"], head["t"])

    def _on_status(self, sample: Any) -> None:
        import msgpack

        s = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
        with self._lock:
            self.status.append((float(s.get("t", 0.0)), int(s.get("weights_version", -1)), str(s.get("mode"))))

    def ages_ms(self) -> list[float]:
        """The weights' age at each Status: its stamp minus the publication of the version it drives with."""
        with self._lock:
            return [(t - self.published[v]) * 1000 for t, v, _ in self.status if v in self.published]

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()


def start_actor(host: RobotHost, cfg: LinkBench, hub: str, tmp: Path) -> subprocess.Popen:
    argv = [sys.executable, "-m", "pvp4real.common.cli", "actor", "--task", cfg.task, "--robot", ROBOT,
            "--driver", "fake", "--mode", "client", "--connect", hub, "--insecure", "--wait-learner-s", "120",
            "--link-buffer-kib", str(cfg.buffer_kb), "--stats-file", str(tmp / "actor.json"),
            "--spool-dir", str(tmp / "spool")]
    with open(tmp / "actor.log", "wb") as out:
        return subprocess.Popen(host.command(argv), stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"})


def one_run(cfg: LinkBench, rate: float, tmp: Path) -> dict[str, Any]:
    from pvp4real.common.config import NetConfig

    with LaptopAndRobots() as hosts:
        host = hosts.add_robot()
        hosts.shape(rate, cfg.queue, cfg.queue_ms)
        hub = f"tcp/{host.laptop}:{PORT}"
        buffers = ["--link-buffer-kib", str(cfg.buffer_kb)]
        client = ["--mode", "client", "--connect", hub, "--insecure", *buffers]
        learner = launch(["learner", "--task", cfg.task, "--listen", hub, "--insecure", *buffers, "--run-dir",
                          str(tmp / "run"), "--batch-size", str(cfg.batch_size), "--publish-every-s",
                          str(cfg.publish_every_s), "--device", "cpu"], tmp / "learner.log", background=True)
        teleop = actor = None
        try:
            net = NetConfig(mode="client", connect=[hub], insecure=True, link_buffer_kib=cfg.buffer_kb)
            with _open_when_listening(net, learner) as session:
                watch = LaptopWatch(session)
                scripted = Teleop(session, ROBOT, cfg.period_s) if cfg.teleop == "scripted" else None
                if scripted is None:
                    teleop = launch(["teleop", "--robot", ROBOT, "--device", "simulated", *client],
                                    tmp / "teleop.log")
                actor = start_actor(host, cfg, hub, tmp)
                if scripted is not None:
                    scripted.thread.start()
                _drive(cfg.duration, tmp, actor)
                if scripted is not None:
                    scripted.close()
                stop_process(actor, timeout=60)
                watch.close()
        finally:
            for proc in (actor, teleop):
                if proc is not None:
                    stop_process(proc, timeout=30)
            stop_process(learner, timeout=120)
    return figures(json.loads((tmp / "actor.json").read_text()),
                   json.loads((tmp / "run" / "stats.json").read_text()), watch, rate, cfg)


def _open_when_listening(net: Any, learner: subprocess.Popen, timeout: float = 120.0) -> Any:
    """A client session to the learner, once it listens (it imports torch first)."""
    from pvp4real.common.transport import open_session

    deadline = time.monotonic() + timeout
    while True:
        try:
            return open_session(net)
        except Exception:
            if learner.poll() is not None or time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def _drive(duration: float, tmp: Path, actor: subprocess.Popen) -> None:
    """Waits for the first tick (the learner's start), then `duration` seconds of driving."""
    deadline = time.monotonic() + 180
    while "drives with" not in (tmp / "actor.log").read_text():
        if actor.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"actor did not start: {(tmp / 'actor.log').read_text()[-2000:]}")
        time.sleep(0.5)
    start = time.monotonic()
    while time.monotonic() - start < duration and actor.poll() is None:
        time.sleep(min(10.0, duration))
        log_line(f"  [{time.monotonic() - start:4.0f} s / {duration:.0f} s]")


def _p(values: list[float], prefix: str) -> dict[str, float]:
    return {f"{prefix}_p50_ms": percentile(values, 50), f"{prefix}_p99_ms": percentile(values, 99),
            f"{prefix}_max_ms": percentile(values, 100), f"{prefix}_n": len(values)}


def figures(actor: dict[str, Any], learner: dict[str, Any], watch: LaptopWatch, rate: float,
            cfg: LinkBench) -> dict[str, Any]:
    received = learner.get("robots", {}).get(ROBOT, {}).get("steps", 0)
    sizes = watch.sizes
    return {"rate_mbit": rate or None, "queue": cfg.queue if rate else "-", "task": cfg.task, "teleop": cfg.teleop,
            "buffer_kb": cfg.buffer_kb or "auto",
            **_p(actor["engage_latency_ms"], "engage"), **_p(actor["weights_latency_ms"], "weights"),
            **_p(watch.ages_ms(), "age"), "stops": actor["stops"], "steps_published": actor["steps"],
            "steps_received": received, "steps_lost": actor["steps"] - received,
            "spool_pending": actor["spool_pending"], "weights_published": len(sizes),
            "weights_used": actor["weights_accepted"],
            "weights_mb": max(sizes) / 1e6 if sizes else None,
            "weights_mbit_s": sum(sizes) * 8 / 1e6 / cfg.duration if sizes else None}


COLUMNS = (Column("rate", "rate_mbit", "g"), Column("queue", "queue", align="<"), Column("task", "task", align="<"),
           Column("teleop", "teleop", align="<"), Column("buffer", "buffer_kb"),
           Column("engages", "engage_n"), Column("engage p50", "engage_p50_ms", ".1f"),
           Column("p99", "engage_p99_ms", ".1f"),
           Column("max", "engage_max_ms", ".1f"), Column("weights p50", "weights_p50_ms", ".0f"),
           Column("p99", "weights_p99_ms", ".0f"), Column("max", "weights_max_ms", ".0f"),
           Column("age p50", "age_p50_ms", ".0f"), Column("p99", "age_p99_ms", ".0f"),
           Column("used/pub", "used_of_published", align=">"), Column("MB", "weights_mb", ".2f"),
           Column("stops", "stops"), Column("Steps pub/lost", "steps", align=">"),
           Column("spool", "spool_pending"))


def row(f: dict[str, Any]) -> dict[str, Any]:
    return {**f, "used_of_published": f"{f['weights_used']}/{f['weights_published']}",
            "steps": f"{f['steps_published']}/{f['steps_lost']}"}


def cli(argv: list[str]) -> int:
    cfg = options(LinkBench, "link", argv)
    why = why_unavailable()
    if why:
        print(f"pvp4real bench link: {why}", file=sys.stderr)
        return 2
    rows = []
    for rate in cfg.rate_mbit:
        log_line(f"bench link: {cfg.task}, {rate or 'unshaped'} Mbit/s {cfg.queue if rate else ''}, "
                 f"{cfg.duration:.0f} s")
        with contextlib.ExitStack() as stack:
            tmp = Path(cfg.keep) / f"{cfg.task}-{rate:g}-{cfg.queue}" if cfg.keep else \
                Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="pvp4real-link-")))
            tmp.mkdir(parents=True, exist_ok=True)
            rows.append(one_run(cfg, rate, tmp))
        write_json(cfg.json, "link", cfg, rows, partial=len(rows) < len(cfg.rate_mbit))
    print_table(COLUMNS, [row(r) for r in rows])
    print("engage: Takeover stamp -> command at the fake driver; weights: publication -> in use; age: the weights' "
          "age at each Status; ms. Steps pub/lost: published by the actor / not received by the learner.")
    return 0
