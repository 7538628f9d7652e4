"""The model and what feeds it, and the two training schedules the learner picks one of at start.

`Training` holds the model, its lock, the transitions the drain thread made ready, and the counts: `made`
(transitions built), `fed` (in the buffers) and `updates`. A schedule turns those into updates:

- `FreeRunning`: every ready transition joins the buffers, then updates run whenever fewer than
  `utd_max` × fed have been made; weights go out on the publisher's own policy (time or update count).
- `Paced` (lockstep with paced fake robots): one transition in, then the `utd` updates it is owed, then the
  next, so the updates do not depend on when Steps arrive; once nothing is ready nor owed it publishes weights at
  once and a Trained mark per robot (`learner/pace.py`). It also waits for a Step's Takeover before the
  label check, since the Takeover's copy may come after the Step.
"""

from __future__ import annotations

import collections
import threading
import time
from typing import Any

from pvp4real.common.config import resolve_device
from pvp4real.common.protocol import Step, Trained
from pvp4real.learner.config import LearnerConfig
from pvp4real.learner.ingest import Transition
from pvp4real.learner.labels import PACED_WAIT_S, TakeoverLedger
from pvp4real.learner.pace import TrainedMarks

MAX_CHUNK = 4  # updates per schedule step, between which ready transitions join the buffers
DRAIN_WAIT_S = 0.05


def training_settings(cfg: LearnerConfig) -> Any:
    """N, the CNN layout and utd for this device (`learner.settings`: auto picks the CPU's for nav on a CPU)."""
    from pvp4real.learner.settings import choose

    return choose(cfg.task, resolve_device(cfg.device), cfg.batch_size, cfg.cnn, utd=cfg.utd)


def per_transition(cfg: LearnerConfig) -> float:
    """Updates per transition the schedule trains up to: paced, exactly `utd`; free-running, at most `utd_max`."""
    return training_settings(cfg).utd if cfg.paced else cfg.utd_max


def model_kwargs(cfg: LearnerConfig) -> dict[str, Any]:
    """PVP4Real's keyword arguments from the learner's config (benchmarks build their models from it too)."""
    settings = training_settings(cfg)
    return {"variant": cfg.variant, "learning_rate": cfg.learning_rate, "buffer_size": cfg.buffer_size,
            "batch_size": settings.batch_size, "tau": cfg.tau, "gamma": cfg.gamma, "proxy_value": cfg.proxy_value,
            "bc_weight": cfg.bc_weight, "seed": cfg.seed, "device": cfg.device, "augment": cfg.augment,
            "policy_kwargs": {"share_features_extractor": settings.share_features}}


def make_model(cfg: LearnerConfig) -> Any:
    from pvp4real.common.obs import action_space, observation_space
    from pvp4real.learner import PVP4Real

    return PVP4Real.from_spaces(observation_space(cfg.task), action_space(), **model_kwargs(cfg))


def feed(model: Any, t: Transition) -> None:
    model.add_transition(t.obs, t.next_obs, t.a_n, t.a_h, t.intervened, t.takeover_start, t.done, t.timeout,
                         source=t.robot)  # frames linked per robot: ~1 frame a step however many robots


class Training:
    """The model, its lock and its feed: the drain thread hands transitions over, the training thread feeds them."""

    def __init__(self, model: Any, per_transition: float, fed: int = 0, updates: int = 0) -> None:
        self.model, self.per_transition = model, per_transition  # paced: utd; free-running: utd_max
        self.lock = threading.Lock()  # the model: training, feeding, exporting weights and checkpoints
        self.ready: collections.deque[Transition] = collections.deque()  # drain → training
        self.work = threading.Condition()
        self.fed, self.updates = fed, updates
        self.made = fed  # transitions built so far (all robots); a resumed run's are all fed

    def hand_over(self, transition: Transition) -> None:
        self.ready.append(transition)
        self.made += 1

    def wake(self) -> None:
        with self.work:
            self.work.notify_all()

    def wait_for_work(self) -> None:
        with self.work:
            if not self.ready:
                self.work.wait(DRAIN_WAIT_S)

    def feed_one(self) -> None:
        with self.lock:
            feed(self.model, self.ready.popleft())
            self.fed += 1

    def feed_ready(self) -> None:
        """Every transition the drain thread made ready joins the buffers (under the model lock, briefly)."""
        if not self.ready:
            return
        with self.lock:
            while self.ready:
                feed(self.model, self.ready.popleft())
                self.fed += 1

    def owed(self) -> int:
        return int(self.per_transition * self.fed) - self.updates

    def behind(self) -> bool:
        return self.owed() > 0 and self.fed > 0

    def update_owed(self) -> None:
        n = min(MAX_CHUNK, self.owed())
        with self.lock:
            self.model.train(gradient_steps=n)
        self.updates += n

    def report(self) -> dict[str, Any]:
        rb = self.model.replay_buffer
        return {"fed": self.fed, "updates": self.updates, "batch_size": self.model.batch_size,
                "share_features": bool(self.model.policy.share_features_extractor), "device": str(self.model.device),
                "ready": len(self.ready), "human_rows": rb.human.size(), "buffers": _buffers(rb)}


