"""The learner's live view: every robot's camera, box, mode, a_n beside a_h, weights and link, in Foxglove.

A Foxglove WebSocket server (the `foxglove-sdk` package) on `cfg.view_host:cfg.view_port`, fed by this view's
*own* Zenoh subscribers on every robot's Step and Status keys, apart from the learner's ingest:
- the Zenoh callbacks only stamp the arrival time and append to a bounded deque (newest wins: a full one
  drops its oldest), so a slow view never backs up Zenoh, nor the learner's Step drain;
- one view thread wakes at most `VIEW_HZ` times a second and shows each robot's newest Step and Status
  (at the robot's 5 Hz that is every Step; under a replay burst the view skips, the learner never does);
- the SDK queues at most `BACKLOG` messages per WebSocket client and drops the oldest for a client that
  does not read (its own Rust threads, not this interpreter), so a stalled viewer costs nothing here.
Messages are `common.views` (the same topics and schemas as the MCAP record, so one layout serves both),
plus two live-only topics per robot: `<step key>/link` (link timing from arrival spacing, weights lag,
takeover rate) and the Status view `<status key>/scalars`. Link latency never compares two machines'
clocks: it is this host's arrival spacing against the sender's own stamps, and the one-way delay above
the smallest seen. At exit it writes `view.png`: camera, a_n/a_h plot and mode strip (`render_view`).
"""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pvp4real.common import topics
from pvp4real.common.config import ConfigError, is_loopback
from pvp4real.common.protocol import DecodeError, Status, Step, decode, weights_label
from pvp4real.common.views import CANVAS, View, status_views, step_views
from pvp4real.learner.config import LearnerConfig

log = logging.getLogger("pvp4real.learner.view")
VIEW_HZ = 20.0  # the view thread's wake-ups per second: 4x the robot's 5 Hz, so at real rate every Step shows
INBOX = 64  # arrivals kept per stream between wake-ups (newest wins)
BACKLOG = 256  # messages the SDK queues per client before dropping that client's oldest
HISTORY = 300  # Steps per robot kept for the picture (a minute at 5 Hz)
TAKEOVER_WINDOW = 100
PNG_NAME = "view.png"
SUBPROTOCOL = "foxglove.sdk.v1"  # the SDK's name for foxglove.websocket.v1 (same frames)
LINK_SCHEMA = {
    "type": "object", "title": "pvp4real.StepLink",
    "properties": {name: {"type": "number"} for name in (
        "arrival_gap_ms", "sender_gap_ms", "jitter_ms", "delay_above_min_ms", "weights_lag",
        "learner_weights_version", "takeover_rate", "shown", "skipped")},
}


@dataclasses.dataclass
class Shown:
    """What the picture needs of one Step (no images but the newest)."""

    index: int
    episode: str
    a_n: np.ndarray
    a_h: np.ndarray | None
    intervened: bool
    weights_version: int = -1


@dataclasses.dataclass
class Track:
    """One robot as the view sees it."""

    history: collections.deque = dataclasses.field(default_factory=lambda: collections.deque(maxlen=HISTORY))
    takeovers: collections.deque = dataclasses.field(
        default_factory=lambda: collections.deque(maxlen=TAKEOVER_WINDOW))
    frame: np.ndarray | None = None  # newest RGB (HxWx3, RGB order)
    box: np.ndarray | None = None  # newest box (cx, cy, w, h, valid), normalised
    status: Status | None = None
    last: tuple[int, float, float] | None = None  # (seq, sender t, arrival) of the previous Step shown
    min_delay: float = float("inf")  # smallest arrival - sender t seen (an unknown clock offset plus the delay)
    shown: int = 0
    skipped: int = 0


def check_host(cfg: LearnerConfig) -> None:
    """The live view has no TLS or authentication: a non-loopback address needs the explicit insecure flag."""
    if not is_loopback(cfg.view_host) and not getattr(cfg, "insecure", False):
        raise ConfigError(f"view_host: {cfg.view_host} is not loopback; exposing the live view needs --insecure")


