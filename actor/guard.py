"""The guard: a small process between the actor and the robot's command channel (docs/contracts.md, "The safety path").

It holds everything the robot's safety depends on, in a process that shares no interpreter lock with the
actor's decoding, network building or inference: its own Zenoh session with the Takeover subscription and
the teleops' liveliness watch (`topics.teleop_alive(robot, "*")`), the freshness deadline, the arbitration
(`actor/arbiter.py`) and the driver's command side (`actor/commanders.py`). The actor's control loop sends
the policy's proposal each tick over a pipe and asks what drove the robot in the period that ended; the
guard commands zero if those proposals go stale. Imports are light (numpy-free: zenoh, msgpack, stdlib).

Threads in the guard: the takeover receiver (drains a Zenoh ring channel: size check, decode, one slot
per teleop: `Arbiter.offer`; no Python runs in Zenoh's own threads for Takeovers), the safety thread
(wakes at once on any input and every `POLL_S`: liveliness, deadlines, decision, command) and the main
thread (the actor's pipe). If the actor's pipe closes (the actor died) the guard stops the robot and
exits; if the guard dies or freezes (its heartbeat in shared memory stops), the actor stops the robot and
exits non-zero.

Started with multiprocessing's *spawn* context: a forked child of a process holding a Zenoh session hangs.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import logging
import os
import signal
import sys
import threading
import time
import traceback
from multiprocessing.connection import Connection
from typing import Any

import zenoh

from pvp4real.actor.arbiter import Arbiter, Period
from pvp4real.actor.commanders import CommandSpec, make_commander
from pvp4real.actor.takeovers import TAKEOVER_MAX_BYTES
from pvp4real.common import topics
from pvp4real.common.config import NetConfig

log = logging.getLogger("pvp4real.guard")
POLL_S = 0.005  # the safety thread's period when nothing arrives: a stale takeover is seen within this
READY_TIMEOUT_S = 60.0
RING_SIZE = 256  # Takeovers waiting to be decoded; small: each may pin a 64 KB receive batch (guard RSS)
REPLY_TIMEOUT_S = 2.0
PERIOD_REPLY_S = 0.1  # a tick waits this long for the guard's account of the period
UNRESPONSIVE_S = 2.0  # a guard whose heartbeat is this old is lost: the actor stops the robot itself and exits
SWITCH_INTERVAL_S = 0.0005
GUARD_NICE = -10  # the guard's scheduling weight over normal processes (about 9x), where allowed


@dataclasses.dataclass(frozen=True)
class GuardConfig:
    """What the guard process is started with (picklable)."""

    robot: str
    net: NetConfig
    spec: CommandSpec
    deadline_s: float
    proposal_timeout_s: float
    unattended: bool = False
    realtime_priority: int = 0


def guard_net(cfg: Any, extra_connect: list[str] | None = None) -> NetConfig:
    """The guard's own session: it must reach the same teleops as the actor. A client goes through the same
    router; a peer connects to the actor's connect endpoints and to the actor's own listen endpoints (two
    peers cannot listen on one port), and listens on the actor's listen host, port chosen by the OS."""
    if cfg.mode == "client":
        return NetConfig(mode="client", connect=list(cfg.connect), zenoh_config=cfg.zenoh_config,
                         lease_ms=cfg.lease_ms, multicast_scouting=cfg.multicast_scouting,
                         insecure=getattr(cfg, "insecure", False))
    own = [_local(e) for e in cfg.listen if not e.endswith(":0")]
    connect = list(dict.fromkeys([*cfg.connect, *own, *(extra_connect or [])]))
    host = _host(cfg.listen[0]) if cfg.listen else "127.0.0.1"
    return NetConfig(mode="peer", connect=connect, listen=[f"tcp/{host}:0"], zenoh_config=cfg.zenoh_config,
                     lease_ms=cfg.lease_ms, multicast_scouting=cfg.multicast_scouting,
                     insecure=getattr(cfg, "insecure", False))  # the actor's own choice, refused or warned alike


def _host(endpoint: str) -> str:
    return endpoint.split("/", 1)[-1].rsplit(":", 1)[0]


def _local(endpoint: str) -> str:
    """A listen endpoint as a local process dials it (0.0.0.0 / [::] → loopback)."""
    proto, rest = endpoint.split("/", 1)
    host, port = rest.rsplit(":", 1)
    return f"{proto}/{'127.0.0.1' if host in ('0.0.0.0', '[::]') else host}:{port}"


# ---------------------------------------------------------------------------------------------------------------
# The guard process


