"""The simulated human: takes over when the novice's action is unlikely under the expert, or when a person
watching the robot would: it stalls, or it is about to hit something (docs/how-it-works.md, "The simulated human").

π_E(·|s) = N(μ_E(s), diag(σ²)) over both action dimensions (throttle, steer); the person engages when
π_E(a_n|s) < ε and then gives μ_E (clipped to [-1, 1]). With the paper's σ = (0.46, 0.14) and ε = 0.05 the peak
density is 2.47, so the person lets the novice drive while it stays within about 2.8 σ of the expert (Mahalanobis).
That rule alone cannot see a robot that does nothing: throttle 0 against the expert's cruising 0.6 is 1.3 σ.
So the person also takes over when the robot has moved less than `STALL_M` in the last `STALL_S` while the
expert would drive (throttle ≥ `DRIVES_THROTTLE`) and the novice would not, and when the novice's action, kept up,
would touch a wall, an obstacle or a person within `TTC_S` (people predicted at their velocity). The density rule
is decided per step, as the paper's; a takeover for a stall or a near miss holds the stick `HOLD_STEPS` (a second),
as a person who grabbed it drives a moment before letting go.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Protocol

import numpy as np

DEFAULT_SIGMA = (0.46, 0.14)  # (throttle, steer), normalised units: contracts.md
DEFAULT_EPSILON = 0.05
STALL_S, STALL_M = 1.0, 0.1  # "no progress for about a second"
DRIVES_THROTTLE = 0.3  # the expert's throttle at or above which it would be driving
TTC_S = 1.0  # time to contact under the novice's action below which a person grabs the stick
NOT_SEEN = 1e3  # a cue with nothing to report (no second of history yet, nothing within the horizon)
HOLD_STEPS = 5  # a person who grabs the stick for a stall or a near miss drives for a second before letting go
WATCHED = ("stalled", "collision")
REASONS = ("unlikely", *WATCHED, "holding")


class Watched(Protocol):
    """Anything carrying the two cues (a `Watch`, or the fake robot's SimState message)."""

    moved_m: float
    ttc_s: float


@dataclasses.dataclass(frozen=True)
class Watch:
    """What a person watching the robot sees besides the action: how far it moved over the last `STALL_S`, and
    how soon it would touch something if it kept the novice's action (`NOT_SEEN`: nothing to report)."""

    moved_m: float = NOT_SEEN
    ttc_s: float = NOT_SEEN


def gaussian_density(a: np.ndarray, mean: np.ndarray, sigma: np.ndarray) -> float:
    """Density of a diagonal Gaussian N(mean, diag(sigma²)) at a."""
    z = (np.asarray(a, np.float64) - mean) / sigma
    return float(math.exp(-0.5 * float(z @ z)) / ((2 * math.pi) ** (len(z) / 2) * float(np.prod(sigma))))


class SimulatedHuman:
    """The intervention rule plus the expert's action; `step` also tracks when an engagement starts."""

    def __init__(self, sigma: Sequence[float] = DEFAULT_SIGMA, epsilon: float = DEFAULT_EPSILON) -> None:
        self.sigma = np.asarray(sigma, np.float64).reshape(2)
        if (self.sigma <= 0).any() or epsilon <= 0:
            raise ValueError(f"sigma {tuple(self.sigma)} and epsilon {epsilon}: must be > 0")
        self.epsilon = float(epsilon)
        self.engaged = False
        self._hold = 0  # steps a watched takeover still holds the stick
        self.reasons: dict[str, int] = {}  # engaged steps by reason, over the human's life

    def density(self, a_n: np.ndarray, expert_action: np.ndarray) -> float:
        return gaussian_density(a_n, np.clip(np.asarray(expert_action, np.float64), -1.0, 1.0), self.sigma)

    def decide(self, a_n: np.ndarray, expert_action: np.ndarray,
               watch: Watched | None = None) -> tuple[bool, np.ndarray]:
        """(engaged, a_h): a_h is the expert's action clipped to [-1, 1] (given whether engaged or not)."""
        return self.reason(a_n, expert_action, watch) is not None, self._a_h(expert_action)

    def reason(self, a_n: np.ndarray, expert_action: np.ndarray, watch: Watched | None = None) -> str | None:
        """Why the person takes over now (one of `REASONS`, the first that holds), or None."""
        a_h = self._a_h(expert_action)
        if self.density(a_n, a_h) < self.epsilon:
            return "unlikely"
        if watch is None:
            return None
        if watch.moved_m < STALL_M and a_h[0] >= DRIVES_THROTTLE > float(a_n[0]):
            return "stalled"
        if watch.ttc_s < TTC_S:
            return "collision"
        return None

    def step(self, a_n: np.ndarray, expert_action: np.ndarray,
             watch: Watched | None = None) -> tuple[bool, bool, np.ndarray]:
        """`decide`, plus whether this step starts an engagement: (engaged, takeover_start, a_h)."""
        why = self.reason(a_n, expert_action, watch)
        if why in WATCHED:
            self._hold = HOLD_STEPS
        elif why is None and self._hold > 0:
            why = "holding"
        self._hold = max(0, self._hold - 1)
        engaged = why is not None
        if engaged:
            self.reasons[why] = self.reasons.get(why, 0) + 1
        start = engaged and not self.engaged
        self.engaged = engaged
        return engaged, start, self._a_h(expert_action)

    @staticmethod
    def _a_h(expert_action: np.ndarray) -> np.ndarray:
        return np.clip(np.asarray(expert_action, np.float32).reshape(2), -1.0, 1.0)

    def reset(self) -> None:
        self.engaged = False
        self._hold = 0
