"""Takeovers as the guard receives them: a small strict decoder, one slot per teleop, the sender's clock.

Light on purpose (msgpack and the standard library only): it runs in the guard process, which must not
import OpenCV or torch. `decode_takeover` accepts exactly what `protocol.encode(Takeover(...))` writes and
checks the size before unpacking and msgpack's container limits while unpacking, so nothing large is
ever allocated.

Freshness by the sender's clock: per teleop, `offset = arrival - t_sender` (clock offset plus
this message's delay). `SenderClock` keeps a reference, the smallest offset seen, allowed to rise by at
most `RISE_PER_S` seconds per second (so a permanent change of route or a drifting clock is forgotten
slowly); a message's estimated age on arrival is `offset - reference`. A message composed before a freeze
and sent after it has an offset larger by the freeze, so it arrives already old.
Bound: the estimate is at most `d_min + RISE_PER_S * gap` below the true age (`d_min` the smallest delay
seen, `gap` the time since that teleop's previous message), never above it; the first message of a new
teleop is judged by arrival alone (its estimated age is 0).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import msgpack

TAKEOVER_MAX_BYTES = 1024  # protocol.Takeover.MAX_BYTES
MAX_STRING = 256
PROTOCOL_VERSION = 1
FIELDS = frozenset({"k", "v", "robot", "t", "seq", "engaged", "a_h", "device", "estop", "teleop", "sim_seq"})
RISE_PER_S = 0.01  # the reference offset may rise 10 ms per second: forgets a slower route in ~30 s per 0.3 s


class TakeoverError(ValueError):
    """A payload on the takeover key that is not a valid Takeover (the message says why)."""


@dataclass(frozen=True)
class TakeoverMsg:
    """A decoded Takeover (the fields the guard uses)."""

    robot: str
    t: float
    seq: int
    engaged: bool
    a_h: tuple[float, float]
    estop: bool
    teleop: str
    device: str = ""
    sim_seq: int = -1  # the SimState seq this decision answers (the simulated human; -1 from a person's device)


def _str(name: str, value: object) -> str:
    if not isinstance(value, str) or len(value) > MAX_STRING:
        raise TakeoverError(f"{name}: expected a string of at most {MAX_STRING} characters")
    return value


def _a_h(value: object) -> tuple[float, float]:
    if not isinstance(value, dict) or set(value) != {"dtype", "shape", "data"}:
        raise TakeoverError("a_h: expected an array map with keys dtype, shape, data")
    if value["dtype"] != "float32" or value["shape"] != [2] or not isinstance(value["data"], bytes) \
            or len(value["data"]) != 8:
        raise TakeoverError("a_h: expected float32[2]")
    a = struct.unpack("<2f", value["data"])
    if not all(math.isfinite(x) and abs(x) <= 1.0 for x in a):
        raise TakeoverError("a_h: non-finite or outside [-1, 1]")
    return a[0], a[1]


def decode_takeover(data: bytes) -> TakeoverMsg:
    """Bytes → TakeoverMsg, or TakeoverError; sizes and container lengths are bounded before allocation."""
    if len(data) > TAKEOVER_MAX_BYTES:
        raise TakeoverError(f"payload: {len(data)} bytes exceeds {TAKEOVER_MAX_BYTES}")
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True, max_str_len=MAX_STRING, max_bin_len=64,
                              max_array_len=8, max_map_len=16, max_ext_len=0)
    except Exception as exc:  # msgpack raises several types for malformed input
        raise TakeoverError(f"payload: not msgpack ({type(exc).__name__})") from None
    if not isinstance(obj, dict) or set(obj) != FIELDS:
        raise TakeoverError("payload: not a Takeover map (wrong or missing fields)")
    if obj["k"] != "Takeover" or obj["v"] != PROTOCOL_VERSION:
        raise TakeoverError(f"k/v: expected Takeover v{PROTOCOL_VERSION}, got {obj['k']!r} v{obj['v']!r}")
    t, seq = obj["t"], obj["seq"]
    if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t):
        raise TakeoverError("t: expected a finite number")
    if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq < 2**63:
        raise TakeoverError("seq: expected a non-negative integer")
    if not isinstance(obj["engaged"], bool) or not isinstance(obj["estop"], bool):
        raise TakeoverError("engaged/estop: expected true/false")
    sim_seq = obj["sim_seq"]
    if isinstance(sim_seq, bool) or not isinstance(sim_seq, int) or not -1 <= sim_seq < 2**63:
        raise TakeoverError("sim_seq: expected an integer >= -1")
    return TakeoverMsg(robot=_str("robot", obj["robot"]), t=float(t), seq=seq, engaged=obj["engaged"],
                       a_h=_a_h(obj["a_h"]), estop=obj["estop"], teleop=_str("teleop", obj["teleop"]),
                       device=_str("device", obj["device"]), sim_seq=sim_seq)


class SenderClock:
    """One teleop's clock against ours: the estimated age of each of its messages on arrival."""

    def __init__(self, rise_per_s: float = RISE_PER_S) -> None:
        self.rise_per_s = rise_per_s
        self.reference = math.inf
        self.last_arrival = -math.inf

    def age(self, arrival: float, t_sender: float) -> float:
        offset = arrival - t_sender
        allowed = self.reference + self.rise_per_s * max(0.0, arrival - self.last_arrival)
        self.reference = min(offset, allowed)
        self.last_arrival = arrival
        return offset - self.reference


class RateLimit:
    """A token bucket: `take(now)` is False once more than `rate_hz` messages a second (burst `burst`) arrive."""

    def __init__(self, rate_hz: float, burst: float) -> None:
        self.rate_hz, self.burst = rate_hz, burst
        self.tokens, self.at = burst, -math.inf

    def take(self, now: float) -> bool:
        self.tokens = min(self.burst, self.tokens + (now - self.at) * self.rate_hz) if self.at > -math.inf \
            else self.burst
        self.at = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False
