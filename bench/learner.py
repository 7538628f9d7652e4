"""`pvp4real bench learner`: PVP4Real update rate next to SB3's plain `TD3.train`, and replay bytes per step.

Both algorithms get the same networks (the paper's: 256-256 MLPs, the 16-32-64-128 CNN for RGB-D),
the same batch size and the same device, in the same process; their timed rounds alternate so that
load from other processes hits both alike. The ratio is PVP4Real's updates/s over TD3's (target
>= 0.95; docs/benchmarks.md). Bytes per stored RGB-D step are measured on a stream of episodes
with takeovers, so steps alternate between the two buffers as they do in training. `--augment` also times
PVP4Real with random-shift augmentation (`learner.augment`) in the same rounds, for its cost per update.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import TD3
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import VecTransposeImage

from pvp4real.bench.common import Column, json_option, learner_option, options, print_table, write_json
from pvp4real.common.config import option
from pvp4real.common.sim.state_obs import STATE_DIM
from pvp4real.learner.algorithm import PVP4Real
from pvp4real.learner.config import LearnerConfig
from pvp4real.learner.networks import default_policy_kwargs
from pvp4real.learner.training import model_kwargs

ACTIONS = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
SPACES = {
    "box": spaces.Box(0.0, 1.0, (25,), dtype=np.float32),
    "state": spaces.Box(-1.0, 1.0, (STATE_DIM,), dtype=np.float32),  # nav's privileged state (`--obs state`)
    "rgbd": spaces.Box(0, 255, (84, 84, 20), dtype=np.uint8),
}
FRAME_CHANNELS = 4
TARGET_RATIO = 0.95
TARGET_BYTES = 30 * 1024


@dataclass
class LearnerBench:
    """pvp4real bench learner: PVP4Real update rate next to SB3's TD3.train, and replay bytes per step."""

    batch_size: list[int] = option([1024], "N, the minibatch size (several: comma-separated)")
    cnn: list[Literal["separate", "shared"]] = option(["separate"], "RGB-D: separate and/or shared (SB3's "
                                                      "share_features_extractor)")
    networks: list[Literal["box", "state", "rgbd"]] = option(["box", "rgbd"], "networks to time (box: follow's "
                                                             "MLP; state: nav's MLP on its privileged state)")
    box_updates: int = option(20, "updates per timed round, box and state networks")
    rgbd_updates: int = option(2, "updates per timed round, RGB-D network")
    rounds: int = option(3, "alternating timed rounds per algorithm")
    memory_steps: int = option(1000, "RGB-D steps stored for the bytes figure")
    device: str = learner_option("device")
    threads: int = option(0, "torch threads (0: torch's default)")
    seed: int = learner_option("seed")
    augment: bool = option(False, "RGB-D: also time PVP4Real with random-shift augmentation (its updates/s in the "
                           "last column)")
    json: str = json_option()


@dataclass
class Result:
    network: str
    batch_size: int
    shared_cnn: bool
    device: str
    threads: int
    policy_delay: int
    updates_timed: int
    pvp4real_updates_per_s: float
    td3_updates_per_s: float
    ratio: float
    augmented_updates_per_s: float | None = None  # PVP4Real with `augment` (random shifts), RGB-D only
    pvp4real_fastest_ms: float = 0.0  # ms an update in PVP4Real's fastest round: the least loaded figure