class Guard:
    """The guard's state inside its process (also usable in-process with a given session, for tests)."""

    def __init__(self, cfg: GuardConfig, session: Any, send: Any, heartbeat: Any = None) -> None:
        from pvp4real.common.transport import LivelinessWatch

        self.cfg, self.session, self.send, self.heartbeat = cfg, session, send, heartbeat
        self.commander = make_commander(cfg.spec, session)
        self.arbiter = Arbiter(self.commander, cfg.deadline_s, cfg.proposal_timeout_s, robot=cfg.robot,
                               unattended=cfg.unattended, on_mode=self._on_mode)
        self.errors = 0
        self._stop = threading.Event()
        self._prefix = topics.teleop_alive(cfg.robot, "*")[:-1]
        self.watch = LivelinessWatch(session, topics.teleop_alive(cfg.robot, "*"))
        # A channel, not a Python callback: Zenoh's receive threads never wait for this interpreter's lock (a
        # flood of callbacks starved other links' delivery); the ring is drained at once by our own thread.
        self.sub = session.declare_subscriber(topics.takeover(cfg.robot), zenoh.handlers.RingChannel(RING_SIZE))
        self._ring = self.sub.handler  # received from directly: undeclaring the subscriber then ends recv()
        self.thread = threading.Thread(target=self._safety_loop, name="guard-safety", daemon=True)
        self.receiver = threading.Thread(target=self._receive_loop, name="guard-takeovers", daemon=True)

    def _receive_loop(self) -> None:
        while not self._stop.is_set():
            try:
                sample = self._ring.recv()  # releases the interpreter lock while it waits
            except Exception:  # the subscriber was undeclared (closing), or Zenoh failed: not while running
                if self._stop.is_set():
                    return
                self.errors += 1
                log.error("takeover channel failed:\n%s", traceback.format_exc())
                time.sleep(POLL_S)
                continue
            try:
                self._on_sample(sample)
            except Exception:  # a bug here must not end the takeover path
                self.errors += 1
                log.error("takeover handling failed:\n%s", traceback.format_exc())

    def _on_sample(self, sample: Any) -> None:
        if len(sample.payload) > TAKEOVER_MAX_BYTES:
            self.arbiter.stats.takeovers["oversized"] += 1
            return
        if self.arbiter.offer(sample.payload.to_bytes()) == "accepted":
            self.arbiter.update()  # a live teleop's Takeover acts now, in this thread: no hand-over on the way

    def _on_mode(self, mode: str, reason: str) -> None:
        if mode == "stopped":
            log.warning("robot stopped: %s", reason)
        self.send(("mode", mode, reason, self.arbiter.owner))

    def _teleops(self) -> set[str]:
        return {key[len(self._prefix):] for key in self.watch.alive() if key.startswith(self._prefix)}

    def _safety_loop(self) -> None:
        alive: set[str] | None = None
        while not self._stop.is_set():
            self.arbiter.wake.wait(POLL_S)
            self.arbiter.wake.clear()
            if self.heartbeat is not None:
                self.heartbeat.value = time.monotonic()  # the actor judges the guard alive by this, not by replies
            try:
                now_alive = self._teleops()
                if now_alive != alive:
                    alive = now_alive
                    self.arbiter.set_alive(alive)
                    self.arbiter.wake.clear()
                self.arbiter.update()
            except Exception:  # logged and counted; the next iteration decides again (zero if in doubt)
                self.errors += 1
                log.error("guard safety loop error (%d):\n%s", self.errors, traceback.format_exc())
                self._safe_stop()

    def _safe_stop(self) -> None:
        try:
            self.commander.stop()
        except Exception:
            log.error("guard could not stop the robot:\n%s", traceback.format_exc())

    def handle(self, request: tuple) -> Any:
        """One request from the actor; returns the reply (None: no reply)."""
        kind = request[0]
        if kind == "propose":
            self.arbiter.propose((request[1], request[2]))
            return None
        if kind == "end":
            return ("reply", request[1], dataclasses.astuple(self.arbiter.end_period()), self.arbiter.snapshot())
        if kind == "report":
            return ("reply", request[1], self.report(), None)
        if kind == "sync":  # a paced fake robot, before its world steps: decide now on everything received
            self.arbiter.update()
            return ("reply", request[1], (self.arbiter.heard_sim_seq, self.arbiter.stale_stop()), None)
        raise ValueError(f"unknown guard request {kind!r}")

    def report(self) -> dict[str, Any]:
        s = self.arbiter.stats
        return {"nan_actions": s.nan_actions, "stops": s.stops, "engages": s.engages,
                "engage_latency_ms": list(s.engage_latency_ms), "takeovers": dict(s.takeovers),
                "takeovers_per_teleop": {k: dict(v) for k, v in list(s.per_teleop.items())[:64]},
                "errors": self.errors, "pid": os.getpid()}

    def start(self) -> None:
        self.thread.start()
        self.receiver.start()

    def close(self) -> None:
        self._stop.set()
        self.thread.join(2.0)
        self._safe_stop()
        self.sub.undeclare()
        self.receiver.join(2.0)
        self.watch.close()
        try:
            self.commander.close()
        except Exception:
            log.error("guard: closing the command side failed:\n%s", traceback.format_exc())


