"""Why nav's static obstacles are not learned on the privileged state: the measurements of docs/benchmarks.md.

    python docs/nav_static_analysis.py bc [--steps 20000] [--fits 2]
        BC of the expert's own driving, closed loop on the 20 static trials (per hazard met, per corridor):
        the state vector alone, with one of the expert's hidden variables, and at PVP4Real's update budget.
    python docs/nav_static_analysis.py policy MODEL.zip [--seed 0]
        a saved PVP4Real model on state: its steering against the expert's and the critic's ranking of the two
        along the failed static trials, the simulated human's takeovers in training, and how far its actor's
        first layer moved from its initialisation (`--seed`: the run's seed).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
import torch as th

from pvp4real.common.sim.envs import make_sim
from pvp4real.common.sim.evaluate import eval_seed
from pvp4real.common.sim.nav import NavSim
from pvp4real.common.sim.state_obs import FIELDS, privileged_obs

NEAR_M = 3.0  # an obstacle this close ahead: the states where the side is decided
HIDDEN = ("lane", "throttle", "side")
Features = Callable[[NavSim], np.ndarray]


def hidden(sim: NavSim) -> np.ndarray:
    """The expert's memory before it acts: its gliding lane (from the robot), last throttle, last chosen side."""
    m = sim.expert_memory
    lane = 0.0 if m.lane_y is None else (m.lane_y - sim.robot.y) / 1.25
    side = (1.0 if list(m.sides.values())[-1] == 1 else -1.0) if m.sides else 0.0
    return np.array([lane, m.throttle, side], np.float32)


def features(extra: str | None) -> Features:
    """The state vector, plus one hidden variable of the expert's."""
    if extra is None:
        return privileged_obs
    column = HIDDEN.index(extra)
    return lambda sim: np.hstack([privileged_obs(sim), hidden(sim)[column:column + 1]])


def expert_data(steps: int, seed: int, extras: tuple[str | None, ...]) -> tuple[dict, np.ndarray]:
    """(inputs per variant, expert actions) of the expert driving alone on training corridors."""
    sim = make_sim("nav", seed=seed)
    sim.camera = False
    inputs: dict[str | None, list] = {e: [] for e in extras}
    actions = []
    while len(actions) < steps:
        for e in extras:
            inputs[e].append(features(e)(sim))
        actions.append(sim.expert_action())
        sim.step(actions[-1])
        if sim.done:
            sim.reset()
    return {e: np.array(v) for e, v in inputs.items()}, np.array(actions)


