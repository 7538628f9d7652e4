"""Valid example messages of every type, shared by the codec, fuzz and Zenoh tests."""

from __future__ import annotations

import numpy as np

from pvp4real.common import protocol as p
from pvp4real.common.policy_net import mlp_spec, spec_hash

SMALL_SPEC = mlp_spec(25, hidden=(8,))  # a valid box-task spec, small enough for thousands of fuzz examples
Q8_SPEC = mlp_spec(25, hidden=(48,))  # its first matrix (48 x 25) is large enough for the q8 form's int8


def corridor_frame(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """An 84x84 RGB-D frame of the fake world's kind, rendered by the simulator."""
    from pvp4real.common.sim import make_sim

    sim = make_sim("nav", seed=seed)
    frame = sim.reset(seed=seed)
    for _ in range(seed % 7):
        frame = sim.step(np.array([0.6, 0.0], np.float32))
    return frame["rgb"], frame["depth"]


def examples() -> dict[str, p.Message]:
    rng = np.random.default_rng(7)
    rgb = rng.integers(0, 256, (84, 84, 3), dtype=np.uint8)
    depth = rng.uniform(0.2, 8.0, (84, 84)).astype(np.float32)
    return {
        "Step": p.Step(robot="r0", t=12.5, seq=9, episode="r0-abc-3", index=41,
                       a_n=np.array([0.25, -0.5], np.float32), a_h=np.array([1.0, 0.0], np.float32),
                       intervened=True, takeover_start=False, done=False, terminal_reason="",
                       weights_version=4, tick_ms=1.25, rgb=rgb, depth=depth),
        "StepBox": p.Step(robot="r0", t=1.0, seq=1, episode="e", index=0, a_n=np.array([0.0, 0.1], np.float32),
                          box=np.array([0.5, 0.4, 0.1, 0.3, 1.0], np.float32), done=True, terminal_reason="lost"),
        "Takeover": p.Takeover(robot="r0", t=3.0, seq=77, engaged=True, a_h=np.array([0.5, -1.0], np.float32),
                               device="gamepad:0", estop=False, sim_seq=12),
        "Weights": p.Weights(robot="learner", t=2.0, seq=3, policy="default", version=12,
                             spec=SMALL_SPEC, spec_hash=spec_hash(SMALL_SPEC),
                             params={"mu.0.weight": rng.standard_normal((8, 25)).astype(np.float32),
                                     "mu.0.bias": rng.standard_normal(8).astype(np.float32),
                                     "mu.2.weight": rng.standard_normal((2, 8)).astype(np.float32),
                                     "mu.2.bias": rng.standard_normal(2).astype(np.float32)}),
        "WeightsQ8": p.Weights(robot="learner", t=2.0, seq=4, policy="default", version=13,
                               spec=Q8_SPEC, spec_hash=spec_hash(Q8_SPEC),
                               params={"mu.0.weight": rng.standard_normal((48, 25)).astype(np.float32),
                                       "mu.0.bias": rng.standard_normal(48).astype(np.float32),
                                       "mu.2.weight": rng.standard_normal((2, 48)).astype(np.float32),
                                       "mu.2.bias": rng.standard_normal(2).astype(np.float32)}),
        "Status": p.Status(robot="r0", t=5.0, seq=10, mode="human", reason="takeover", weights_version=3,
                           takeover_rate=0.25, tick_hz=5.0, tick_p99_ms=1.5, steps=100, episode="e", spooled=2),
        "SimState": p.SimState(robot="r0", t=1.0, seq=2, task="nav", episode="e", index=3,
                               pose=np.array([1.0, 0.5, 0.1]), twist=np.array([0.8, 0.0]),
                               a_n=np.array([0.3, 0.2], np.float32), expert_action=np.array([0.9, 0.0], np.float32),
                               obstacles=np.array([[5.0, 0.3, 0.4]]), people=np.zeros((2, 4))),
        "Trained": p.Trained(robot="r0", t=4.0, seq=31, version=(7 << 24) + 5, updates=62),
    }