def raise_priority(realtime_priority: int) -> str:
    """Before any thread starts (they inherit it): SCHED_FIFO at `realtime_priority` if > 0, else nice GUARD_NICE
    where allowed (root or CAP_SYS_NICE). The guard sleeps but for a few ms of work per input, so on a busy box
    it gets the CPU first; returns what it got, for the log."""
    try:
        if realtime_priority > 0:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(realtime_priority))
            return f"SCHED_FIFO {realtime_priority}"
        os.setpriority(os.PRIO_PROCESS, 0, GUARD_NICE)
        return f"nice {GUARD_NICE}"
    except (OSError, AttributeError) as exc:
        return f"normal scheduling ({exc})"


def guard_main(cfg: GuardConfig, inbox: Connection, outbox: Connection, heartbeat: Any = None) -> None:
    """The guard process: serves the actor's pipe until it closes or says close, then stops the robot."""
    # Ctrl-C in a terminal reaches the whole process group: the actor handles it and tells the guard to close
    # (its pipe closing stops the robot too), so the guard never quits first and looks like a lost guard
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    priority = raise_priority(cfg.realtime_priority)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s guard %(levelname)s %(message)s")
    log.info("guard for %s: %s", cfg.robot, priority)
    sys.setswitchinterval(SWITCH_INTERVAL_S)  # the safety thread gets the lock back quickly from callbacks
    from pvp4real.common.transport import open_session

    lock = threading.Lock()

    def send(message: tuple) -> None:
        with lock, contextlib.suppress(OSError, ValueError):  # the actor gone: the pipe loop below ends too
            outbox.send(message)

    with open_session(cfg.net) as session:
        guard = Guard(cfg, session, send, heartbeat)
        guard.start()
        send(("ready", os.getpid(), str(session.info.zid())))  # the zid: the actor's reach watch ignores it
        try:
            _serve(guard, inbox, send)
        finally:
            guard.close()
            log.info("guard: robot stopped, exiting")


def _serve(guard: Guard, inbox: Connection, send: Any) -> None:
    while True:
        try:
            request = inbox.recv()
        except (EOFError, OSError):
            log.warning("guard: the actor's pipe closed (actor gone): stopping the robot")
            return
        if request[0] == "close":
            send(("reply", request[1], guard.report(), None))
            return
        try:
            reply = guard.handle(request)
        except Exception:
            guard.errors += 1
            log.error("guard: bad request %r:\n%s", request[:1], traceback.format_exc())
            continue
        if reply is not None:
            send(reply)


# ---------------------------------------------------------------------------------------------------------------
# The actor's side


class GuardLostError(RuntimeError):
    """The guard process died or stopped answering: the robot is stopped and the actor exits non-zero."""