def fit(x: np.ndarray, y: np.ndarray, updates: int, lr: float, batch: int, seed: int,
        epochs: int = 0) -> th.nn.Module:
    """A 256-256 tanh-headed MLP fitted by MSE with Adam (the learner's actor, trained offline): `epochs` passes
    in shuffled minibatches, or (epochs 0) `updates` minibatches drawn with replacement, as a replay buffer does."""
    th.manual_seed(seed)
    rng = np.random.default_rng(seed)
    net = th.nn.Sequential(th.nn.Linear(x.shape[1], 256), th.nn.ReLU(), th.nn.Linear(256, 256), th.nn.ReLU(),
                           th.nn.Linear(256, 2), th.nn.Tanh())
    opt = th.optim.Adam(net.parameters(), lr)
    xt, yt = th.as_tensor(x), th.as_tensor(y)
    if epochs:
        batches = [perm[i:i + batch] for perm in (th.randperm(len(x)) for _ in range(epochs))
                   for i in range(0, len(x), batch)]
    else:
        batches = (th.as_tensor(rng.integers(0, len(x), batch)) for _ in range(updates))
    for rows in batches:
        loss = ((net(xt[rows]) - yt[rows]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return net


def static_trials(act: Callable[[np.ndarray], np.ndarray], feats: Features, trials: int = 20) -> tuple[float, float]:
    """(success per hazard met, share of corridors with all three passed) of `act` on the static trials."""
    passed = met = corridors = 0
    for trial in range(trials):
        seed = eval_seed("nav", "static", trial)
        sim = make_sim("nav", seed=seed, scenario="static")
        sim.camera = False
        sim.reset(seed=seed)
        while not sim.done:
            x = feats(sim)
            sim.expert_action()  # the expert's memory follows the policy's path
            sim.step(act(x))
        k = sum(sim.passed)
        passed, corridors = passed + k, corridors + int(sim.outcome == "success")
        met += k + int(sim.outcome != "success" and k < len(sim.passed))
    return passed / met, corridors / trials


def net_policy(net: th.nn.Module) -> Callable[[np.ndarray], np.ndarray]:
    def act(x: np.ndarray) -> np.ndarray:
        with th.no_grad():
            return net(th.as_tensor(x[None]))[0].numpy()
    return act


def bc_study(steps: int, fits: int) -> None:
    extras = (None, *HIDDEN)
    data, actions = expert_data(steps, 1, extras)
    budgets = {"long fit (30 epochs, lr 1e-3, batch 256)": (0, 1e-3, 256, 30),
               "PVP4Real's budget (lr 1e-4, N 1024, 2,000 updates)": (2000, 1e-4, 1024, 0)}
    for budget, (updates, lr, batch, epochs) in budgets.items():
        for extra in extras if epochs else (None,):
            for seed in range(fits):
                start = time.perf_counter()
                net = fit(data[extra], actions, updates, lr, batch, seed, epochs)
                hazard, corridor = static_trials(net_policy(net), features(extra))
                print(f"{budget}, state{'+' + extra if extra else ''}, fit {seed}: static {hazard:.2f} per hazard, "
                      f"{corridor:.2f} of corridors all passed [{time.perf_counter() - start:.0f} s]", flush=True)


def critic_and_steering(model, trials: int = 20) -> None:
    """(c) and (d) over the failed static trials' states with an obstacle 0-NEAR_M ahead."""
    rows = []
    for trial in range(trials):
        seed = eval_seed("nav", "static", trial)
        sim = make_sim("nav", seed=seed, scenario="static")
        sim.camera = False
        sim.reset(seed=seed)
        states = []
        while not sim.done:
            obs = privileged_obs(sim)
            a_e, a_p = sim.expert_action(), model.predict(obs, deterministic=True)[0]
            if obs[FIELDS.index("obstacle0_present")] and 0 < obs[FIELDS.index("obstacle0_dx")] * 8 < NEAR_M:
                states.append((obs, a_e, a_p))
            sim.step(a_p)
        if sim.outcome != "success":
            rows += states
    obs = th.as_tensor(np.array([r[0] for r in rows]))
    a_e, a_p = (np.array([r[i] for r in rows], np.float32) for i in (1, 2))
    with th.no_grad():
        q_e = model.critic.q1_forward(obs, th.as_tensor(a_e)).numpy().ravel()
        q_p = model.critic.q1_forward(obs, th.as_tensor(a_p)).numpy().ravel()
    same = np.sign(a_e[:, 1]) == np.sign(a_p[:, 1])
    ratio = np.median(a_p[same, 1] / a_e[same, 1])
    print(f"(d) {len(rows)} states: Q1(s, a_expert) {q_e.mean():.3f}, Q1(s, pi(s)) {q_p.mean():.3f}; the expert's "
          f"action ranked higher in {np.mean(q_e > q_p):.2f} of them")
    print(f"(c) mean |steer| expert {np.abs(a_e[:, 1]).mean():.2f}, policy {np.abs(a_p[:, 1]).mean():.2f}; same sign "
          f"{same.mean():.2f}; policy/expert where the sign agrees (median) {ratio:.2f}")


def takeovers(model, steps: int = 1500) -> None:
    """(b) when the simulated human engages near an obstacle, and when it hands back."""
    from pvp4real.learner.baselines import make_env

    env = make_env("nav", human=True, obs="state")
    obs, _ = env.reset(seed=3)
    starts, backs, engaged = [], [], False
    for _ in range(steps):
        obs, _, terminated, truncated, info = env.step(model.predict(obs, deterministic=True)[0])
        ahead = obs[FIELDS.index("obstacle0_dx")] * 8 if obs[FIELDS.index("obstacle0_present")] else None
        if ahead is not None and info["takeover_start"]:
            starts.append(ahead)
        if ahead is not None and engaged and not info["takeover"]:
            backs.append(ahead)
        engaged = bool(info["takeover"])
        if terminated or truncated:
            obs, _ = env.reset()
            engaged = False
    print(f"(b) engaged steps by reason {env.unwrapped.human.reasons}; {len(starts)} takeovers with an obstacle in "
          f"view start a median {np.median(starts):.2f} m before it and hand back at {np.median(backs):.2f} m")


def first_layer_drift(model, seed: int) -> None:
    """(e) how far the actor's first layer moved from its initialisation (rebuilt from the run's seed)."""
    from pvp4real.bench.learning import algorithm_kwargs, parse
    from pvp4real.learner.algorithm import PVP4Real
    from pvp4real.learner.baselines import make_env

    fresh = PVP4Real("MlpPolicy", make_env("nav", obs="state"),
                     **algorithm_kwargs(parse(["--task", "nav", "--obs", "state"]), "pvp4real", seed))
    w0, w1 = (next(p for p in m.actor.parameters() if p.dim() == 2).detach().numpy() for m in (fresh, model))
    drift = np.abs(w1 - w0).mean(0)
    print(f"(e) actor first layer: mean |W| {np.abs(w1).mean():.3f}, mean |dW| {drift.mean():.3f}; by input: "
          + ", ".join(f"{FIELDS[i]} {drift[i]:.3f}" for i in np.argsort(-drift)[:8]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="study", required=True)
    bc = sub.add_parser("bc")
    bc.add_argument("--steps", type=int, default=20000)
    bc.add_argument("--fits", type=int, default=2)
    policy = sub.add_parser("policy")
    policy.add_argument("model")
    policy.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    th.set_num_threads(1)
    if args.study == "bc":
        bc_study(args.steps, args.fits)
        return
    from pvp4real.learner.algorithm import PVP4Real

    model = PVP4Real.load(args.model)
    critic_and_steering(model)
    takeovers(model)
    first_layer_drift(model, args.seed)


if __name__ == "__main__":
    main()
