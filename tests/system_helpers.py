"""Helpers for system tests: the three parts on real Zenoh sessions, in one process or as subprocesses."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pvp4real.common.protocol import Step, decode
from pvp4real.common.recording import read_records

CLI = [sys.executable, "-m", "pvp4real.common.cli"]


def start(argv: list[str], log: Path) -> subprocess.Popen:
    """A real entry point as a child process, its output in `log`."""
    with open(log, "wb") as out:
        return subprocess.Popen(CLI + argv, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"})


def interrupt(proc: subprocess.Popen, timeout: float = 60.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise


def wait_for(predicate: Callable[[], Any], timeout: float, what: str, poll: float = 0.05) -> Any:
    """Polls `predicate` until it returns something truthy; fails the test with `what` after `timeout`."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(poll)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def recorded_steps(run_dir: Path) -> list[Step]:
    from pvp4real.common.recording import record_files

    return [decode(r.data, Step) for r in read_records(record_files(run_dir), schema="Step")]


@contextlib.contextmanager
def simulated_teleop(sessions: Any, hub: str, robot: str = "robot0") -> Any:
    """The simulated human's teleop client, on its own session at `hub`, in a thread for the `with` block."""
    from pvp4real.teleop.client import load_devices, run_client
    from pvp4real.teleop.config import TeleopConfig
    from pvp4real.teleop.device import make_device

    load_devices()
    cfg = TeleopConfig(device="simulated", robot=robot)
    session = sessions(connect=[hub])
    stop = threading.Event()
    thread = in_thread(run_client, cfg, session, make_device(cfg, session), stop)
    try:
        yield thread
    finally:
        stop.set()
        thread.join(10)


def drive(cfg: Any, session: Any) -> tuple[Any, dict[str, Any]]:
    """An actor on the fake driver in this process, until its `max_steps`; (actor, its report taken before it
    closed)."""
    import pvp4real.actor.drivers  # noqa: F401 - registers the fake driver
    from pvp4real.actor.driver import make_driver
    from pvp4real.actor.loop import Actor

    driver = make_driver(cfg, session)
    driver.connect()
    actor = Actor(cfg, session, driver)
    try:
        actor.run(threading.Event())
        report = actor.report()
    finally:
        actor.close()
        driver.close()
    return actor, report


def in_thread(target: Callable[..., Any], *args: Any) -> threading.Thread:
    thread = threading.Thread(target=target, args=args, daemon=True)
    thread.start()
    return thread


class StatusWatch:
    """Every Status of one robot that a real session receives (newest in `latest`)."""

    def __init__(self, session: Any, robot: str = "robot0") -> None:
        from pvp4real.common import topics

        self.history: list[tuple[float, Any]] = []
        self._sub = session.declare_subscriber(topics.status(robot), self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        from pvp4real.common.protocol import DecodeError, Status

        with contextlib.suppress(DecodeError):
            self.history.append((time.monotonic(), decode(sample.payload.to_bytes(), Status)))

    @property
    def latest(self) -> Any:
        return self.history[-1][1] if self.history else None

    def wait(self, predicate: Callable[[Any], bool], timeout: float, what: str) -> Any:
        return wait_for(lambda: self.latest is not None and predicate(self.latest) and self.latest, timeout, what)

    def close(self) -> None:
        self._sub.undeclare()


def expected_transitions(actor_record: Path, task: str) -> tuple[int, list[tuple[str, int]]]:
    """What the actor sent, as the learner should see it: the transition count and every (episode, index)."""
    from pvp4real.learner.ingest import Ingest

    ingest = Ingest(task)
    keys = []
    for r in read_records([actor_record], schema="Step"):
        step = decode(r.data, Step)
        keys.append((step.episode, step.index))
        ingest.add(step)
    return ingest.stats.transitions, keys
