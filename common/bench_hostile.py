"""`pvp4real bench hostile`: decode time of each hostile payload at its key's limit (common/hostile.py).

Each payload is decoded `--repeat` times (the median and the max are shown) and must be refused. Beside it,
for payloads of at most `--unbounded-max-mb`, the time one unbounded `msgpack.unpackb` call (what the
decoder did before it read by the schema) takes to build the same bytes.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import time
from pathlib import Path

import msgpack
import numpy as np

from pvp4real.common import hostile
from pvp4real.common import protocol as p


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


def print_table(results: dict[str, dict[str, float | str]]) -> None:
    print(f"{'payload':<30} {'bytes':>10} {'median ms':>10} {'max ms':>8} {'unbounded ms':>13}  refused because")
    for name, r in results.items():
        print(f"{name:<30} {r['bytes']:>10.0f} {r['decode_ms_median']:>10.3f} {r['decode_ms_max']:>8.3f} "
              f"{r['unbounded_ms']:>13.1f}  {str(r['reason'])[:70]}")


def cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="pvp4real bench hostile", description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=20, help="decodes of each payload")
    parser.add_argument("--unbounded-max-mb", type=float, default=3.0,
                        help="time the unbounded msgpack.unpackb only on payloads up to this size (it takes seconds "
                             "and gigabytes on the 33 MB bombs)")
    parser.add_argument("--json", type=Path, default=None, help="write the figures to this file")
    args = parser.parse_args(argv)
    results = measure(args.repeat, args.unbounded_max_mb)
    print_table(results)
    accepted = [name for name, r in results.items() if r["reason"] == "ACCEPTED"]
    if args.json:
        args.json.write_text(json.dumps({"repeat": args.repeat, "results": results}, indent=2))
    if accepted:
        print(f"ACCEPTED (a decoder bug): {accepted}")
        return 1
    return 0
