"""Takeovers as the guard receives them: a small strict decoder, one slot per teleop, the sender's clock.

Light on purpose (msgpack and the standard library only): it runs in the guard process, which must not
import OpenCV or torch. `decode_takeover` accepts exactly what `protocol.encode(Takeover(...))` writes and
checks the size before unpacking and msgpack's container limits while unpacking, so nothing large is
ever allocated.

Freshness by the sender's clock (`SenderClock`): per teleop, `offset = arrival - t_sender` (the two clocks'
offset plus this message's delay). The reference is the smallest offset among that teleop's earlier messages
that arrived in the last `WINDOW_S` seconds; a message's estimated age on arrival is `offset - reference`:
how much later it arrived than the best of them. A message composed (or read) before its sender paused and
sent after it carries its old `t`, so its offset is larger by the pause, whatever the sender checked first.
The reference message's own delay `d_ref` is unknown (it is mixed with the clocks' offset): it is taken to be
`ASSUMED_DELAY_S`, so the age judged is `offset - reference + ASSUMED_DELAY_S`.
Bound: the age judged is at most `max(0, d_ref + skew x WINDOW_S - ASSUMED_DELAY_S)` below the true age
(`skew` the clocks' rate difference: 3 ms at 100 ppm): never below it while the sender's best delay of the
window and the drift stay within 5 ms (one host, a LAN). So a pause of any length is seen whole, as long as
one message of the window was timely; a delay that creeps up by less than the deadline over the window
(10 ms/s) is judged against its own recent best.
A teleop's first messages, and the first after a `t` that went back (a restarted or reset clock) or a window
left empty (a sender silent for `WINDOW_S`), have no reference: judged by arrival alone (`ASSUMED_DELAY_S`),
and `judged()` is False until `MIN_HISTORY` earlier messages are in the window (the guard accepts no engage
before).
"""

from __future__ import annotations

import collections
import math
import struct
from dataclasses import dataclass

import msgpack

TAKEOVER_MAX_BYTES = 1024  # protocol.Takeover.MAX_BYTES
MAX_STRING = 256
PROTOCOL_VERSION = 1
FIELDS = frozenset({"k", "v", "robot", "t", "seq", "engaged", "a_h", "device", "estop", "teleop", "sim_seq"})
WINDOW_S = 30.0  # the reference is the best offset of this long: its drift error is skew x 30 s (3 ms at 100 ppm)
BUCKET_S = 1.0  # the window moves in steps of this (WINDOW_S / BUCKET_S numbers kept per teleop)
MIN_HISTORY = 3  # earlier messages in the window before an engage is judged (0.1 s of a 20 Hz stream)
# the window's best message is taken to have been this late (its true delay cannot be told from the clocks'
# offset): loopback's or a LAN's best case plus 3 ms of drift over the window; a sender whose best delay is
# larger is judged younger than it is by the excess
ASSUMED_DELAY_S = 0.005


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
    """One teleop's clock against ours: each message's estimated age on arrival, against the smallest offset
    of its earlier messages in the last `window_s` (kept as the smallest per `bucket_s`: bounded memory)."""

    def __init__(self, window_s: float = WINDOW_S, bucket_s: float = BUCKET_S,
                 assumed_delay_s: float = ASSUMED_DELAY_S) -> None:
        self.window_s, self.bucket_s, self.assumed_delay_s = window_s, bucket_s, assumed_delay_s
        self._buckets: collections.deque[list] = collections.deque()  # [index, smallest offset, count], oldest first
        self.last_t = -math.inf
        self.history = 0  # how many earlier messages the last age was judged against (0: none, by arrival alone)

    def restart(self) -> None:
        """A new clock (a restarted sender): nothing it said before is a reference any more."""
        self._buckets.clear()
        self.last_t = -math.inf

    def age(self, arrival: float, t_sender: float) -> float:
        """The message's age on arrival: its delay beyond the window's best, plus the best's assumed delay
        (without a reference: the assumed delay alone, judged by arrival); then it joins the window."""
        if t_sender < self.last_t:
            self.restart()  # the sender's clock went back: a restart or a reset, a new clock
        index = math.floor(arrival / self.bucket_s)
        keep = int(self.window_s / self.bucket_s)
        while self._buckets and self._buckets[0][0] <= index - keep:
            self._buckets.popleft()
        offset = arrival - t_sender
        self.history = sum(b[2] for b in self._buckets)
        estimate = max(0.0, offset - min(b[1] for b in self._buckets)) if self._buckets else 0.0
        if self._buckets and self._buckets[-1][0] == index:
            self._buckets[-1][1] = min(self._buckets[-1][1], offset)
            self._buckets[-1][2] += 1
        else:
            self._buckets.append([index, offset, 1])
        self.last_t = t_sender
        return estimate + self.assumed_delay_s

    def judged(self) -> bool:
        """Whether the last age had enough history behind it for an engage (`MIN_HISTORY` earlier messages)."""
        return self.history >= MIN_HISTORY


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
