"""Learning happens: PVP4Real on the fake robot's Follow task with the simulated human, 600 steps.

Seeded, from scratch, no reward. The takeover rate over the last 200 steps must be well below the
rate over the first 200. The batch is N = 256 instead of the paper's 1024 to keep the test short on
a 2-core CPU (about 15 s here); `pvp4real bench learning` runs the paper's N = 1024 over 2,000 steps.
"""

from __future__ import annotations

import numpy as np
import pytest

from pvp4real.learner import PVP4Real
from pvp4real.learner.baselines import make_env
from tests.pvp_toy_env import TakeoverLog

STEPS = 600
BATCH = 256


@pytest.mark.slow
def test_takeover_rate_falls_while_pvp4real_learns_to_follow() -> None:
    env = make_env("follow", "coco")
    model = PVP4Real("MlpPolicy", env, batch_size=BATCH, seed=0, device="cpu")
    log = TakeoverLog()
    model.learn(STEPS, callback=log)
    flags = np.asarray(log.takeovers, dtype=float)
    first, last = flags[:200].mean(), flags[-200:].mean()
    assert len(flags) == STEPS
    assert first >= 0.1, f"the simulated human barely took over at first ({first:.2f}): nothing to learn from"
    assert last <= 0.5 * first, f"takeover rate first 200 steps {first:.2f}, last 200 {last:.2f}"
    env.close()
