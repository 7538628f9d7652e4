"""`pvp4real bench view`: the learner's ingest rate with the live view off, on, and on with a stalled viewer.

One learner service (real Zenoh sessions on loopback, real PVP4Real model) per case, in one run, fed the
same burst of Steps as fast as a robot session can publish them: transitions per second from the first
put to the last transition ingested. The stalled viewer is a Foxglove WebSocket client that subscribes to
every channel and then never reads, with a 4 KB receive buffer: the server queues at most
`live_view.BACKLOG` messages for it and drops the oldest. Every case must ingest every Step (no loss, no
gap). Rates on a shared box move with other processes; the view's own cost over the fill and the burst (its thread's
CPU time plus the time in its Zenoh callbacks) does not. The view's counts say what it showed, skipped
(older than the newest at a wake-up) and dropped (arrived while its 64-deep inbox was full).
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from tempfile import TemporaryDirectory
from typing import Any, Literal

import numpy as np

from pvp4real.bench.common import (
    Column,
    free_endpoint,
    json_option,
    learner_option,
    options,
    print_table,
    wait_for,
    write_json,
)
from pvp4real.common import topics, transport
from pvp4real.common.config import NetConfig, option
from pvp4real.common.protocol import Step, encode
from pvp4real.common.sim import make_sim
from pvp4real.learner.config import LearnerConfig
from pvp4real.learner.live_view import SUBPROTOCOL

CASES = ("off", "on", "stalled")
WARMUP = 5  # Steps of a first episode: they make the view advertise its channels before the timed burst
FILL = 60  # then Steps at FILL_HZ, untimed: the view shows each, so a stalled client's queue is full (and
FILL_HZ = 20.0  # dropping) before the timed burst begins; every case gets the same input


@dataclass
class ViewBench:
    """pvp4real bench view: the learner's ingest rate with the live view off, on, and on with a stalled viewer."""

    task: Literal["follow", "nav"] = learner_option("task")
    steps: int = option(2000, "Steps of the timed burst, per case")
    batch_size: int = learner_option("batch_size", default=32)
    rounds: int = option(3, "each case once a round, alternating")
    json: str = json_option()