class EpisodeStream:
    """Channel-last stacks of random frames along episodes, with takeovers in runs (as the actor sends them)."""

    def __init__(self, space: spaces.Box, rng: np.random.Generator, episode_steps: int = 100) -> None:
        self.space, self.rng, self.episode_steps = space, rng, episode_steps
        self.image = len(space.shape) == 3
        self.t = 0
        self.stack = self._reset()

    def _frame(self) -> np.ndarray:
        if self.image:
            h, w, _ = self.space.shape
            return self.rng.integers(0, 256, (h, w, FRAME_CHANNELS), dtype=np.uint8)
        return self.rng.random(self.space.shape, dtype=np.float32)

    def _reset(self) -> np.ndarray:
        self.t = 0
        if self.image:
            return np.concatenate([self._frame()] * (self.space.shape[-1] // FRAME_CHANNELS), axis=-1)
        return self._frame()

    def step(self) -> tuple[np.ndarray, np.ndarray, bool, bool]:
        """(s, s', intervened, done); the takeover pattern is 10 steps on, 10 off."""
        obs = self.stack
        nxt = np.concatenate([obs[..., FRAME_CHANNELS:], self._frame()], axis=-1) if self.image else self._frame()
        self.t += 1
        intervened, done = (self.t // 10) % 2 == 1, self.t >= self.episode_steps
        self.stack = self._reset() if done else nxt
        return obs, nxt, intervened, done


def fill_pvp4real(model: PVP4Real, stream: EpisodeStream, count: int) -> None:
    for _ in range(count):
        obs, nxt, intervened, done = stream.step()
        a_n = stream.rng.uniform(-1, 1, 2).astype(np.float32)
        a_h = stream.rng.uniform(-1, 1, 2).astype(np.float32) if intervened else None
        model.add_transition(obs, nxt, a_n, a_h, intervened, done=done)


def fill_td3(model: TD3, stream: EpisodeStream, count: int) -> None:
    transpose = stream.image
    for _ in range(count):
        obs, nxt, _, done = stream.step()
        if transpose:  # SB3 sees images channel-first (VecTransposeImage)
            obs, nxt = np.moveaxis(obs, -1, 0), np.moveaxis(nxt, -1, 0)
        action = stream.rng.uniform(-1, 1, (1, 2)).astype(np.float32)
        model.replay_buffer.add(obs[None], nxt[None], action, np.zeros(1), np.array([done]), [{}])


def make_td3(space: spaces.Box, batch_size: int, buffer_size: int, device: str, seed: int, policy_delay: int,
             shared: bool = False) -> TD3:
    """SB3's TD3 with PVP4Real's networks and hyper-parameters, built from spaces like `PVP4Real.from_spaces`."""
    model_space = VecTransposeImage.transpose_space(space) if len(space.shape) == 3 else space
    kwargs = {**default_policy_kwargs(model_space), "share_features_extractor": shared}
    hp = LearnerConfig()
    model = TD3("CnnPolicy" if len(space.shape) == 3 else "MlpPolicy", None, learning_rate=hp.learning_rate,
                buffer_size=buffer_size, batch_size=batch_size, tau=hp.tau, gamma=hp.gamma, device=device, seed=seed,
                policy_delay=policy_delay, policy_kwargs=kwargs, _init_setup_model=False)
    model.observation_space, model.action_space, model.n_envs = model_space, ACTIONS, 1
    model._setup_model()
    model.set_logger(Logger(folder=None, output_formats=[]))
    return model


def time_updates(train: Any, updates: int) -> float:
    start = time.perf_counter()
    train(updates)
    return time.perf_counter() - start


def make_pvp4real(space: spaces.Box, batch_size: int, device: str, seed: int, shared: bool,
                  augment: bool = False) -> PVP4Real:
    """PVP4Real as the learner builds it, from spaces, with `batch_size + 64` stored steps of the episode stream."""
    stored = batch_size + 64
    cfg = LearnerConfig(batch_size=batch_size, buffer_size=stored, device=device, seed=seed, augment=augment,
                        cnn="shared" if shared else "separate")
    model = PVP4Real.from_spaces(space, ACTIONS, **model_kwargs(cfg))
    fill_pvp4real(model, EpisodeStream(space, np.random.default_rng(seed)), stored)
    return model


def bench_network(network: str, batch_size: int, updates: int, rounds: int, device: str, seed: int,
                  shared: bool = False, augment: bool = False) -> Result:
    """PVP4Real's and TD3's updates/s in alternating rounds; with `augment` (RGB-D), a third model: PVP4Real with
    random shifts, timed in the same rounds."""
    space = SPACES[network]
    pvp = make_pvp4real(space, batch_size, device, seed, shared)
    td3 = make_td3(space, batch_size, batch_size + 64, device, seed, pvp.policy_delay, shared)  # same schedule
    fill_td3(td3, EpisodeStream(space, np.random.default_rng(seed)), batch_size + 64)
    trainers = {"pvp4real": pvp.train, "td3": lambda n: td3.train(n, batch_size)}
    if augment and network == "rgbd":
        trainers["augmented"] = make_pvp4real(space, batch_size, device, seed, shared, augment=True).train
    for train in trainers.values():
        train(2)  # warm-up: allocator, kernels, and both halves of the policy delay
    seconds = dict.fromkeys(trainers, 0.0)
    fastest = float("inf")
    for r in range(rounds):
        for name, train in trainers.items():
            took = time_updates(train, updates)
            seconds[name] += took
            fastest = min(fastest, took) if name == "pvp4real" else fastest
        rates = ", ".join(f"{name} {updates * (r + 1) / t:7.2f} upd/s" for name, t in seconds.items())
        print(f"  [{network} N={batch_size}{' shared' if shared else ''}] round {r + 1}/{rounds}: {rates}", flush=True)
    total = updates * rounds
    augmented = total / seconds["augmented"] if "augmented" in seconds else None
    return Result(network, batch_size, shared, str(pvp.device), th.get_num_threads(), pvp.policy_delay, total,
                  total / seconds["pvp4real"], total / seconds["td3"], seconds["td3"] / seconds["pvp4real"], augmented,
                  round(1000 * fastest / updates, 2))


def rgbd_bytes_per_step(steps: int, seed: int) -> dict[str, float]:
    """Replay memory per stored RGB-D step over a stream of 100-step episodes with takeovers."""
    model = PVP4Real.from_spaces(SPACES["rgbd"], ACTIONS, buffer_size=steps, device="cpu", seed=seed)
    fill_pvp4real(model, EpisodeStream(SPACES["rgbd"], np.random.default_rng(seed)), steps)
    rb = model.replay_buffer
    naive = 2 * int(np.prod(SPACES["rgbd"].shape)) * 4
    return {"steps": steps, "human": rb.human.size(), "novice": rb.novice.size(),
            "frames_stored": rb.frames.frames_in_use, "bytes_per_step": rb.storage_bytes() / rb.size(),
            "naive_float32_pair_bytes": naive}


COLUMNS = (Column("network", "network"), Column("N", "batch_size"), Column("cnn", "cnn", align="<"),
           Column("device", "device", align="<"),
           Column("threads", "threads"), Column("delay", "policy_delay"), Column("updates", "updates_timed"),
           Column("PVP4Real upd/s", "pvp4real_updates_per_s", ".2f"), Column("TD3 upd/s", "td3_updates_per_s", ".2f"),
           Column("ratio", "ratio", ".3f"), Column("augmented upd/s", "augmented_updates_per_s", ".2f"),
           Column("PVP4Real ms/upd, fastest round", "pvp4real_fastest_ms", ".1f"))


def print_report(rows: list[dict[str, Any]], memory: dict[str, float]) -> None:
    print()
    print_table(COLUMNS, [{**r, "cnn": (("shared" if r["shared_cnn"] else "separate") if r["network"] == "rgbd"
                                        else "-")} for r in rows])
    print(f"(ratio target >= {TARGET_RATIO})")
    if memory:
        print(f"\nRGB-D replay memory: {memory['bytes_per_step'] / 1024:.1f} KiB per stored step over "
              f"{memory['steps']} steps ({memory['human']} in D_h, {memory['novice']} in D_n, "
              f"{memory['frames_stored']} frames); target <= {TARGET_BYTES // 1024} KB; a naive float32 (s, s') pair "
              f"is {memory['naive_float32_pair_bytes'] / 1e6:.2f} MB")


def cli(argv: list[str]) -> int:
    cfg = options(LearnerBench, "learner", argv)
    if cfg.threads:
        th.set_num_threads(cfg.threads)
    results = []
    for network in cfg.networks:
        updates = cfg.rgbd_updates if network == "rgbd" else cfg.box_updates
        for n in cfg.batch_size:
            for layout in (cfg.cnn if network == "rgbd" else ["separate"]):
                print(f"timing {network}: N = {n}, {layout} CNN, {cfg.rounds} rounds of {updates} updates each",
                      flush=True)
                results.append(bench_network(network, n, updates, cfg.rounds, cfg.device, cfg.seed,
                                             layout == "shared", cfg.augment))
    memory = rgbd_bytes_per_step(cfg.memory_steps, cfg.seed) if "rgbd" in cfg.networks else {}
    rows = [asdict(r) for r in results]
    print_report(rows, memory)
    write_json(cfg.json, "learner", cfg, rows, {"rgbd_memory": memory, "target_ratio": TARGET_RATIO,
                                                 "target_bytes_per_step": TARGET_BYTES})
    return 0