class LiveView:
    """The Foxglove server and its own subscribers on an open session; `close()` stops it and writes the picture."""

    def __init__(self, session: Any, cfg: LearnerConfig, weights_version: Callable[[], int] | None = None,
                 run_dir: Path | None = None) -> None:
        import foxglove

        check_host(cfg)
        if not is_loopback(cfg.view_host):
            log.warning("live view on %s:%d: plaintext and unauthenticated (--insecure)", cfg.view_host, cfg.view_port)
        self._foxglove = foxglove
        self.weights_version, self.run_dir = weights_version, run_dir
        self.tracks: dict[str, Track] = collections.defaultdict(Track)
        self.counts = {"steps_in": 0, "steps_taken": 0, "status_in": 0, "bad": 0, "errors": 0, "logged": 0}
        self.log_max_s = 0.0  # the longest one channel.log took: the SDK queues and returns, whatever clients do
        self.thread_cpu_s = 0.0  # CPU time of the view thread (load from other processes does not count)
        self.callback_s = 0.0  # wall time inside this view's Zenoh callbacks (Zenoh's threads)
        self._steps: collections.deque = collections.deque(maxlen=INBOX)
        self._statuses: collections.deque = collections.deque(maxlen=INBOX)
        self._channels: dict[str, Any] = {}
        self._context = foxglove.Context()
        try:
            self.server = foxglove.start_server(name="pvp4real learner", host=cfg.view_host, port=cfg.view_port,
                                                context=self._context, message_backlog_size=BACKLOG)
        except RuntimeError as exc:
            raise RuntimeError(f"live view: cannot serve on {cfg.view_host}:{cfg.view_port} ({exc}); choose another "
                               "--view-port (0: any free one)") from exc
        self.host, self.port = cfg.view_host, self.server.port
        self._stop = threading.Event()
        self._subs = [session.declare_subscriber(topics.step(topics.ANY), self._on_step),
                      session.declare_subscriber(topics.status(topics.ANY), self._on_status)]
        self._thread = threading.Thread(target=self._loop, name="view", daemon=True)
        self._thread.start()
        log.info("live view: %s (Foxglove: Open connection > Foxglove WebSocket)", self.url)

    def dropped_steps(self) -> int:
        """Steps that arrived while the inbox was full (newest wins): never shown, and never missed by the learner."""
        return self.counts["steps_in"] - self.counts["steps_taken"] - len(self._steps)

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    # ------------------------------------------------------------------ Zenoh callbacks: stamp and append only
    def _on_step(self, sample: Any) -> None:
        arrival = time.monotonic()
        self._steps.append((arrival, str(sample.key_expr), sample.payload.to_bytes()))
        self.counts["steps_in"] += 1
        self.callback_s += time.monotonic() - arrival

    def _on_status(self, sample: Any) -> None:
        arrival = time.monotonic()
        self._statuses.append((arrival, str(sample.key_expr), sample.payload.to_bytes()))
        self.counts["status_in"] += 1
        self.callback_s += time.monotonic() - arrival

    # ------------------------------------------------------------------ view thread
    def _loop(self) -> None:
        while not self._stop.wait(1.0 / VIEW_HZ):
            started = time.thread_time()
            try:
                self._show_newest()
            except Exception:  # a bad message or a bug in a view must not end the view (nor the learner)
                self.counts["errors"] += 1
                log.exception("live view: dropped a batch (%d errors so far)", self.counts["errors"])
            self.thread_cpu_s += time.thread_time() - started

    def _show_newest(self) -> None:
        for arrival, key, data in _newest_per_key(_drain(self._statuses)).values():
            self._show_status(key, data, arrival)
        steps = _drain(self._steps)
        self.counts["steps_taken"] += len(steps)
        for arrival, key, data in _newest_per_key(steps, count=self._count_skipped).values():
            self._show_step(key, data, arrival)

    def _count_skipped(self, key: str) -> None:
        robot = topics.robot_of(key)
        if robot is not None:
            self.tracks[robot].skipped += 1

    def _decode(self, key: str, data: bytes, cls: type) -> Any:
        try:
            msg = decode(data, cls)
            if topics.robot_of(key) != msg.robot:
                raise DecodeError(f"robot: {msg.robot!r} published on {key}")
            return msg
        except DecodeError as exc:
            self.counts["bad"] += 1
            if self.counts["bad"] <= 10 or self.counts["bad"] % 100 == 0:
                log.warning("live view: dropped a malformed %s on %s (%d so far): %s", cls.__name__, key,
                            self.counts["bad"], exc)
            return None

    def _show_status(self, key: str, data: bytes, arrival: float) -> None:
        status = self._decode(key, data, Status)
        if status is not None:
            self.tracks[status.robot].status = status
            self._log(status_views(key, status, time.time_ns()))

    def _show_step(self, key: str, data: bytes, arrival: float) -> None:
        step = self._decode(key, data, Step)
        if step is None:
            return
        track = self.tracks[step.robot]
        stamp = time.time_ns()
        self._log(step_views(key, data, stamp))
        self._log([View(f"{key}/link", "pvp4real.StepLink", LINK_SCHEMA, self._link(track, step, arrival))])
        track.history.append(Shown(step.index, step.episode, step.a_n, step.a_h, step.intervened, step.weights_version))
        track.frame = step.rgb if step.rgb is not None else track.frame
        track.box = step.box if step.box is not None else track.box

    def _link(self, track: Track, step: Step, arrival: float) -> dict[str, float]:
        """Link timing from arrival spacing against the sender's own stamps (never two clocks compared)."""
        out: dict[str, float] = {}
        track.min_delay = min(track.min_delay, arrival - step.t)
        out["delay_above_min_ms"] = (arrival - step.t - track.min_delay) * 1e3
        if track.last is not None and step.seq == track.last[0] + 1:
            out["arrival_gap_ms"] = (arrival - track.last[2]) * 1e3
            out["sender_gap_ms"] = (step.t - track.last[1]) * 1e3
            out["jitter_ms"] = out["arrival_gap_ms"] - out["sender_gap_ms"]
        track.last = (step.seq, step.t, arrival)
        if not step.done:
            track.takeovers.append(bool(step.intervened))
        out["takeover_rate"] = float(np.mean(track.takeovers)) if track.takeovers else 0.0
        if self.weights_version is not None:
            version = int(self.weights_version())
            out["learner_weights_version"] = version
            out["weights_lag"] = version - step.weights_version
        track.shown += 1
        out["shown"], out["skipped"] = track.shown, track.skipped
        return out

    def _log(self, views: Iterable[View]) -> None:
        for view in views:
            channel = self._channels.get(view.topic)
            if channel is None:
                schema = self._foxglove.Schema(name=view.schema, encoding="jsonschema",
                                               data=json.dumps(view.json_schema).encode())
                channel = self._foxglove.Channel(view.topic, schema=schema, message_encoding="json",
                                                 context=self._context)
                self._channels[view.topic] = channel
            data = json.dumps(view.message).encode()
            started = time.perf_counter()
            channel.log(data)
            self.counts["logged"] += 1
            self.log_max_s = max(self.log_max_s, time.perf_counter() - started)

    # ------------------------------------------------------------------ exit
    def close(self) -> None:
        """Stops the subscribers, the thread and the server; writes `view.png` into the run folder if given."""
        for sub in self._subs:
            sub.undeclare()
        self._stop.set()
        self._thread.join(5.0)
        self.server.stop()
        if self.run_dir is not None:
            try:
                self.write_png(self.run_dir / PNG_NAME)
            except Exception:  # the picture is a nicety: never fail the learner's exit for it
                log.exception("live view: could not write %s", PNG_NAME)

    def write_png(self, path: Path) -> bool:
        """The picture of the robot with the most Steps shown; False when no Step was shown."""
        if not self.tracks:
            return False
        robot, track = max(self.tracks.items(), key=lambda item: item[1].shown)
        if not track.history:
            return False
        status = track.status
        last = f", last status {status.mode}{' (' + status.reason + ')' if status.reason else ''}" if status else ""
        render_view(list(track.history), track.frame, track.box, path, robot + last, GAP_LIVE)
        return True