class GuardClient:
    """Starts the guard (spawn) and talks to it: `propose(a_n)`, `end_period()`, `report()`, `close()`."""

    def __init__(self, cfg: GuardConfig, on_mode: Any = None) -> None:
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")
        inbox_r, self._to_guard = ctx.Pipe(duplex=False)
        self._from_guard, outbox_w = ctx.Pipe(duplex=False)
        self.cfg, self.on_mode = cfg, on_mode
        self.heartbeat = ctx.RawValue("d", time.monotonic())  # shared memory: the safety thread's last iteration
        self.process = ctx.Process(target=guard_main, args=(cfg, inbox_r, outbox_w, self.heartbeat),
                                   name="pvp4real-guard", daemon=True)
        self.process.start()
        inbox_r.close()
        outbox_w.close()
        self.pid = self.process.pid
        self.zid = ""  # the guard session's Zenoh id, once it is ready
        self.lost = threading.Event()
        self.snapshot: dict[str, Any] = {"mode": "stopped", "reason": "starting", "owner": "", "warning": ""}
        self._ready = threading.Event()
        self._ids = itertools.count(1)
        self._replies: dict[int, Any] = {}
        self._reply_event = threading.Condition()
        self._send_lock = threading.Lock()
        self._pending: set[int] = set()
        self._reader = threading.Thread(target=self._read, name="guard-reader", daemon=True)
        self._reader.start()

    def wait_ready(self, timeout: float = READY_TIMEOUT_S) -> bool:
        deadline = time.monotonic() + timeout
        while not self._ready.wait(0.1):
            if self.lost.is_set() or not self.process.is_alive() or time.monotonic() > deadline:
                return False
        self.heartbeat.value = max(self.heartbeat.value, time.monotonic())
        return True

    def _read(self) -> None:
        while True:
            try:
                message = self._from_guard.recv()
            except (EOFError, OSError):
                self.lost.set()
                with self._reply_event:
                    self._reply_event.notify_all()
                return
            self._dispatch(message)

    def _dispatch(self, message: tuple) -> None:
        kind = message[0]
        if kind == "ready":
            self.zid = str(message[2]) if len(message) > 2 else ""
            self._ready.set()
        elif kind == "mode":
            self.snapshot = {**self.snapshot, "mode": message[1], "reason": message[2], "owner": message[3]}
            if self.on_mode is not None:
                try:
                    self.on_mode(message[1], message[2])
                except Exception:
                    log.error("status on mode change failed:\n%s", traceback.format_exc())
        elif kind == "reply":
            with self._reply_event:
                if message[1] in self._pending:  # a reply that came after its request gave up is dropped
                    self._replies[message[1]] = message[2:]
                self._reply_event.notify_all()

    def _request(self, kind: str, timeout: float = REPLY_TIMEOUT_S) -> tuple:
        rid = next(self._ids)
        with self._reply_event:
            self._pending.add(rid)
        self._put((kind, rid))
        with self._reply_event:
            try:
                if not self._reply_event.wait_for(lambda: rid in self._replies or self.lost.is_set(), timeout):
                    raise GuardLostError(f"the guard (pid {self.pid}) did not answer within {timeout:.1f} s")
                if rid not in self._replies:
                    raise GuardLostError(f"the guard (pid {self.pid}) is gone (exit code {self.process.exitcode})")
                return self._replies.pop(rid)
            finally:
                self._pending.discard(rid)

    def _put(self, message: tuple) -> None:
        try:
            with self._send_lock:
                self._to_guard.send(message)
        except (OSError, ValueError) as exc:
            self.lost.set()
            raise GuardLostError(f"the guard (pid {self.pid}) is gone: {exc}") from None

    def propose(self, a_n: Any) -> None:
        self._put(("propose", float(a_n[0]), float(a_n[1])))

    def end_period(self, timeout: float = PERIOD_REPLY_S) -> Period:
        """What drove the robot in the period that ends now. A guard that does not answer within `timeout`
        counts as stopped for that period (the loop keeps its rhythm: the fake world steps, its base times
        out); one that has not answered for UNRESPONSIVE_S is lost (GuardLostError)."""
        try:
            fields, snapshot = self._request("end", timeout)
        except GuardLostError:
            if self.lost.is_set() or not self.process.is_alive():
                raise
            # judged by the guard's own heartbeat: a reply can also be late because *this* process stalled
            silent = time.monotonic() - self.heartbeat.value
            if silent > UNRESPONSIVE_S:
                self.lost.set()  # no more requests: close() only waits a moment, then kills it
                raise GuardLostError(f"the guard (pid {self.pid}) has been frozen for {silent:.1f} s") from None
            return Period("stopped", None, "the guard is not answering")
        self.snapshot = snapshot
        return Period(*fields)

    def report(self) -> dict[str, Any]:
        return self._request("report")[0]

    def sync(self) -> tuple[int, bool]:
        """The guard decides and commands on everything it has received (this client's proposals included: the
        pipe keeps their order), then says the highest SimState seq a live teleop's Takeover answered (-1: none)
        and whether the robot is stopped only by a stale input (`Arbiter.stale_stop`)."""
        heard, stale = self._request("sync")[0]
        return int(heard), bool(stale)

    @property
    def mode(self) -> str:
        return self.snapshot["mode"]

    @property
    def reason(self) -> str:
        return self.snapshot["reason"]

    def close(self, timeout: float = 10.0) -> dict[str, Any]:
        """Asks the guard to stop the robot and exit; returns its last report ({} if it was gone)."""
        report: dict[str, Any] = {}
        if not self.lost.is_set():
            try:
                report = self._request("close", timeout)[0]
            except GuardLostError as exc:
                log.warning("%s", exc)
        self.process.join(timeout if report else 1.0)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(timeout)
        self._to_guard.close()
        return report