def make_steps(task: str, robot: str, episode: str, n: int, seed: int = 0, first_seq: int = 0) -> list[bytes]:
    """`n` Steps of one episode from the fake world (real frames), encoded, with takeovers every other 10."""
    sim = make_sim(task, seed=seed)
    frame = sim.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        a_n = rng.uniform(-1, 1, 2).astype(np.float32)
        engaged = (i // 10) % 2 == 1
        step = Step(robot=robot, t=0.2 * i, seq=first_seq + i, episode=episode, index=i, a_n=a_n,
                    a_h=np.array([0.8, 0.0], np.float32) if engaged else None, intervened=engaged,
                    takeover_start=engaged and i % 10 == 0, weights_version=0,
                    rgb=frame.get("rgb"), depth=frame.get("depth"), box=frame.get("box"))
        out.append(encode(step))
        frame = sim.step(a_n) if sim.outcome is None else sim.reset(seed=seed + i)  # the frames only need to be real
    return out


def _stalled_client(view: Any) -> socket.socket:
    """A raw WebSocket client: handshake, subscribe to every channel of `view`, then never read again.

    Its receive buffer is 4 KB, so the server's send path to it is full at once and the SDK's per-client
    queue (`live_view.BACKLOG`) drops the oldest from then on."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect((view.host, view.port))
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall((f"GET / HTTP/1.1\r\nHost: {view.host}:{view.port}\r\nUpgrade: websocket\r\n"
                  f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                  f"Sec-WebSocket-Protocol: {SUBPROTOCOL}\r\n\r\n").encode())
    reply = b""
    while b"\r\n\r\n" not in reply:
        chunk = sock.recv(1)  # byte by byte: not one byte of the first data frame is read
        if not chunk:
            raise RuntimeError("the view closed the connection during the handshake")
        reply += chunk
    if not reply.startswith(b"HTTP/1.1 101"):
        raise RuntimeError(f"handshake refused: {reply.splitlines()[0]!r}")
    ids = [channel.id() for channel in list(view._channels.values())]
    sock.sendall(_masked_text(json.dumps({"op": "subscribe", "subscriptions": [
        {"id": i, "channelId": c} for i, c in enumerate(ids, 1)]}).encode()))
    return sock


def _count_frames(sock: socket.socket, quiet_s: float = 1.0) -> int:
    """Reads what the server sent a stalled client, once it reads, until it is quiet; the data frames in it."""
    sock.settimeout(quiet_s)
    buf = bytearray()
    with contextlib.suppress(OSError):
        while chunk := sock.recv(1 << 16):
            buf += chunk
    count, at = 0, buf.find(b"\r\n\r\n") + 4 if buf.startswith(b"HTTP") else 0
    while at + 2 <= len(buf):
        size, head = buf[at + 1] & 0x7F, 2
        if size == 126:
            size, head = struct.unpack_from(">H", buf, at + 2)[0], 4
        elif size == 127:
            size, head = struct.unpack_from(">Q", buf, at + 2)[0], 10
        if at + head + size > len(buf):
            break
        count += buf[at] & 0x0F == 0x2  # binary: message data
        at += head + size
    return count


def _masked_text(payload: bytes) -> bytes:
    """One client-to-server text frame (clients must mask, RFC 6455 5.3)."""
    mask = os.urandom(4)
    size = len(payload)
    head = bytes([0x81, 0x80 | size]) if size < 126 else bytes([0x81, 0x80 | 126]) + struct.pack(">H", size)
    return head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload))


def _view_cpu(view: Any) -> float:
    """The view's own cost so far: its thread's CPU time plus the time spent in its Zenoh callbacks."""
    return view.thread_cpu_s + view.callback_s if view is not None else 0.0


def _wait_progress(count: Callable[[], int], target: int, idle_s: float) -> None:
    """Until `count()` reaches `target`, or stops growing for `idle_s` (a lost Step: the row then says so)."""
    last, since = count(), time.monotonic()
    while last < target and time.monotonic() - since < idle_s:
        time.sleep(0.01)
        if (now := count()) != last:
            last, since = now, time.monotonic()


def _resend_uncovered(pub: Any, service: Any, sent: list[bytes], idle_s: float, rounds: int = 5) -> int:
    """Like an actor (acknowledged delivery: docs/contracts.md): re-sends what the learner's watermark does not
    cover yet, so a sample Zenoh lost on an overloaded box (a link closed after `wait_before_close`) is counted,
    not lost. `sent[i]` has seq i; returns how many Steps were sent again."""
    resent = 0
    for _ in range(rounds):
        mark = service.marks.get("robot0")
        first = 0 if mark is None else mark + 1
        if first >= len(sent):
            break
        for data in sent[first:]:
            pub.put(data)
        resent += len(sent) - first
        _wait_progress(lambda: (service.marks.get("robot0") or 0) + 1, len(sent), idle_s)
    return resent


def measure(case: str, task: str, steps: int, batch_size: int, run_dir: Path, timeout: float = 300.0,
            idle_s: float = 30.0) -> dict:
    """Ingest rate of one learner service for one case (off / on / stalled) and its no-loss counts."""
    from pvp4real.learner.service import LearnerService

    hub = free_endpoint()
    cfg = LearnerConfig(task=task, listen=[hub], batch_size=batch_size, device="cpu", run_dir=str(run_dir),
                        view=case != "off", view_port=0, checkpoint_every_steps=10**6)
    warm = make_steps(task, "robot0", "robot0-warm-0", WARMUP + FILL)
    burst = make_steps(task, "robot0", "robot0-b-1", steps, first_seq=WARMUP + FILL)
    with transport.open_session(cfg) as learner_session, \
            transport.open_session(NetConfig(connect=[hub])) as robot_session:
        service = LearnerService(cfg, learner_session, run_dir)
        stop = threading.Event()
        thread = threading.Thread(target=service.run, args=(stop,), daemon=True)
        thread.start()
        pub = transport.declare_publisher(robot_session, topics.step("robot0"), transport.STEP)
        if not transport.wait_matching(pub, 10.0):
            raise RuntimeError("the learner's Step subscriber never matched")
        for data in warm[:WARMUP]:
            pub.put(data)
        wait_for(lambda: service.ingest.stats.steps >= WARMUP, timeout, "the warm-up Steps", 0.01)
        if service.view is not None:
            wait_for(lambda: len(service.view._channels) >= 2, timeout, "the view's channels", 0.01)
        client = _stalled_client(service.view) if case == "stalled" else None
        logged_before = service.view.counts["logged"] if service.view is not None else 0
        cpu_before = _view_cpu(service.view)  # the view's cost from here: fill and burst
        for data in warm[WARMUP:]:
            pub.put(data)
            time.sleep(1.0 / FILL_HZ)
        _wait_progress(lambda: service.ingest.stats.steps, WARMUP + FILL, idle_s)
        started = time.monotonic()
        for data in burst:
            pub.put(data)
        _wait_progress(lambda: service.ingest.stats.steps, WARMUP + FILL + steps, idle_s)
        elapsed = time.monotonic() - started
        resent = _resend_uncovered(pub, service, [*warm, *burst], idle_s)
        view_cpu = _view_cpu(service.view) - cpu_before
        view = service.view.tracks["robot0"] if service.view is not None else None
        dropped = service.view.dropped_steps() if service.view is not None else 0
        stop.set()
        thread.join(timeout)
        logged = service.view.counts["logged"] - logged_before if service.view is not None else 0
        delivered = -1
        if client is not None:
            delivered = _count_frames(client)  # what it would have read: the rest was dropped for it
            client.close()
        service.close()
        pub.undeclare()
    s = service.ingest.stats
    return {"case": case, "task": task, "steps": steps, "transitions_per_s": round((steps - 1) / elapsed, 1),
            "resent": resent,
            "steps_ingested": s.steps - WARMUP - FILL, "gaps": s.gaps, "missing_steps": s.missing_steps,
            "bad": service.bad, "view_shown": view.shown if view else 0, "view_skipped": view.skipped if view else 0,
            "view_dropped": dropped, "logged_while_stalled": logged if client is not None else 0,
            "delivered_to_stalled": max(delivered, 0), "view_cpu_ms": round(view_cpu * 1e3, 1),
            "view_cpu_share": round(view_cpu / elapsed, 4),
            "view_log_max_ms": round(service.view.log_max_s * 1e3, 3) if service.view else 0.0}


def measure_drops(steps: int = 800) -> dict:
    """A stalled client of a live view that shows `steps` RGB-D Steps (about 27 KB of views each, more than
    the kernel's socket buffers and the SDK's queue hold): what was logged, what reached the client."""
    from pvp4real.common.transport import open_session
    from pvp4real.learner.live_view import LiveView

    with open_session(NetConfig(listen=[free_endpoint()])) as session:
        view = LiveView(session, LearnerConfig(view=True, view_port=0))
        data = make_steps("nav", "robot0", "robot0-d-0", 2)
        key = topics.step("robot0")
        view._show_step(key, data[0], time.monotonic())  # advertises the channels
        client = _stalled_client(view)
        time.sleep(0.5)  # the subscription reaches the server
        logged_before, started = view.counts["logged"], time.monotonic()
        for _ in range(steps):
            view._show_step(key, data[1], time.monotonic())
        elapsed = time.monotonic() - started
        logged = view.counts["logged"] - logged_before
        delivered = _count_frames(client)
        client.close()
        view.close()
    return {"steps_shown": steps, "messages_logged": logged, "delivered_to_stalled": delivered,
            "log_max_ms": round(view.log_max_s * 1e3, 3), "show_ms_per_step": round(elapsed / steps * 1e3, 3)}


def run(task: str, steps: int, batch_size: int, rounds: int = 1, cases: tuple[str, ...] = CASES,
        progress: Callable[[str], None] = print) -> list[dict]:
    """Every case once a round, rounds alternating, so load from other processes hits all cases alike."""
    rows = []
    with TemporaryDirectory(prefix="pvp4real-bench-view-") as tmp:
        for r in range(rounds):
            for case in cases:
                progress(f"round {r + 1}/{rounds}, view {case}: {steps} {task} Steps ...")
                rows.append({"round": r + 1, **measure(case, task, steps, batch_size, Path(tmp) / f"{case}-{r}")})
    return rows


COLUMNS = (Column("round", "round"), Column("view", "case", align="<"),
           Column("transitions/s", "transitions_per_s", ".1f"),
           Column("ingested", "steps_ingested"), Column("gaps", "gaps"), Column("shown", "view_shown"),
           Column("skipped", "view_skipped"), Column("dropped", "view_dropped"),
           Column("log max ms", "view_log_max_ms", ".3f"), Column("view cpu ms", "view_cpu_ms", ".1f"))


def print_report(rows: list[dict]) -> None:
    print_table(COLUMNS, rows)
    for r in rows:
        if r["case"] == "stalled":
            print(f"round {r['round']}: the stalled client was sent {r['delivered_to_stalled']} of the "
                  f"{r['logged_while_stalled']} messages logged after it subscribed (socket buffers hold "
                  "a box-task run's messages; bench view's RGB-D line overflows them)")
    for case in dict.fromkeys(r["case"] for r in rows):
        rates = [r["transitions_per_s"] for r in rows if r["case"] == case]
        print(f"median {case:<8} {float(np.median(rates)):>11.1f} transitions/s over {len(rates)} round(s)")


def cli(argv: list[str]) -> int:
    cfg = options(ViewBench, "view", argv)
    rows = run(cfg.task, cfg.steps, cfg.batch_size, cfg.rounds)
    print_report(rows)
    drops = measure_drops()
    print(f"a stalled client of a view showing {drops['steps_shown']} RGB-D Steps was sent "
          f"{drops['delivered_to_stalled']} of {drops['messages_logged']} messages (the rest dropped for it); "
          f"showing a Step took {drops['show_ms_per_step']:.2f} ms, the longest log call {drops['log_max_ms']:.2f} ms")
    write_json(cfg.json, "view", cfg, rows, {"stalled_client": drops})
    return 0 if all(r["steps_ingested"] == cfg.steps and r["gaps"] == 0 for r in rows) else 1
