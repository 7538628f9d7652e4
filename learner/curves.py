"""Training curves from a learner's MCAP record: takeover rate per window of Steps, success per window of episodes."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pvp4real.common.protocol import DecodeError, Step, decode
from pvp4real.common.recording import read_records

FAILURES = ("collision", "stuck", "lost", "too_close", "too_far")


@dataclass
class Curves:
    takeover: list[bool] = field(default_factory=list)  # I of each non-terminal Step, in arrival order
    episode_end_step: list[int] = field(default_factory=list)  # Steps seen when each episode ended
    episode_success: list[bool] = field(default_factory=list)  # ended without a failure
    episode_reason: list[str] = field(default_factory=list)

    def takeover_rate(self, last: int = 500) -> float:
        tail = self.takeover[-last:]
        return float(np.mean(tail)) if tail else 0.0


def curves_from_records(paths: Iterable[str | Path]) -> Curves:
    curves, seen = Curves(), set()
    for rec in read_records(paths, schema="Step"):
        try:
            step = decode(rec.data, Step)
        except DecodeError:
            continue
        key = (step.robot, step.episode, step.index)
        if key in seen:
            continue
        seen.add(key)
        if step.done:
            curves.episode_end_step.append(len(curves.takeover))
            curves.episode_success.append(step.terminal_reason not in FAILURES)
            curves.episode_reason.append(step.terminal_reason)
        else:
            curves.takeover.append(bool(step.intervened))
    return curves


def _windowed(values: list[bool], window: int) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(values, dtype=float)
    if len(v) < window:
        window = max(1, len(v))
    if not len(v):
        return np.zeros(0), np.zeros(0)
    means = np.convolve(v, np.ones(window) / window, mode="valid")
    return np.arange(window, len(v) + 1), means


def _trailing(values: list[bool], window: int) -> np.ndarray:
    """Mean of the last `window` values at each point (fewer at the start)."""
    v = np.asarray(values, dtype=float)
    sums = np.cumsum(np.concatenate([[0.0], v]))
    idx = np.arange(1, len(v) + 1)
    lo = np.maximum(idx - window, 0)
    return (sums[idx] - sums[lo]) / (idx - lo)


def plot(curves: Curves, path: str | Path, title: str) -> None:
    """Two panels: takeover rate over Steps (window 100) and episode success over Steps (last 10 episodes)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    x, y = _windowed(curves.takeover, 100)
    ax1.plot(x, y, color="tab:red")
    ax1.set(xlabel="training steps", ylabel="takeover rate (last 100 steps)", ylim=(0, 1), title="takeover rate")
    ax1.grid(alpha=0.3)
    success = _trailing(curves.episode_success, 10)
    if len(success):
        ax2.plot(curves.episode_end_step, success, color="tab:green", marker=".")
    ax2.set(xlabel="training steps", ylabel="episodes without a failure (last 10)", ylim=(0, 1.05),
            title="training success")
    ax2.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