def _drain(inbox: collections.deque) -> list[tuple[float, str, bytes]]:
    items = []
    while True:
        try:
            items.append(inbox.popleft())
        except IndexError:
            return items


def _newest_per_key(items: list[tuple[float, str, bytes]],
                    count: Callable[[str], None] | None = None) -> dict[str, tuple[float, str, bytes]]:
    newest: dict[str, tuple[float, str, bytes]] = {}
    for item in items:
        if item[1] in newest and count is not None:
            count(item[1])
        newest[item[1]] = item
    return newest


# ---------------------------------------------------------------------- the picture
MODE_COLORS = {"agent": "#2b8cbe", "human": "#e6550d", "stopped": "#bdbdbd"}


GAP_RECORD = "stopped (no Step sent)"
GAP_LIVE = "no Step shown (stopped, or skipped by the view)"


def render_view(history: Sequence[Shown], frame: np.ndarray | None, box: np.ndarray | None, path: Path,
                title: str, gap: str = GAP_RECORD) -> None:
    """A screenshot-like PNG: the camera (with the person's box), a_n beside a_h, and the mode strip.

    Steps missing from an episode's index run show grey: in a record, periods the robot was stopped (it sends
    no Step then); live, also Steps the view skipped (more than `VIEW_HZ` a second, e.g. a sped-up fake robot)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(11, 4.2), dpi=110)
    grid = fig.add_gridspec(3, 2, width_ratios=[1, 1.9], height_ratios=[1, 1, 0.35], wspace=0.18, hspace=0.35)
    _camera(fig.add_subplot(grid[:, 0]), frame, box)
    ticks = np.arange(len(history))
    for row, (dim, name) in enumerate(((0, "linear"), (1, "angular"))):
        ax = fig.add_subplot(grid[row, 1])
        ax.plot(ticks, [s.a_n[dim] for s in history], color=MODE_COLORS["agent"], lw=1.3, drawstyle="steps-mid",
                label="a_n (policy)")
        a_h = [s.a_h[dim] if s.a_h is not None else np.nan for s in history]
        ax.plot(ticks, a_h, color=MODE_COLORS["human"], lw=1.3, marker=".", ms=4, drawstyle="steps-mid",
                label="a_h (person)")
        ax.set_ylim(-1.1, 1.1)
        ax.set_xlim(-0.5, max(len(history), 1) - 0.5)
        ax.set_ylabel(name)
        ax.tick_params(labelbottom=False)
        ax.grid(alpha=0.3)
        if row == 0:
            ax.legend(loc="upper left", fontsize=8, ncol=2)
    _mode_strip(fig.add_subplot(grid[2, 1]), history, gap)
    rate = float(np.mean([s.intervened for s in history]))
    weights = weights_label(history[-1].weights_version)
    fig.suptitle(f"pvp4real live view: {title}; weights {weights}, takeover {rate:.0%} "
                 f"of the last {len(history)} Steps shown", fontsize=10)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)


def _camera(ax: Any, frame: np.ndarray | None, box: np.ndarray | None) -> None:
    image = frame.copy() if frame is not None else np.full((CANVAS[1], CANVAS[0], 3), 40, np.uint8)
    if box is not None and box[4] >= 0.5:
        height, width = image.shape[:2]
        x0, y0 = int((box[0] - box[2] / 2) * width), int((box[1] - box[3] / 2) * height)
        x1, y1 = int((box[0] + box[2] / 2) * width), int((box[1] + box[3] / 2) * height)
        cv2.rectangle(image, (x0, y0), (x1, y1), (255, 140, 0), max(1, width // 160))
    ax.imshow(image, interpolation="nearest")
    ax.set_title("camera" if frame is not None else "person's box (camera frame)", fontsize=9)
    ax.axis("off")


def _mode_strip(ax: Any, history: Sequence[Shown], gap: str) -> None:
    modes = []
    for prev, cur in zip([None, *history[:-1]], history, strict=True):
        if prev is not None and prev.episode == cur.episode and cur.index > prev.index + 1:
            modes += ["stopped"] * min(cur.index - prev.index - 1, HISTORY)
        modes.append("human" if cur.intervened else "agent")
    colors = np.array([matplotlib_rgb(MODE_COLORS[m]) for m in modes] or [matplotlib_rgb("#ffffff")])
    ax.imshow(colors[None, :, :], aspect="auto", interpolation="nearest", extent=(0, len(colors), 0, 1))
    ax.set_yticks([])
    ax.set_xlabel(f"Steps, newest right; mode: blue agent, orange human, grey {gap}", fontsize=8)


def matplotlib_rgb(color: str) -> tuple[float, float, float]:
    from matplotlib.colors import to_rgb

    return to_rgb(color)
