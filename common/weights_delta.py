"""Delta Weights: each version after a keyframe as the int8 code differences against the one before.

A keyframe is a full q8 Weights message (v3) whose per-row scales (with headroom: KEYFRAME_LEVELS) stay fixed
until the next keyframe; every version in between is quantised with those scales, so its codes are integers
on the same grid and a version's codes are its base's plus a `WeightsDelta`'s differences, exactly: the
robot's values stay within half a step (of the keyframe's scale) of the learner's float32 ones, however many
deltas it applied.

The learner (`DeltaEncoder`) tracks exactly the codes it last published. It makes a keyframe (fresh scales)
when there is none yet, when the architecture or a tensor's name or shape changed, when a value leaves the
keyframe's grid (a code outside [-127, 127], or a nonzero value in a row whose scale is 0), when a difference
leaves int8, every `keyframe_every` versions, and when the delta would not be under half the full form.

The robot (`apply_delta`) applies a delta only to exactly its base: the version named and the keyframe named;
anything else raises `NoBase` (it fetches the full form from the learner's queryable) or ValueError (malformed).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from pvp4real.common import protocol as p

Codes = dict[str, tuple[np.ndarray, np.ndarray]]  # tensor name -> (int8 codes, float32 per-row scales)
# versions from one keyframe to the next at the most (a minute at 5 Hz): a robot without the base fetches the full
# form at once, so a periodic keyframe only bounds how long a lost base can go unnoticed
KEYFRAME_EVERY = 300
# A keyframe's scales are each row's largest value over 96, not 127: the 31 codes left let the row's values grow
# by 32 % before one leaves the grid (a keyframe), for steps 32 % larger than the plain q8 form's. At 120 (5.8 %) a nav
# run of 40 versions made 11 keyframes off the grid, at 96 two (docs/benchmarks.md, "Weights on the link").
KEYFRAME_LEVELS = 96
MAX_DELTA_SHARE = 0.5  # a delta not under this share of the full form's bytes goes as a keyframe instead


class NoBase(ValueError):  # noqa: N818 (a refusal, not a fault)
    """The robot does not hold the version (and keyframe) a delta applies to."""


def codes_on_grid(a: np.ndarray, scale: np.ndarray) -> np.ndarray | None:
    """The int8 codes of `a` on fixed per-row `scale`s (as int16), or None if a value is off that grid."""
    rows = np.asarray(a, np.float32).reshape(a.shape[0], -1)
    safe = np.where(scale > 0, scale, np.float32(1.0))
    q = np.rint(rows / safe[:, None])
    zero_rows = scale == 0
    if np.abs(q).max(initial=0) > p.Q8_LEVELS or (zero_rows.any() and (rows[zero_rows] != 0).any()):
        return None
    return q.astype(np.int16).reshape(a.shape)


@dataclasses.dataclass
class Published:
    """What the learner last published: its version, keyframe, spec hash and exact codes (the robot's base)."""

    version: int
    keyframe: int
    spec_hash: str
    codes: Codes
    shapes: dict[str, tuple[int, ...]]


class DeltaEncoder:
    """The learner's side: each version as a keyframe or a delta, and always the full form of its codes."""

    def __init__(self, keyframe_every: int = KEYFRAME_EVERY) -> None:
        self.keyframe_every = keyframe_every
        self.last: Published | None = None
        self.keyframes = 0  # keyframes made
        self.deltas = 0  # deltas made
        self.delta_bytes = 0  # all deltas' bytes
        self.keyframe_bytes = 0  # all keyframes' bytes
        self.full_bytes = 0  # the last full form's bytes
        self.reasons: dict[str, int] = {}  # why each keyframe was made

    def encode(self, msg: p.Weights) -> tuple[bytes, bytes]:
        """(what goes on the weights stream, the full q8 form of the same codes for the queryable)."""
        differences, why = self._differences(msg)
        if differences is None:
            return self._keyframe(msg, why)
        codes = {name: (q.astype(np.int8), self.last.codes[name][1]) for name, q in differences.items()}
        full = self._full(msg, codes, self.last.keyframe)
        params = {name: (differences[name] - self.last.codes[name][0]).astype(np.int8) if name in codes else a
                  for name, a in msg.params.items()}
        delta = p.encode(p.WeightsDelta(robot=msg.robot, t=msg.t, seq=msg.seq, policy=msg.policy,
                                        version=msg.version, base=self.last.version, keyframe=self.last.keyframe,
                                        spec=msg.spec, spec_hash=msg.spec_hash, params=params))
        if len(delta) >= MAX_DELTA_SHARE * len(full):
            return self._keyframe(msg, "delta too large")
        self._remember(msg, codes, self.last.keyframe, len(full))
        self.deltas, self.delta_bytes = self.deltas + 1, self.delta_bytes + len(delta)
        return delta, full

    def _differences(self, msg: p.Weights) -> tuple[dict[str, np.ndarray] | None, str]:
        """Each int8 tensor's new codes (int16) on the last keyframe's grid, or None and why a keyframe goes."""
        last = self.last
        if last is None:
            return None, "first"
        if msg.spec_hash != last.spec_hash or {k: v.shape for k, v in msg.params.items()} != last.shapes:
            return None, "architecture"
        if msg.version - last.keyframe >= self.keyframe_every:
            return None, "every"
        out = {}
        for name, (base, scale) in last.codes.items():
            q = codes_on_grid(msg.params[name], scale)
            if q is None:
                return None, "off the grid"
            if np.abs(q - base).max(initial=0) > p.Q8_LEVELS:
                return None, "difference past int8"
            out[name] = q
        return out, ""

    def _keyframe(self, msg: p.Weights, why: str) -> tuple[bytes, bytes]:
        codes = {name: p.quantize_rows(a, KEYFRAME_LEVELS) for name, a in msg.params.items() if p.quantizable(a)}
        full = self._full(msg, codes, msg.version)
        self._remember(msg, codes, msg.version, len(full))
        self.keyframes, self.keyframe_bytes = self.keyframes + 1, self.keyframe_bytes + len(full)
        self.reasons[why] = self.reasons.get(why, 0) + 1
        return full, full

    @staticmethod
    def _full(msg: p.Weights, codes: Codes, keyframe: int) -> bytes:
        return p.encode(dataclasses.replace(msg, codes=codes, keyframe=keyframe), weights_form="q8")

    def _remember(self, msg: p.Weights, codes: Codes, keyframe: int, full_bytes: int) -> None:
        shapes = {k: v.shape for k, v in msg.params.items()}
        self.last = Published(msg.version, keyframe, msg.spec_hash, codes, shapes)
        self.full_bytes = full_bytes

    def report(self) -> dict[str, Any]:
        return {"weights_keyframes": self.keyframes, "weights_deltas": self.deltas,
                "weights_delta_bytes_mean": round(self.delta_bytes / self.deltas) if self.deltas else 0,
                "weights_keyframe_bytes_mean": round(self.keyframe_bytes / self.keyframes) if self.keyframes else 0,
                "weights_full_bytes": self.full_bytes, "weights_keyframe_reasons": dict(self.reasons)}


def holds_base(held: p.Weights | None, delta: p.WeightsDelta) -> bool:
    """Whether `held` (the robot's weights in use, as decoded or rebuilt) is exactly the delta's base."""
    return (held is not None and held.codes is not None and held.version == delta.base
            and held.keyframe == delta.keyframe)


def apply_delta(held: p.Weights | None, delta: p.WeightsDelta) -> p.Weights:
    """The Weights `delta` makes of its base `held`: float32 values, the new codes, v3's keyframe; NoBase if
    `held` is not its base, ValueError naming the first tensor that does not fit the base."""
    if not holds_base(held, delta):
        raise NoBase(f"delta {p.weights_label(delta.version)} applies to {p.weights_label(delta.base)} of keyframe "
                     f"{p.weights_label(delta.keyframe)}, this robot holds "
                     f"{p.weights_label(held.version if held else -1)}"
                     f"{'' if held is None or held.codes else ' (not as q8 codes)'}")
    if delta.spec_hash != held.spec_hash:
        raise ValueError(f"delta {p.weights_label(delta.version)}: spec_hash differs from its base's")
    if set(delta.params) != set(held.params):
        odd = sorted(set(delta.params) ^ set(held.params))[0]
        raise ValueError(f"delta {p.weights_label(delta.version)}: tensor {odd!r} is not in both it and its base")
    params, codes = {}, {}
    for name, value in delta.params.items():
        params[name], pair = _applied(name, value, held)
        if pair is not None:
            codes[name] = pair
    return p.Weights(robot=delta.robot, t=delta.t, seq=delta.seq, policy=delta.policy, version=delta.version,
                     spec=delta.spec, spec_hash=delta.spec_hash, params=params, keyframe=delta.keyframe, codes=codes)


def _applied(name: str, value: np.ndarray, held: p.Weights) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray] | None]:
    base = held.codes.get(name)
    want = held.params[name].shape
    if value.shape != want:
        raise ValueError(f"delta tensor {name!r}: shape {tuple(value.shape)}, its base's is {tuple(want)}")
    if (value.dtype == np.int8) != (base is not None):
        form = "int8 codes" if base is not None else "float32"
        raise ValueError(f"delta tensor {name!r}: its base holds it as {form}, the delta as {value.dtype}")
    if base is None:
        return value, None
    q = base[0].astype(np.int16) + value
    if np.abs(q).max(initial=0) > p.Q8_LEVELS:
        raise ValueError(f"delta tensor {name!r}: a code leaves [-{p.Q8_LEVELS}, {p.Q8_LEVELS}]")
    q8 = q.astype(np.int8)
    out = p.dequantize(q8, base[1])
    if not np.isfinite(out).all():
        raise ValueError(f"delta tensor {name!r}: int8 times scale overflows float32")
    return out, (q8, base[1])
