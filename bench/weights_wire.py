"""The weights' wire budget: bytes of each Weights form, the actions the robot computes from it, the link it needs.

The action error is measured the way the robot meets it: the decoded policy (`common.policy_net`) against the
float32 one, on observations of the fake robot (`fake_observations`: nav's stacked RGB-D frames, follow's box
floats) along episodes driven by the expert with noise, so that the policy sees the states it drives through.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np

from pvp4real.common import protocol as p

FORMS = p.WEIGHTS_FORMS
DELTA_SHARE = 0.06  # codes of each matrix that move by one between versions (4-9 % measured in training)
PUBLISH_HZ = 5.0  # the learner's default: changed weights at most every publish_every_s = 0.2 s
LINK_MBIT = 20.0  # the shaped link the budget is stated for
CAP_MBIT = 5.0  # weights_max_mbit for that link: a quarter of it


def fake_observations(task: str, count: int, seed: int = 0) -> np.ndarray:
    """`count` observations of the fake robot, as the actor builds them (uint8[84, 84, 20] or float32[25])."""
    import pvp4real.common.sim  # noqa: F401  (registers the envs)
    from pvp4real.common.sim.envs import FollowEnv, NavEnv

    env = (NavEnv if task == "nav" else FollowEnv)(human=False)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    out = []
    for index in range(count):
        out.append(obs)
        action = np.clip(env.sim.expert_action() + rng.normal(0.0, 0.3, 2), -1.0, 1.0).astype(np.float32)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            obs, _ = env.reset(seed=seed + index + 1)
    env.close()
    return np.stack(out)


def spread_policy(task: str, seed: int = 0) -> p.Weights:
    """The robot's initial architecture for `task` with random weights whose actions vary with the observation
    across [-1, 1]: He-normal weights (each layer keeps its input's scale through the ReLUs), zero biases.
    torch's default initialisation shrinks every layer's output, so that its actions hardly move (nav's by
    0.002), and any error would look small."""
    from pvp4real.actor.weights import initial_spec
    from pvp4real.common import policy_net

    rng = np.random.default_rng(seed)
    spec = initial_spec(task)
    params = {k: v.numpy() for k, v in policy_net.build_policy(spec).state_dict().items()}
    for name, a in params.items():
        fan_in = int(np.prod(a.shape[1:])) if a.ndim > 1 else 1
        params[name] = (rng.standard_normal(a.shape) * np.sqrt(2.0 / fan_in)).astype(np.float32) if a.ndim > 1 \
            else np.zeros_like(a)
    return p.Weights(robot="bench", t=0.0, seq=1, policy="default", version=1, spec=spec,
                     spec_hash=policy_net.spec_hash(spec), params=params)


def read_policy(path: str | Path) -> p.Weights:
    """A saved policy: a run folder's or checkpoint set's `policy.weights` (float32, as the learner writes it)."""
    return p.decode(Path(path).read_bytes(), p.Weights)


def actions(msg: p.Weights, obs: np.ndarray, batch: int = 250) -> np.ndarray:
    """The actions the robot's policy module computes from `msg` on each observation."""
    import torch

    from pvp4real.common import policy_net

    module = policy_net.build_policy(msg.spec)
    policy_net.load_params(module, msg.params)
    with torch.inference_mode():
        return torch.cat([module(torch.from_numpy(obs[i:i + batch])) for i in range(0, len(obs), batch)]).numpy()


def action_error(msg: p.Weights, obs: np.ndarray, form: str) -> tuple[int, float]:
    """(bytes on the wire, max |a_wire - a_float32| over `obs`) of `msg` sent in `form` and decoded."""
    data = p.encode(msg, weights_form=form)
    error = np.abs(actions(p.decode(data, p.Weights), obs) - actions(msg, obs))
    return len(data), float(error.max())


def _median_ms(fn: Any, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def budget(nbytes: int, hz: float = PUBLISH_HZ, cap_mbit: float = CAP_MBIT) -> dict[str, float]:
    """What `nbytes` a publication costs, computed from its size: Mbit/s at `hz` (every publication sent, as a
    learner without the delivery gate does) for 1 and 4 robots (a copy each); the time one message takes on a
    LINK_MBIT link alone and behind the copies of 4 robots sharing it; publications/s with one in flight at
    the least (the link's time per publication), and with the learner's `weights_max_mbit` at `cap_mbit`."""
    mbit = nbytes * 8 / 1e6
    link_1, link_4 = mbit / LINK_MBIT, 4 * mbit / LINK_MBIT
    gated_1, gated_4 = min(hz, 1 / link_1), min(hz, 1 / link_4)
    capped_1, capped_4 = min(gated_1, cap_mbit / mbit), min(gated_4, cap_mbit / (4 * mbit))
    return {"pub_hz": hz, "mbit_1": mbit * hz, "mbit_4": 4 * mbit * hz, "link_ms_1": 1e3 * link_1,
            "link_ms_4": 1e3 * link_4, "gated_hz_1": gated_1, "gated_hz_4": gated_4,
            "capped_hz_1": capped_1, "capped_mbit_1": mbit * capped_1,
            "capped_hz_4": capped_4, "capped_mbit_4": 4 * mbit * capped_4}


def drifted(msg: p.Weights, rng: np.random.Generator, version: int, share: float = DELTA_SHARE) -> p.Weights:
    """The next version as training makes it: a `share` of each matrix's values moved by about one q8 step
    (a tenth of a step elsewhere, so values fall between grid points), the biases a little."""
    params = {}
    for name, a in msg.params.items():
        if p.quantizable(a):
            step = (np.abs(a.reshape(a.shape[0], -1)).max(axis=1) / p.Q8_LEVELS).reshape(-1, *[1] * (a.ndim - 1))
            moved = rng.random(a.shape) < share
            noise = np.where(moved, rng.choice([-1.0, 1.0], a.shape), rng.normal(0.0, 0.1, a.shape))
            params[name] = (a + noise * step * 0.9).astype(np.float32)
        else:
            params[name] = (a + rng.normal(0.0, 1e-3, a.shape)).astype(np.float32)
    return dataclasses.replace(msg, version=version, seq=version, params=params)


def delta_row(task: str, msg: p.Weights, obs: np.ndarray, repeat: int, share: float = DELTA_SHARE) -> dict[str, Any]:
    """A delta's figures: `msg` as a keyframe, then the next version drifted by `share`, sent as a delta and
    applied to the decoded keyframe; the action error is against the drifted float32 policy."""
    from pvp4real.common.weights_delta import DeltaEncoder, apply_delta

    encoder = DeltaEncoder()
    _, full = encoder.encode(msg)
    base = p.decode(full, p.Weights)
    after = drifted(msg, np.random.default_rng(0), msg.version + 1, share)
    state = encoder.last
    data, _ = encoder.encode(after)
    held = apply_delta(base, p.decode(data, p.WeightsDelta))
    error = float(np.abs(actions(held, obs) - actions(after, obs)).max())

    def encode_again() -> None:
        encoder.last = state
        encoder.encode(after)

    return {"message": f"Weights {task} q8 delta ({100 * share:.0f} % of codes +-1)", "bytes": len(data),
            "max_action_error": error, "observations": len(obs), "encode_ms": _median_ms(encode_again, repeat),
            "decode_ms": _median_ms(lambda: apply_delta(base, p.decode(data, p.WeightsDelta)), repeat),
            **budget(len(data))}


def measure(task: str, msg: p.Weights, obs: np.ndarray, repeat: int) -> list[dict[str, Any]]:
    rows = []
    for form in FORMS:
        nbytes, error = action_error(msg, obs, form)
        data = p.encode(msg, weights_form=form)
        rows.append({"message": f"Weights {task} {form}", "bytes": nbytes, "max_action_error": error,
                     "observations": len(obs),
                     "encode_ms": _median_ms(lambda: p.encode(msg, weights_form=form), repeat),  # noqa: B023
                     "decode_ms": _median_ms(lambda: p.decode(data, p.Weights), repeat),  # noqa: B023
                     **budget(nbytes)})
    rows.append(delta_row(task, msg, obs, repeat))
    return rows
