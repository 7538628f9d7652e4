"""The learner's config: `LearnerConfig` (`pvp4real learner --help` lists it)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Literal

from pvp4real.common.config import (
    DEVICE_HELP,
    ConfigError,
    NetConfig,
    check_device,
    check_id,
    device_available,
    is_loopback,
    option,
)


@dataclasses.dataclass
class LearnerConfig(NetConfig):
    """pvp4real learner: trains PVP4Real continuously from the robots' Steps and publishes weights."""

    policy: str = option("default", "policy name: weights go to pvp4real/policy/<name>/weights")
    task: Literal["nav", "follow"] = option("follow", "task the robots run (fixes the observation space)")
    variant: Literal["pvp4real", "pvp", "bc"] = option("pvp4real", "learning method")
    device: str = option("auto", f"torch device: {DEVICE_HELP} (auto: cuda when there is a GPU)")
    batch_size: int = option(0, "minibatch size N, half from each buffer (0: by device: the paper's 1024; 64 for "
                             "nav on a CPU)", ge=0)
    cnn: Literal["auto", "separate", "shared"] = option("auto", "nav's CNN: separate for actor and critic (the "
                                                        "paper's), shared (SB3's, faster), auto: separate")
    augment: bool = option(False, "nav: train on randomly shifted images (DrQ's random shift of s and s', 4 pixels; "
                           "off until measured: docs/benchmarks.md)")
    learning_rate: float = option(1e-4, "Adam learning rate of policy and critic", gt=0)
    gamma: float = option(0.99, "discount of the reward-free TD target", ge=0, lt=1)
    tau: float = option(0.05, "Polyak coefficient of the target networks", gt=0, le=1)
    proxy_value: float = option(1.0, "B: proxy value of human (+B) and intervened novice (-B) actions")
    bc_weight: float = option(2.0, "lambda_BC on the BC error averaged over action dimensions "
                              "(2 = the paper's 1 on the sum over 2-D actions: docs/benchmarks.md)")
    utd: float = option(0.0, "--paced: exactly this many updates per transition, made before the robots' clock "
                        "moves on (0: by network and device, as many as fit in 3/4 of the 200 ms control period; "
                        "logged at start); free-running: not used, --utd-max bounds it", ge=0)
    utd_max: float = option(16.0, "free-running: train continuously, as many updates as time allows while updates "
                            "< utd_max x transitions (16: continuous, measured best on follow: docs/benchmarks.md); "
                            "--paced: not used, --utd counts", gt=0)
    publish_every_updates: int = option(0, "also publish changed weights after this many updates (0: time only)",
                                        ge=0)
    publish_every_s: float = option(0.2, "publish changed weights at most this often (seconds)", gt=0)
    weights_form: Literal["q8", "float32"] = option("q8", "wire form of published weights: q8 (int8 rows of each "
                                                    "matrix, 4x smaller: docs/contracts.md) or float32 (exact)")
    weights_keyframe_every: int = option(300, "q8: send each weights version as int8 code differences against the "
                                         "last (a delta), with a full keyframe at least every this many versions "
                                         "(1: every version full): docs/contracts.md", ge=1)
    weights_ack_timeout_s: float = option(5.0, "publish the next weights once every robot using them reports the "
                                          "last in use, or after this many seconds", gt=0, le=60)
    weights_max_mbit: float = option(0.0, "bitrate the weights keep under, every robot's copy counted (a WiFi "
                                     "link's: a quarter of it, e.g. 5 on 20 Mbit/s); 0: no bound", ge=0)
    paced: bool = option(False, "lockstep with paced fake robots: train each transition's updates as it comes, "
                                "then publish weights and a Trained mark per robot at once")
    checkpoint_every_steps: int = option(500, "write an atomic checkpoint every this many transitions", ge=1)
    buffer_size: int = option(100_000, "capacity of each replay buffer", ge=1)
    run_dir: str = option("", "run folder (empty: runs/<time>-<task>)")
    resume: bool = option(False, "rebuild from the run folder's last checkpoint and MCAP record")
    seed: int = option(0, "seed of networks and sampling", ge=0)
    view: bool = option(False, "serve a live Foxglove view of every robot over WebSocket (off: benchmarks)")
    view_host: str = option("127.0.0.1", "address the live view listens on (non-loopback needs --insecure)")
    view_port: int = option(8765, "TCP port of the live view (Foxglove's default 8765; 0: any free port)",
                            ge=0, le=65535)

    def rules(self) -> None:
        super().rules()
        if self.view and not self.insecure and not is_loopback(self.view_host):
            raise ConfigError(f"view_host: {self.view_host} is not loopback; the live view has no TLS or "
                              "authentication, so exposing it needs --insecure")
        if self.batch_size == 1:
            raise ConfigError(f"batch_size: must be >= 2 (or 0: by device), got {self.batch_size}")
        if self.buffer_size < self.batch_size:
            raise ConfigError(f"buffer_size: must be >= batch_size ({self.batch_size}), got {self.buffer_size}")
        if self.utd and not self.paced:
            raise ConfigError(f"utd: the paced learner's updates per transition (add --paced); free-running, the "
                              f"learner trains continuously up to --utd-max x transitions, got --utd {self.utd:g}")
        check_id("policy", self.policy)
        check_device(self.device)
        if self.resume and not self.run_dir:
            raise ConfigError("resume: needs the run folder to resume: add --run-dir runs/<time>-<task>")

    def check_environment(self) -> None:
        super().check_environment()
        device_available(self.device)
        meta = Path(self.run_dir) / "checkpoint.json"
        if self.resume and meta.is_file():
            try:
                task = json.loads(meta.read_text()).get("task")
            except (OSError, ValueError):  # a damaged set: the learner quarantines it and resumes from the previous
                task = None
            if task not in (None, self.task):
                raise ConfigError(f"resume: {self.run_dir} is a run of task {task!r}, not {self.task!r}: add --task "
                                  f"{task}, or give a new --run-dir")
