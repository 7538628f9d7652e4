"""Training settings chosen by device when the user leaves them at auto.

On a GPU, and for the follow task's MLP anywhere, the paper's settings: N = 1024, actor and critic each
with their own CNN. Nav's RGB-D CNN on a CPU is another matter: one update at the paper's settings takes
about 4.5 s on one thread of a 2-core laptop, so 2,000 of them take 2.5 hours. There the learner takes
N = 64 and keeps the paper's separate CNNs: measured on nav (docs/benchmarks.md, "Nav on a CPU"), one CNN shared by
actor and critic (SB3's `share_features_extractor`) is 1.9x faster per update but learned worse at N = 64,
and N = 256 costs 3x the time per update. No CPU setting measured reaches the paper's nav figures in 2,000
steps: the log says so. Whatever is chosen is logged with the reason; `--batch-size` and `--cnn` override.
"""

from __future__ import annotations

from dataclasses import dataclass

PAPER_BATCH = 1024
CPU_NAV_BATCH = 64
CNN_CHOICES = ("auto", "separate", "shared")


@dataclass(frozen=True)
class TrainingSettings:
    """What a learner trains with: the device, N, whether actor and critic share one CNN, and why."""

    device: str
    batch_size: int
    share_features: bool
    why: str

    def describe(self) -> str:
        cnn = "one CNN shared by actor and critic" if self.share_features else "separate networks"
        return f"device {self.device}, N = {self.batch_size}, {cnn} ({self.why})"


def choose(task: str, device: str, batch_size: int = 0, cnn: str = "auto", images: bool = True) -> TrainingSettings:
    """The settings for `task` on `device` ("cpu", "cuda", ...: resolved, not "auto"); `batch_size` 0 and
    `cnn` "auto" are chosen here, anything else is kept as given. `images` False: nav on its privileged state
    vector (`bench learning --obs state`), an MLP as fast as follow's, so the paper's settings."""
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
    return TrainingSettings(device, batch_size or auto_batch, shared, why)
