"""The actor's live status for a person at its terminal: a line every few seconds, a summary at exit.

Built from what anyone on the network sees: the actor's own Status (a local subscriber), the learner's
and the teleops' liveliness tokens, plus the actor's counters. It says when no learner for the actor's
policy is alive (Steps then wait in the spool) and when no teleop of its robot id is.
"""

from __future__ import annotations

import contextlib
import logging
import time
from typing import Any

import zenoh

from pvp4real.actor.config import ActorConfig
from pvp4real.common import progress, topics, transport
from pvp4real.common.protocol import DecodeError, Status, decode


class ActorProgress:
    """One progress line every `every_s` from the actor's Status and the liveliness of its peers."""

    def __init__(self, session: zenoh.Session, cfg: ActorConfig, actor: Any, log: logging.Logger,
                 every_s: float = progress.EVERY_S) -> None:
        self.cfg, self.actor, self.log = cfg, actor, log
        self.status_sub = session.declare_subscriber(topics.status(cfg.robot), zenoh.handlers.RingChannel(1))
        self.learner = transport.LivelinessWatch(session, topics.learner_alive(cfg.policy))
        self.teleops = [transport.LivelinessWatch(session, topics.robot_alive(cfg.robot, "teleop")),
                        transport.LivelinessWatch(session, topics.teleop_alive(cfg.robot, topics.ANY))]
        self.status: Status | None = None
        self.rate = progress.Rate()
        self.learner_was: bool | None = None
        self.version: tuple[int, float | None] = (-1, None)  # (version in use, when this process first saw it)
        self.ticker = progress.Ticker(every_s, self.line, log, self.summary)

    def start(self) -> ActorProgress:
        self.ticker.start()
        return self

    def _newest_status(self) -> Status | None:
        sample = self.status_sub.try_recv()
        if sample is not None:
            with contextlib.suppress(DecodeError):  # our own Status: the protocol's tests cover its decoding
                self.status = decode(sample.payload.to_bytes(), Status)
        return self.status

    def _learner_alive(self) -> bool:
        alive = bool(self.learner.alive())
        if alive != self.learner_was:
            if not alive:
                self.log.warning("no learner for policy %r is alive: Steps wait in the spool until one starts "
                                 "(is the learner running, with --policy %s, on this network?)", self.cfg.policy,
                                 self.cfg.policy)
            elif self.learner_was is not None:
                self.log.info("the learner for policy %r is alive", self.cfg.policy)
            self.learner_was = alive
        return alive

    def _weights_age(self, status: Status | None) -> float | None:
        """Seconds since the version in use changed, on this clock (never the learner's stamp: other host)."""
        now = time.monotonic()
        if status is not None and status.weights_version != self.version[0]:
            self.version = (status.weights_version, now)
        return None if self.version[1] is None else now - self.version[1]

    def line(self) -> str:
        status = self._newest_status()
        report = self.actor.report()
        teleop = any(w.alive() for w in self.teleops)
        return progress.actor_line(status, report, self._learner_alive(), teleop, self.rate(report.get("steps", 0)),
                                   self._weights_age(status))

    def summary(self) -> str:
        return progress.actor_summary(self.actor.report())

    def close(self) -> None:
        self.ticker.close()
        for watch in (self.learner, *self.teleops):
            watch.close()
        self.status_sub.undeclare()
