"""The simulated human of design §6: takes over when the novice's action is unlikely under the expert.

π_E(·|s) = N(μ_E(s), diag(σ²)) over both action dimensions (throttle, steer); the person engages when
π_E(a_n|s) < ε and then gives μ_E (clipped to [-1, 1]). With the paper's σ = (0.46, 0.14) and ε = 0.05 the peak
density is 2.47, so the person lets the novice drive while it stays within about 2.8 σ of the expert (Mahalanobis).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

DEFAULT_SIGMA = (0.46, 0.14)  # (throttle, steer), normalised units: contracts.md
DEFAULT_EPSILON = 0.05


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

    def density(self, a_n: np.ndarray, expert_action: np.ndarray) -> float:
        return gaussian_density(a_n, np.clip(np.asarray(expert_action, np.float64), -1.0, 1.0), self.sigma)

    def decide(self, a_n: np.ndarray, expert_action: np.ndarray) -> tuple[bool, np.ndarray]:
        """(engaged, a_h): a_h is the expert's action clipped to [-1, 1] (given whether engaged or not)."""
        a_h = np.clip(np.asarray(expert_action, np.float32).reshape(2), -1.0, 1.0)
        return self.density(a_n, a_h) < self.epsilon, a_h

    def step(self, a_n: np.ndarray, expert_action: np.ndarray) -> tuple[bool, bool, np.ndarray]:
        """`decide`, plus whether this step starts an engagement: (engaged, takeover_start, a_h)."""
        engaged, a_h = self.decide(a_n, expert_action)
        start = engaged and not self.engaged
        self.engaged = engaged
        return engaged, start, a_h

    def reset(self) -> None:
        self.engaged = False
