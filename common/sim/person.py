"""The person of the following task: walks a script of segments (walk straight or on an arc, stand still)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

ACCEL = 1.5  # m/s², starting to walk
DECEL = 3.0  # m/s², stopping (a sudden stop is sudden)


@dataclasses.dataclass
class Segment:
    kind: str  # "walk" or "stand"
    length_m: float = 0.0  # walk: distance along the path
    speed: float = 0.0  # walk: m/s
    curvature: float = 0.0  # walk: 1/m, + turns left
    duration_s: float = 0.0  # stand: seconds


@dataclasses.dataclass
class Person:
    """Position, heading and speed of the followed person, driven by `script`."""

    x: float
    y: float
    heading: float
    script: list[Segment]
    height: float = 1.75
    half_width: float = 0.25
    speed: float = 0.0
    _index: int = 0
    _progress: float = 0.0  # metres walked or seconds stood in the current segment

    @property
    def finished(self) -> bool:
        return self._index >= len(self.script)

    @property
    def segment(self) -> Segment | None:
        return None if self.finished else self.script[self._index]

    @property
    def velocity(self) -> tuple[float, float]:
        return self.speed * math.cos(self.heading), self.speed * math.sin(self.heading)

    def update(self, dt: float) -> None:
        seg = self.segment
        if seg is None:
            self._brake(dt)
            return
        if seg.kind == "stand":
            self._brake(dt)
            self._progress += dt
            if self._progress >= seg.duration_s:
                self._next()
            return
        self._walk(seg, dt)

    def _walk(self, seg: Segment, dt: float) -> None:
        remaining = seg.length_m - self._progress
        # slow down in time only if the next segment stands (walk → walk keeps the pace)
        nxt = self.script[self._index + 1] if self._index + 1 < len(self.script) else None
        target = seg.speed
        if nxt is None or nxt.kind == "stand":
            target = min(target, math.sqrt(max(0.0, 2 * DECEL * remaining)))
        self.speed = min(target, self.speed + ACCEL * dt) if self.speed < target else max(target,
                                                                                           self.speed - DECEL * dt)
        step = min(self.speed * dt, remaining)
        mid = self.heading + 0.5 * seg.curvature * step
        self.x += step * math.cos(mid)
        self.y += step * math.sin(mid)
        self.heading += seg.curvature * step
        self._progress += step
        if remaining - step <= 1e-6 or (self.speed <= 1e-6 and remaining < 0.05):
            self._next()

    def _brake(self, dt: float) -> None:
        self.speed = max(0.0, self.speed - DECEL * dt)
        self.x += self.speed * math.cos(self.heading) * dt
        self.y += self.speed * math.sin(self.heading) * dt

    def _next(self) -> None:
        self._index += 1
        self._progress = 0.0


# --------------------------------------------------------------------------------------------- scripts
FOLLOW_SCENARIOS = ("train", "straight", "left_curve", "right_curve", "sharp_turn", "sudden_stop")
QUARTER_TURN = math.pi / 2


def eval_script(name: str, rng: np.random.Generator) -> tuple[list[Segment], float]:
    """The script of an evaluation sub-task (the paper's Section V) and the person's initial heading."""
    speed = float(rng.uniform(1.0, 1.3))
    start = [Segment("stand", duration_s=float(rng.uniform(0.6, 1.2)))]
    end = [Segment("stand", duration_s=2.0)]
    if name == "straight":
        return [*start, Segment("walk", 10.0, speed), *end], 0.0
    if name in ("left_curve", "right_curve"):
        sign = 1.0 if name == "left_curve" else -1.0
        arc = Segment("walk", 10.0, speed, sign * QUARTER_TURN / 10.0)  # 10 m turning through 90°
        return [*start, Segment("walk", 2.0, speed), arc, Segment("walk", 2.0, speed), *end], 0.0
    if name == "sharp_turn":  # walks off perpendicular to the robot at once: never seen in training
        sign = float(rng.choice([-1.0, 1.0]))
        return [Segment("stand", duration_s=0.2), Segment("walk", 10.0, speed), *end], sign * QUARTER_TURN
    if name == "sudden_stop":
        first = float(rng.uniform(4.0, 6.0))
        return [*start, Segment("walk", first, speed), Segment("stand", duration_s=float(rng.uniform(2.0, 3.0))),
                Segment("walk", 4.0, speed), *end], 0.0
    raise ValueError(f"follow scenario {name!r}: must be one of {FOLLOW_SCENARIOS}")


def train_script(rng: np.random.Generator) -> tuple[list[Segment], float]:
    """A random walk of straights, gentle curves (radius ≥ 4 m), speed changes and sudden stops."""
    script = [Segment("stand", duration_s=float(rng.uniform(0.5, 1.5)))]
    total_s = script[0].duration_s
    while total_s < float(rng.uniform(18.0, 30.0)):
        seg = _random_segment(rng)
        script.append(seg)
        total_s += seg.duration_s if seg.kind == "stand" else seg.length_m / seg.speed
    script.append(Segment("stand", duration_s=float(rng.uniform(1.0, 2.0))))
    return script, float(rng.uniform(-0.25, 0.25))


def _random_segment(rng: np.random.Generator) -> Segment:
    roll = rng.random()
    speed = float(rng.uniform(0.6, 1.4))
    if roll < 0.35:
        return Segment("walk", float(rng.uniform(2.0, 6.0)), speed)
    if roll < 0.8:
        radius = float(rng.uniform(4.0, 10.0))
        angle = float(rng.uniform(0.3, 1.7))  # up to ~100°
        return Segment("walk", radius * angle, speed, float(rng.choice([-1.0, 1.0])) / radius)
    return Segment("stand", duration_s=float(rng.uniform(1.0, 3.0)))