def _buffers(rb: Any) -> dict[str, Any]:
    """Rows in D_h and D_n, frames stored (0 without images) and replay bytes per stored step."""
    size = rb.size()
    return {"human": rb.human.size(), "novice": rb.novice.size(),
            "frames": rb.frames.frames_in_use if rb.frames is not None else 0,
            "bytes_per_step": round(rb.storage_bytes() / size, 1) if size else 0.0}


class FreeRunning:
    """Trains as fast as it can beside ingest: `utd_max` bounds the updates, it is not a debt paid at exit."""

    paced = False

    def __init__(self, training: Training, publisher: Any) -> None:
        self.training, self.publisher = training, publisher

    def before_label_check(self, step: Step, labels: TakeoverLedger) -> None:
        """Free-running, a Step's label is checked against the Takeovers received so far."""

    def step_taken(self, robot: str, seq: int, transition: Transition | None) -> None:
        """The drain thread took a Step of `robot` (`seq` its watermark); its transition, if any, goes to training."""
        if transition is not None:
            self.training.hand_over(transition)
            self.training.wake()

    def step(self) -> None:
        training = self.training
        training.feed_ready()
        if training.behind():
            training.update_owed()
        elif not training.ready:
            training.wait_for_work()
        self.publisher.maybe_queue()

    def finish_owed(self) -> int:
        """Updates a stopping learner still makes: up to one per transition."""
        fed = self.training.fed
        return int(min(1.0, self.training.per_transition) * fed) - self.training.updates if fed else 0

    def report(self) -> dict[str, Any]:
        return {"paced": False, "utd_max": self.training.per_transition, "trained_marks": {}}


class Paced(FreeRunning):
    """Lockstep: one transition in, then its `utd` updates, then the next; idle, weights and Trained marks."""

    paced = True

    def __init__(self, training: Training, publisher: Any) -> None:
        super().__init__(training, publisher)
        self.marks = TrainedMarks()  # per robot, the highest Step seq all of whose transitions are trained

    def before_label_check(self, step: Step, labels: TakeoverLedger) -> None:
        labels.wait_for(step, PACED_WAIT_S)  # its copy of the Takeover may come after the Step

    def step_taken(self, robot: str, seq: int, transition: Transition | None) -> None:
        """Also notes what the robot's Trained mark waits for (woken even with no transition: the mark moves)."""
        if transition is not None:
            self.training.hand_over(transition)
        self.marks.taken(robot, seq, self.training.made)
        self.training.wake()

    def step(self) -> None:
        training = self.training
        if training.behind():
            training.update_owed()
        elif training.ready:
            training.feed_one()
        else:
            self._publish_trained()
            training.wait_for_work()

    def _publish_trained(self) -> None:
        """Idle: the weights that reflect every update (if they changed), then each robot's mark that moved,
        carrying that version (the weights thread puts them in this order)."""
        moved = self.marks.trained(self.training.fed)
        updates = self.training.updates
        if self.publisher.changed():
            self.publisher.queue()
        if not moved:
            return
        now, version = time.monotonic(), self.publisher.queued_version
        self.publisher.queue_marks({robot: Trained(robot=robot, t=now, seq=seq, version=version, updates=updates)
                                    for robot, seq in moved.items()})

    def finish_owed(self) -> int:
        """All it owes: exactly `utd` per transition, as every paced run makes."""
        fed = self.training.fed
        return int(self.training.per_transition * fed) - self.training.updates if fed else 0

    def report(self) -> dict[str, Any]:
        return {"paced": True, "utd": self.training.per_transition, "trained_marks": self.marks.snapshot()}


def schedule_for(cfg: LearnerConfig, training: Training, publisher: Any) -> FreeRunning:
    return (Paced if cfg.paced else FreeRunning)(training, publisher)
