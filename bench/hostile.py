"""`pvp4real bench hostile`: decode time of each hostile payload at its key's limit (common/hostile.py).

Each payload is decoded `--repeat` times (the median and the max are shown) and must be refused. Beside it,
for payloads of at most `--unbounded-max-mb`, the time one unbounded `msgpack.unpackb` call (a decoder that
does not read by the schema) takes to build the same bytes: what reading by the schema saves.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass

import msgpack
import numpy as np

from pvp4real.bench.common import Column, json_option, options, print_table, write_json
from pvp4real.common import hostile
from pvp4real.common import protocol as p
from pvp4real.common.config import option


@dataclass
class HostileBench:
    """pvp4real bench hostile: decode time of each hostile payload at its key's limit."""

    repeat: int = option(20, "decodes of each payload")
    unbounded_max_mb: float = option(3.0, "time the unbounded msgpack.unpackb only on payloads up to this size (it "
                                     "takes seconds and gigabytes on the 33 MB bombs)")
    json: str = json_option()


def _decode_ms(cls: type[p.Message], data: bytes) -> tuple[float, str]:
    t0 = time.perf_counter()
    try:
        p.decode(data, cls)
        reason = "ACCEPTED"
    except p.DecodeError as exc:
        reason = str(exc)
    return (time.perf_counter() - t0) * 1000.0, reason


def _unbounded_ms(data: bytes) -> float:
    t0 = time.perf_counter()
    with contextlib.suppress(Exception):  # malformed on purpose: only its time matters
        msgpack.unpackb(data, raw=False, strict_map_key=False)
    return (time.perf_counter() - t0) * 1000.0


def measure(repeat: int, unbounded_max_mb: float) -> dict[str, dict[str, float | str]]:
    results: dict[str, dict[str, float | str]] = {}
    payloads = hostile.payloads()
    for i, (name, (cls, data)) in enumerate(payloads.items(), 1):
        print(f"  [{i}/{len(payloads)}] {name}", flush=True)
        _decode_ms(cls, data)  # warm: lazy imports (OpenCV for Steps) are not the payload's cost
        runs = [_decode_ms(cls, data) for _ in range(repeat)]
        times = [t for t, _ in runs]
        row: dict[str, float | str] = {"type": cls.__name__, "bytes": float(len(data)), "limit": float(cls.MAX_BYTES),
                                       "decode_ms_median": float(np.median(times)), "decode_ms_max": float(max(times)),
                                       "reason": runs[-1][1]}
        row["unbounded_ms"] = _unbounded_ms(data) if len(data) <= unbounded_max_mb * 1e6 else float("nan")
        results[name] = row
    return results


COLUMNS = (Column("payload", "payload"), Column("bytes", "bytes", ".0f"),
           Column("median ms", "decode_ms_median", ".3f"),
           Column("max ms", "decode_ms_max", ".3f"), Column("unbounded ms", "unbounded_ms", ".1f"),
           Column("refused because", "why", align="<"))


def cli(argv: list[str]) -> int:
    cfg = options(HostileBench, "hostile", argv)
    results = measure(cfg.repeat, cfg.unbounded_max_mb)
    rows = [{"payload": name, **figures} for name, figures in results.items()]
    print_table(COLUMNS, [{**row, "why": str(row["reason"])[:70]} for row in rows])
    write_json(cfg.json, "hostile", cfg, rows)
    accepted = [row["payload"] for row in rows if row["reason"] == "ACCEPTED"]
    if accepted:
        print(f"ACCEPTED (a decoder bug): {accepted}")
        return 1
    return 0
