"""The actor's Status: what a person at the teleop sees of the robot (mode, reason, warnings, weights, rates)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from pvp4real.actor.config import ActorConfig
from pvp4real.actor.guard import GuardClient
from pvp4real.actor.periods import LoopStats
from pvp4real.actor.steps import StepSender
from pvp4real.actor.weights import PolicyHolder
from pvp4real.common import topics
from pvp4real.common.protocol import Status, encode
from pvp4real.common.recording import Recorder

TEXT_LIMIT = 200  # bytes of each free-text field


class StatusReporter:
    """Publishes Status (every STATUS_PERIOD_S from the loop, at once on a mode change or when other weights are
    in use: the learner publishes the next weights once the last are reported in use) and records it."""

    def __init__(self, cfg: ActorConfig, pub: Any, guard: GuardClient, policy: PolicyHolder, sender: StepSender,
                 stats: LoopStats, episode: Callable[[], str], recorder: Recorder | None, open_link: str) -> None:
        self.cfg, self.pub, self.guard, self.policy, self.sender = cfg, pub, guard, policy, sender
        self.stats, self.episode, self.recorder, self.open_link = stats, episode, recorder, open_link
        self.seq = 0
        self.sent_at = -math.inf  # monotonic time of the last Status
        self.reported_version = -1  # the weights version the last Status named

    def weights_changed(self) -> bool:
        """Other weights are in use than the last Status said."""
        return self.policy.version != self.reported_version

    def publish(self, mode: str | None = None, reason: str | None = None) -> None:
        ticks = list(self.stats.tick_ms)
        recent = list(self.stats.intervened)
        self.seq += 1
        self.sent_at = time.monotonic()
        snap = self.guard.snapshot
        self.reported_version = self.policy.version
        msg = Status(robot=self.cfg.robot, t=time.monotonic(), seq=self.seq,
                     mode=mode or snap["mode"], reason=(snap["reason"] if reason is None else reason)[:TEXT_LIMIT],
                     owner=snap.get("owner", "")[:TEXT_LIMIT], warning=self._warning()[:TEXT_LIMIT],
                     weights_version=self.reported_version, weights_refused=self.policy.weights_refused,
                     takeover_rate=float(np.mean(recent)) if recent else 0.0,
                     tick_hz=self.cfg.rate_hz * self.cfg.speedup,
                     tick_p99_ms=float(np.percentile(ticks, 99)) if ticks else 0.0,
                     steps=self.stats.steps, episode=self.episode(), spooled=len(self.sender.spool),
                     policy_source=_tail(self.policy.source, TEXT_LIMIT), policy_hash=self.policy.policy_hash,
                     frozen=self.policy.frozen)
        data = encode(msg)
        self.pub.put(data)
        if self.recorder is not None:
            self.recorder.write(topics.status(self.cfg.robot), "Status", data)

    def _warning(self) -> str:
        """What a person must know, most urgent first: the guard's (ignored teleop), refused weights, an open link."""
        parts = (self.guard.snapshot.get("warning", ""), self.policy.warning(), self._spool_warning(), self.open_link)
        return "; ".join(p for p in parts if p)

    def _spool_warning(self) -> str:
        spool = self.sender.spool
        full = "spool disk full: never-sent Steps dropped" if spool.disk_full else ""
        damaged = f"spool: {spool.damaged} damaged records quarantined" if spool.damaged else ""
        return "; ".join(p for p in (full, damaged) if p)


def _tail(text: str, limit: int) -> str:
    """The end of `text` in at most `limit` bytes of UTF-8 (a path's last folders say the most)."""
    return text.encode()[-limit:].decode(errors="ignore")
