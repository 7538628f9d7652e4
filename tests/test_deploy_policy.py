"""A saved policy on a fresh actor: `pvp4real actor --weights RUN --frozen`, no learner anywhere.

A policy trained briefly on the fake robot is put on a real actor process; its Status names the file and its
hash, weights a learner would publish are received and not taken, the safety rule holds (no motion while no
teleop is alive) and the Steps it drives wait in the spool for a later learner.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from pvp4real.common import topics, transport
from pvp4real.common.protocol import Weights, decode, encode
from tests.policy_helpers import VERSION, file_hash
from tests.system_helpers import StatusWatch, interrupt, read_json, simulated_teleop, start

pytestmark = pytest.mark.slow
WAIT_S = 120.0


def _newer(run: Path) -> Weights:
    """The saved policy's arrays under a much higher version: what a learner would publish next."""
    msg = decode((run / "policy.weights").read_bytes(), Weights)
    msg.version, msg.t = VERSION + 1000, time.monotonic()
    msg.params = {k: v * 0.5 for k, v in msg.params.items()}
    return msg


def test_a_frozen_saved_policy_drives_a_fresh_actor_and_network_weights_do_not_replace_it(
        trained_run: Path, hub: str, sessions, tmp_path: Path) -> None:
    net = sessions(listen=[hub])
    watch = StatusWatch(net, "r0")
    stats, log = tmp_path / "actor.json", tmp_path / "actor.log"
    proc = start(["actor", "--task", "follow", "--robot", "r0", "--weights", str(trained_run), "--frozen",
                  "--connect", hub, "--speedup", "4", "--stats-file", str(stats),
                  "--spool-dir", str(tmp_path / "spool")], log)
    try:
        first = watch.wait(lambda s: s.frozen, WAIT_S, "a Status of the frozen policy")
        assert first.policy_hash == file_hash(trained_run / "policy.weights")
        assert first.policy_source.endswith("policy.weights") and first.weights_version == VERSION
        watch.wait(lambda s: s.mode == "stopped" and "no teleop alive" in s.reason, WAIT_S, "no motion unwatched")
        pub = transport.declare_publisher(net, topics.weights("default"), transport.WEIGHTS)
        assert transport.wait_matching(pub, WAIT_S)
        with simulated_teleop(sessions, hub, "r0"):
            watch.wait(lambda s: s.mode != "stopped" and s.steps >= 5, WAIT_S, "the robot to drive")
            for _ in range(3):
                pub.put(encode(_newer(trained_run)))
            watch.wait(lambda s: s.steps >= 20, WAIT_S, "more ticks after the weights went out")
        last = watch.latest
    finally:
        code = interrupt(proc)
        watch.close()
    assert code == 0, log.read_text()[-3000:]
    assert last.policy_hash == first.policy_hash and last.weights_version == VERSION and last.frozen
    report = read_json(stats)
    assert report["weights_frozen_out"] >= 1 and report["weights_accepted"] == 0
    assert report["weights_version"] == VERSION and report["weights_versions"] == [VERSION]
    assert report["spooled"] >= 5 and report["spool_pending"] >= 5  # kept for a learner that comes later
    assert "frozen" in log.read_text()
