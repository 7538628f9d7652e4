"""`pvp4real bench codec`: bytes on the wire and encode/decode time of every message type.

The RGB-D Step is measured on frames rendered by the fake world along a driven episode (not a blank
image), since JPEG and PNG sizes depend on what the picture holds. Weights are measured in each wire form
(`bench/weights_wire.py`): bytes, the largest action error of the decoded policy on fake-robot observations,
and the link budget they make, for 1 and 4 robots.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pvp4real.bench import weights_wire
from pvp4real.bench.common import Column, json_option, options, print_table, write_json
from pvp4real.common import protocol as p
from pvp4real.common.config import option
from pvp4real.common.sim import make_sim


@dataclass
class CodecBench:
    """pvp4real bench codec: bytes on the wire and encode/decode time of every message type."""

    steps: int = option(300, "RGB-D Steps rendered and encoded")
    seed: int = option(0, "seed of the fake world")
    jpeg_quality: int = option(90, "JPEG quality of the RGB frame")
    repeat: int = option(200, "timing repetitions per message type")
    observations: int = option(2000, "fake-robot observations per task the Weights forms' actions are compared on",
                               ge=1)
    nav_weights: str = option("", "the nav policy.weights file to measure (empty: random weights, actions spread)")
    follow_weights: str = option("", "the follow policy.weights file to measure (empty: random, actions spread)")
    json: str = json_option()


def rgbd_steps(count: int, seed: int, jpeg_quality: int) -> list[bytes]:
    """Encoded Steps of a nav episode driven by the expert (reset when it ends)."""
    sim = make_sim("nav", seed=seed)
    frame, out = sim.reset(seed=seed), []
    for index in range(count):
        action = sim.expert_action()
        msg = p.Step(robot="bench", t=time.monotonic(), seq=index, episode=f"bench-{seed}", index=index,
                     a_n=action, a_h=None, weights_version=1, tick_ms=1.0, rgb=frame["rgb"], depth=frame["depth"])
        out.append(p.encode(msg, jpeg_quality=jpeg_quality))
        frame = sim.step(action)
        if sim.outcome is not None:
            frame = sim.reset(seed=seed + index + 1)
    return out


def _median_us(fn: Callable[[], object], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e6)


def _small_messages() -> dict[str, p.Message]:
    zeros2 = np.zeros(2, np.float32)
    return {
        "Takeover": p.Takeover(robot="r0", t=1.0, seq=1, engaged=True, a_h=zeros2, device="gamepad"),
        "Status": p.Status(robot="r0", t=1.0, seq=1, mode="agent", weights_version=3, steps=10),
        "SimState": p.SimState(robot="r0", t=1.0, seq=1, task="nav", pose=np.zeros(3), twist=np.zeros(2),
                               a_n=zeros2, expert_action=zeros2, obstacles=np.zeros((8, 3)), people=np.zeros((3, 4))),
    }


def _row(sizes: list[int], msg: p.Message, data: bytes, jpeg_quality: int, repeat: int) -> dict[str, float]:
    cls = type(msg)
    return {
        "bytes_mean": float(np.mean(sizes)), "bytes_p95": float(np.percentile(sizes, 95)),
        "bytes_max": float(np.max(sizes)),
        "encode_us": _median_us(lambda: p.encode(msg, jpeg_quality), repeat),
        "decode_us": _median_us(lambda: p.decode(data, cls), repeat),
    }


def measure(count: int, seed: int, jpeg_quality: int, repeat: int) -> dict[str, dict[str, float]]:
    steps = rgbd_steps(count, seed, jpeg_quality)
    middle = steps[len(steps) // 2]
    results = {"Step (RGB-D)": _row([len(b) for b in steps], p.decode(middle, p.Step), middle, jpeg_quality, repeat)}
    for name, msg in _small_messages().items():
        data = p.encode(msg)
        results[name] = _row([len(data)], msg, data, jpeg_quality, repeat)
    results["Step (RGB-D)"]["naive_stack_bytes"] = float(2 * 84 * 84 * 20 * 4)  # float32 (s, s') stacks
    return results


COLUMNS = (Column("message", "message"), Column("mean B", "bytes_mean", ".0f"), Column("p95 B", "bytes_p95", ".0f"),
           Column("max B", "bytes_max", ".0f"), Column("encode us", "encode_us", ".0f"),
           Column("decode us", "decode_us", ".0f"))


WEIGHTS_COLUMNS = (Column("weights", "message"), Column("bytes", "bytes", ".0f"),
                   Column("max |da|", "max_action_error", ".5f"), Column("encode ms", "encode_ms", ".1f"),
                   Column("decode ms", "decode_ms", ".1f"), Column("pub/s", "pub_hz", ".0f"),
                   Column("Mbit/s 1 robot", "mbit_1", ".2f"), Column("Mbit/s 4", "mbit_4", ".2f"),
                   Column(f"ms at {weights_wire.LINK_MBIT:.0f} Mbit/s", "link_ms_1", ".0f"),
                   Column("4 robots", "link_ms_4", ".0f"), Column("1 in flight: pub/s", "gated_hz_1", ".2f"),
                   Column("4 robots", "gated_hz_4", ".2f"),
                   Column(f"max {weights_wire.CAP_MBIT:.0f} Mbit/s: pub/s", "capped_hz_1", ".2f"),
                   Column("Mbit/s", "capped_mbit_1", ".2f"), Column("4 robots: pub/s", "capped_hz_4", ".2f"),
                   Column("Mbit/s", "capped_mbit_4", ".2f"))


def measure_weights(cfg: CodecBench) -> list[dict[str, object]]:
    rows = []
    for task, path in (("follow", cfg.follow_weights), ("nav", cfg.nav_weights)):
        msg = weights_wire.read_policy(path) if path else weights_wire.spread_policy(task, cfg.seed)
        obs = weights_wire.fake_observations(task, cfg.observations, cfg.seed)
        rows += [{**row, "policy": path or "random (spread)"}
                 for row in weights_wire.measure(task, msg, obs, max(1, cfg.repeat // 10))]
    return rows


def cli(argv: list[str]) -> int:
    cfg = options(CodecBench, "codec", argv)
    results = measure(cfg.steps, cfg.seed, cfg.jpeg_quality, cfg.repeat)
    rows = [{"message": name, **figures} for name, figures in results.items()]
    print_table(COLUMNS, rows)
    weights = measure_weights(cfg)
    print()
    print_table(WEIGHTS_COLUMNS, weights)
    write_json(cfg.json, "codec", cfg, rows + weights)
    return 0
