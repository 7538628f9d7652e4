"""`pvp4real bench safety`: stop latency after a stale takeover, quiet and under hostile load (docs/benchmarks.md).

Real processes on loopback: an actor (fake robot, real time), a scripted person (`person` role: its own
teleop token, Takeovers at 20 Hz, engaged) and, per row, a load: a hostile publisher (`hostile` role:
random bytes, container bombs at each key's size limit, weights with absurd specs and shapes, image
decompression bombs, a takeover flood from other teleops, as fast as it can) or busy-loop processes on
every core. Each trial: the person holds the takeover, the robot follows its a_h, then the person is
frozen (SIGSTOP); measured is the last Takeover it sent → the first zero command in the fake robot's motor
register (both on this host's monotonic clock). Target: max <= deadline + 50 ms in every row.
Tick jitter of the actor's control loop under the same load comes from its stats file (nan: fewer than
six ticks, the loop was starved, e.g. by decoding container bombs under the actor's interpreter lock).

The processes and the trial are the rig's (`bench/rig.py`), which the safety tests use too.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pvp4real.bench.common import Column, json_option, options, percentile, print_table, write_json
from pvp4real.bench.rig import HOSTILE_KINDS, Rig, load
from pvp4real.common.config import ConfigError, option

TARGET_MARGIN_S = 0.05
ROWS = {"quiet": [], "random bytes": ["random"], "container bombs": ["bombs"], "absurd weights": ["weights"],
        "decompression bombs": ["images"], "takeover flood": ["flood"], "all hostile": list(HOSTILE_KINDS),
        "every core busy": ["busy"]}


@dataclass
class SafetyBench:
    """pvp4real bench safety: stop latency after a stale takeover, quiet and under hostile load."""

    trials: int = option(6, "stale takeovers per row (default run: ~3 min)")
    rows: list[str] = option(list(ROWS), "which rows (comma-separated names)")
    deadline_s: float = option(0.3, "the actor's takeover deadline")
    busy: int = option(os.cpu_count() or 2, "busy-loop processes (busy row)")
    bomb_cap: int = option(1 << 21, "largest container bomb (bytes)")
    json: str = json_option()

    def validate(self) -> None:
        unknown = [name for name in self.rows if name not in ROWS]
        if unknown:
            raise ConfigError(f"rows: unknown {unknown}; known: {', '.join(ROWS)}")


def run_row(name: str, kinds: list[str], args: SafetyBench, tmp: Path) -> dict[str, Any]:
    folder = tmp / name.replace(" ", "-")
    folder.mkdir(parents=True, exist_ok=True)
    rig = Rig(folder, args.deadline_s)
    try:
        load(rig, kinds, args.busy, args.bomb_cap)
        latencies = []
        for i in range(args.trials):
            latencies.append(rig.trial())
            print(f"  {name}: trial {i + 1}/{args.trials}: {latencies[-1] * 1000:.0f} ms", flush=True)
    finally:
        stats = rig.close()
    jitter = stats.get("jitter_ms", [])[5:]
    ms = np.array(latencies) * 1000
    return {"row": name, "trials": len(ms), "stop_p50_ms": float(np.percentile(ms, 50)),
            "stop_p99_ms": float(np.percentile(ms, 99)), "stop_max_ms": float(ms.max()),
            "jitter_p50_ms": percentile(jitter, 50), "jitter_p99_ms": percentile(jitter, 99),
            "engage_p50_ms": percentile(stats.get("engage_latency_ms", []), 50),
            "engage_p99_ms": percentile(stats.get("engage_latency_ms", []), 99),
            "ticks": stats.get("ticks", 0), "takeovers": stats.get("takeovers", {}),
            "actor_exit": stats.get("exit_code")}


COLUMNS = (Column("load", "row"), Column("n", "trials"), Column("p50 ms", "stop_p50_ms", ".1f"),
           Column("p99 ms", "stop_p99_ms", ".1f"), Column("max ms", "stop_max_ms", ".1f"),
           Column("ok", "ok", align="<"),
           Column("jit p50", "jitter_p50_ms", ".2f"), Column("jit p99", "jitter_p99_ms", ".2f"),
           Column("ticks", "ticks"), Column("engage p99", "engage_p99_ms", ".2f"))


def print_report(rows: list[dict[str, Any]], deadline_s: float) -> None:
    target = (deadline_s + TARGET_MARGIN_S) * 1000
    print(f"stale takeover → zero at the fake base (target max <= {target:.0f} ms); tick jitter at 5 Hz")
    print_table(COLUMNS, [{**r, "ok": "yes" if r["stop_max_ms"] <= target else "NO"} for r in rows])


def cli(argv: list[str]) -> int:
    cfg = options(SafetyBench, "safety", argv)
    print(f"bench safety: {len(cfg.rows)} rows x {cfg.trials} trials (actor + person + load on loopback)", flush=True)
    with tempfile.TemporaryDirectory(prefix="pvp4real-bench-safety-") as tmp:
        rows = [run_row(name, ROWS[name], cfg, Path(tmp)) for name in cfg.rows]
    print_report(rows, cfg.deadline_s)
    write_json(cfg.json, "safety", cfg, rows, {"target_max_ms": (cfg.deadline_s + TARGET_MARGIN_S) * 1000})
    return 0
