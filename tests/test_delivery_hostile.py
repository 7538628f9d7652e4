"""Sanity bounds of ingest with a real learner process, real Zenoh and real MCAP: a forged
huge index, a flood of re-sent big Steps, and one robot opening 1,024 episodes beside another's."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pvp4real.common import topics, transport
from pvp4real.common.config import NetConfig
from pvp4real.common.protocol import Message, Step, decode, encode
from pvp4real.common.recording import record_files
from tests.system_helpers import interrupt, read_json, recorded_steps, start, wait_for

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]


def make_step(robot: str, seq: int, episode: str, index: int, big: bool = False) -> Step:
    box = np.array([0.01 * (index % 50), 0.5, 0.1, 0.2, 1.0], np.float32)
    rng = np.random.default_rng(index)  # noise: the frames compress badly, as hostile ones would
    rgb = rng.integers(0, 255, (512, 512, 3), dtype=np.uint8) if big else None
    depth = rng.integers(0, 65535, (512, 512), dtype=np.uint16) if big else None
    return Step(robot=robot, t=time.monotonic(), seq=seq, episode=episode, index=index,
                a_n=np.array([0.1, 0.2], np.float32), box=box, rgb=rgb, depth=depth)


def durable(session: Any, robot: str) -> int | None:
    for reply in session.get(topics.durable("default", robot), timeout=2.0):
        if reply.ok is not None:
            return decode(reply.ok.payload.to_bytes(), Message).seq
    return None


class Robot:
    """Plays one robot's actor: a real Step publisher, resending until the learner's watermark covers it."""

    def __init__(self, session: Any, robot: str) -> None:
        self.session, self.robot = session, robot
        self.pub = transport.declare_publisher(session, topics.step(robot), transport.STEP)

    def put(self, step: Step) -> None:
        self.pub.put(encode(step))

    def deliver(self, steps: list[Step], until: int) -> None:
        """Sends, and sends again what is not covered (as the actor does), until the watermark reaches `until`."""
        for step in steps:
            self.put(step)

        def covered() -> bool:
            mark = durable(self.session, self.robot)
            if mark is not None and mark >= until:
                return True
            for step in steps:
                if mark is None or step.seq > mark:
                    self.put(step)
            return False

        wait_for(covered, 60, f"{self.robot}'s watermark at {until}", poll=0.5)


def test_forged_index_flood_and_per_robot_caps(hub: str, tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    learner = start(["learner", "--task", "follow", "--listen", hub, "--run-dir", str(run_dir), "--batch-size", "16",
                     "--device", "cpu"], tmp_path / "learner.log")
    with transport.open_session(NetConfig(connect=[hub])) as session:
        try:
            r0, r1, r2 = Robot(session, "r0"), Robot(session, "r1"), Robot(session, "r2")
            wait_for(lambda: r0.pub.matching_status.matching, 60, "the learner")
            # forged huge index in a live episode: held, refused when the real next Step comes; nothing lost
            r0.deliver([make_step("r0", i + 1, "e0", i) for i in range(40)], 40)
            r0.deliver([make_step("r0", 41, "e0", 40 + 99_997)], 41)  # takes the next seq, too
            r0.deliver([make_step("r0", 41 + i, "e0", 40 + i) for i in range(40)], 80)
            stats = wait_for(lambda: (s := read_json(run_dir / "stats.json")).get("steps", 0) >= 81 and s, 30, "stats")
            assert stats["refused_jumps"] == 1 and stats["missing_steps"] == 0 and stats["gaps"] == 0
            assert stats["transitions"] == 79  # indices 0..79 of e0, one after the other
            assert stats["seq_resets"] == {"r0": 1}  # the real Step numbered 41 after the forged one

            # a flood: 10 unique big Steps, each sent 45 times; the record grows by the unique ones only, i.e. as
            # much as the same 10 Steps sent once by another robot (each recorded with its Foxglove views)
            def record_bytes() -> int:
                return sum(p.stat().st_size for p in record_files(run_dir))

            r3 = Robot(session, "r3")
            before = record_bytes()
            r3.deliver([make_step("r3", i + 1, "h0", i, big=True) for i in range(10)], 10)
            once = record_bytes() - before
            before = record_bytes()
            big = [make_step("r1", i + 1, "f0", i, big=True) for i in range(10)]
            for step in big:
                for _ in range(45):
                    r1.put(step)
            r1.deliver(big, 10)
            grown = record_bytes() - before
            assert grown < 1.2 * once + (64 << 10), f"record grew {grown} bytes for 10 Steps recorded once in {once}"
            r1_steps = [s for s in recorded_steps(run_dir) if s.robot == "r1"]
            assert sorted(s.index for s in r1_steps) == list(range(10))  # each exactly once

            # r2 opens 1,024 episodes; r0's open episode e1 is not evicted and goes on without a gap
            r0.deliver([make_step("r0", 81 + i, "e1", i) for i in range(10)], 90)
            r2.deliver([make_step("r2", i + 1, f"g{i}", 0) for i in range(1024)], 1024)
            r0.deliver([make_step("r0", 91 + i, "e1", 10 + i) for i in range(10)], 100)
            stats = wait_for(lambda: (s := read_json(run_dir / "stats.json")).get("watermarks", {}).get("r0") == 100
                             and s.get("steps", 0) >= 81 + 10 + 10 + 1024 + 20 and s, 30, "stats")
            assert stats["gaps"] == 0 and stats["evicted_open"] >= 1024 - 64
            assert stats["transitions"] == 79 + 9 + 9 + 19  # e0, f0 (r1), h0 (r3), e1: r2's one-Step episodes make none
        finally:
            assert interrupt(learner, 120) == 0
