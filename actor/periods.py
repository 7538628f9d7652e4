"""Control periods into Steps: what the tick drafts at a period's start becomes a Step when the period ends.

A Step describes one control period: the frame seen at its start, the policy's a_n, and what drove the
robot at its end (the person's a_h if a takeover was engaged then). It is published when the period ends,
at the next tick. Periods the robot spent stopped produce no Step: the learner sees a gap there and never
bridges it. A terminal Step (`done`) carries the last frame and the end reason; its `a_n` is zero.
Episode ids are `<robot>-<boot>-<n>`: a restarted actor never reuses one.
"""

from __future__ import annotations

import collections
import time
import uuid
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pvp4real.actor.arbiter import Period
from pvp4real.actor.config import ActorConfig
from pvp4real.actor.inbox import history
from pvp4real.actor.observation import Frame
from pvp4real.actor.steps import StepSender
from pvp4real.common.protocol import Step, encode


@dataclass
class Draft:
    """A Step waiting for its period to end."""

    index: int
    frame: Frame
    a_n: np.ndarray
    weights_version: int
    tick_ms: float = 0.0


@dataclass
class EpisodeLog:
    episode: str
    published: int = 0
    contiguous: bool = True  # no Step of it skipped (stopped periods)
    gaps: int = 0  # runs of stopped periods followed by a published Step: the gaps the learner counts
    outcome: str = ""


@dataclass
class LoopStats:
    ticks: int = 0
    steps: int = 0
    jitter_ms: collections.deque = field(default_factory=history)
    tick_ms: collections.deque = field(default_factory=lambda: collections.deque(maxlen=500))
    episodes: list[EpisodeLog] = field(default_factory=list)
    intervened: collections.deque = field(default_factory=lambda: collections.deque(maxlen=200))


class Periods:
    """The episode, the index within it, the delivery seq and the draft of the period under way."""

    def __init__(self, cfg: ActorConfig, sender: StepSender, stats: LoopStats) -> None:
        self.cfg, self.sender, self.stats = cfg, sender, stats
        self.boot = uuid.uuid4().hex[:8]  # new episode ids after every restart
        self.seq = 0  # the newest Step's delivery seq
        self.episode = ""
        self.index = 0
        self._pending: Draft | None = None
        self._prev_intervened = False
        self._in_gap = False  # periods were skipped (stopped) since the last Step of this episode

    def new_episode(self) -> None:
        self.episode = f"{self.cfg.robot}-{self.boot}-{len(self.stats.episodes):05d}"
        self.index = 0
        self._prev_intervened = False
        self._in_gap = False
        self.stats.episodes.append(EpisodeLog(self.episode))

    def start(self, frame: Frame, a_n: np.ndarray, version: int) -> Draft:
        """A period begins: its Step's draft (a_n made finite and clipped for the wire)."""
        wire_a_n = np.clip(np.nan_to_num(a_n, nan=0.0, posinf=0.0, neginf=0.0), -1.0, 1.0).astype(np.float32)
        self._pending = Draft(self.index, frame, wire_a_n, version)
        self.index += 1
        return self._pending

    def end(self, period: Period) -> None:
        """The period under way ended as the guard says: its Step goes out (stopped: none, a gap)."""
        draft, self._pending = self._pending, None
        if draft is None:
            return
        if period.mode == "stopped":
            self.stats.episodes[-1].contiguous = False
            self._prev_intervened = False
            self._in_gap = True
            return
        intervened = period.mode == "human" and period.a_h is not None
        a_h = np.asarray(period.a_h, np.float32) if intervened else None
        step = self._step(draft, a_h=a_h, intervened=intervened,
                          takeover_start=intervened and not self._prev_intervened,
                          teleop=period.teleop if intervened else "",
                          takeover_seq=period.takeover_seq if intervened else -1)
        self._prev_intervened = intervened
        self.stats.intervened.append(intervened)
        self._send(step)

    def terminal(self, frame: Frame, outcome: str, version: int) -> None:
        draft = Draft(self.index, frame, np.zeros(2, np.float32), version)
        self._send(self._step(draft, done=True, terminal_reason=outcome))
        self.stats.episodes[-1].outcome = outcome

    def _step(self, draft: Draft, **fields: Any) -> Step:
        self.seq += 1
        frame = draft.frame
        return Step(robot=self.cfg.robot, t=time.monotonic(), seq=self.seq, episode=self.episode,
                    index=draft.index, a_n=draft.a_n, weights_version=draft.weights_version,
                    tick_ms=float(draft.tick_ms), rgb=frame.get("rgb"), depth=frame.get("depth"),
                    box=frame.get("box"), **fields)

    def _send(self, step: Step) -> None:
        data = encode(step, self.cfg.jpeg_quality)
        self.sender.submit(data, step.intervened)
        self.stats.steps += 1
        self.stats.episodes[-1].published += 1
        self.stats.episodes[-1].gaps += int(self._in_gap)
        self._in_gap = False
