"""Training settings chosen by device when the user leaves them at auto.

On a GPU, and for the follow task's MLP anywhere, the paper's settings: N = 1024, actor and critic each
with their own CNN. Nav's RGB-D CNN on a CPU is another matter: one update at the paper's settings takes
about 4.5 s on one thread of a 2-core laptop, so 2,000 of them take 2.5 hours. There the learner takes
N = 64 and keeps the paper's separate CNNs: measured on nav (docs/benchmarks.md, "Nav on a CPU"), one CNN shared by
actor and critic (SB3's `share_features_extractor`) is 1.9x faster per update but learned worse at N = 64,
and N = 256 costs 3x the time per update. No CPU setting measured reaches the paper's nav figures in 2,000
steps: the log says so.

Updates per Step (`--utd`, the paced clock's count): as many as fit in the robots' 200 ms control period with
a margin (`UTD_SHARE` of it: the rest is for the actor's tick, the simulated human, ingest and publishing on
the same machine), at most `MAX_UTD`, at least one. The time of one update is a measured constant per network
and device (`UPDATE_MS`, not timed at start: a default that moved with the machine's load would break "the same
seed, the same run"); a device with no measurement gets the paper's one update per environment interaction.
Whatever is chosen is logged with the reason; `--batch-size`, `--cnn` and `--utd` override.
"""

from __future__ import annotations

from dataclasses import dataclass

PAPER_BATCH = 1024
CPU_NAV_BATCH = 64
CNN_CHOICES = ("auto", "separate", "shared")
CONTROL_PERIOD_MS = 200.0  # the robots' 5 Hz
UTD_SHARE = 0.75  # of the period, what the updates of one Step may take
MAX_UTD = 16  # the free-running learner's default bound (`--utd-max`), measured best on follow
# PVP4Real.train, ms an update at the network's default N (the MLP's 1024, the CPU CNN's 64), one thread: the
# fastest round of `pvp4real bench learner --networks box,state --batch-size 1024 --box-updates 20 --rounds 6
# --threads 1` (follow's MLP 68.5, nav's state MLP 64.7) and of `--networks rgbd --batch-size 64 --rgbd-updates 5
# --rounds 6 --threads 1` (384) on the 2-core CPU box while other jobs loaded it (docs/benchmarks.md, "Updates
# per Step"). No GPU was measured.
UPDATE_MS = {("mlp", "cpu"): 65.0, ("cnn", "cpu"): 384.0}


@dataclass(frozen=True)
class TrainingSettings:
    """What a learner trains with: the device, N, whether actor and critic share one CNN, and why."""

    device: str
    batch_size: int
    share_features: bool
    why: str
    utd: float = 1.0  # updates per transition of a paced learner (`--utd`)
    utd_why: str = "as asked"

    def describe(self) -> str:
        cnn = "one CNN shared by actor and critic" if self.share_features else "separate networks"
        utd = f"utd {self.utd:g}: {self.utd_why}" if self.utd else self.utd_why  # 0: the bench's continuous
        return f"device {self.device}, N = {self.batch_size}, {cnn} ({self.why}); {utd}"


def network_of(task: str, images: bool = True) -> str:
    """The network a task trains: nav's CNN on images, else a 256-256 MLP (follow's boxes, nav's state)."""
    return "cnn" if task == "nav" and images else "mlp"


def choose_utd(network: str, device: str) -> tuple[int, str]:
    """Updates per Step for `network` on `device`, and why: as many measured updates as fit the period's share."""
    kind = device.split(":")[0]
    ms = UPDATE_MS.get((network, kind))
    if ms is None:
        return 1, (f"no update time measured for the {network} on {kind}: the paper's one update per environment "
                   "interaction")
    fit = int(CONTROL_PERIOD_MS * UTD_SHARE // ms)
    utd = max(1, min(MAX_UTD, fit))
    budget = f"{UTD_SHARE:.0%} of the {CONTROL_PERIOD_MS:.0f} ms period on {kind} ({network})"
    if fit < 1:
        return utd, f"one update of {ms:.0f} ms is more than {budget}: one, the least"
    capped = f", at most {MAX_UTD}" if fit > MAX_UTD else ""
    return utd, f"{utd} updates of {ms:.0f} ms fit {budget}{capped}"


def choose(task: str, device: str, batch_size: int = 0, cnn: str = "auto", images: bool = True,
           utd: float = 0) -> TrainingSettings:
    """The settings for `task` on `device` ("cpu", "cuda", ...: resolved, not "auto"); `batch_size` 0, `cnn`
    "auto" and `utd` 0 are chosen here, anything else is kept as given. `images` False: nav on its privileged
    state vector (`bench learning --obs state`), an MLP as fast as follow's, so the paper's settings."""
    if cnn not in CNN_CHOICES:
        raise ValueError(f"cnn: one of {CNN_CHOICES}, got {cnn!r}")
    cpu_nav = task == "nav" and images and device == "cpu"
    if cpu_nav:
        why = (f"nav on a CPU: the paper's N = {PAPER_BATCH} takes seconds an update, so N = {CPU_NAV_BATCH}; on a CPU "
               "nav does not reach the paper's figures in 2,000 steps (docs/benchmarks.md, Nav on a CPU)")
    else:
        why = "the paper's settings" if task == "nav" and images else "the paper's settings (MLP: fast on any device)"
    auto_batch = CPU_NAV_BATCH if cpu_nav else PAPER_BATCH
    shared = cnn == "shared"  # auto: separate everywhere (a shared CNN learned nav worse on a CPU: measured)
    if (batch_size and batch_size != auto_batch) or shared:
        why = "as asked"
    auto_utd, utd_why = choose_utd(network_of(task, images), device)
    return TrainingSettings(device, batch_size or auto_batch, shared, why, utd or auto_utd,
                            "as asked" if utd else utd_why)
