"""A real actor process: weights versions only go up, and no hostile Weights payload stops it taking the next.

The learner's real export (SB3 model -> spec + arrays) is published as v5, then v3 (refused: older), hostile
payloads at the key's limit (container bombs, absurd specs and shapes), then v6 (accepted).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from gymnasium import spaces

from pvp4real.common import hostile, policy_net, topics, transport
from pvp4real.common.config import NetConfig
from pvp4real.common.protocol import Weights, encode
from pvp4real.common.transport import open_session
from tests.system_helpers import StatusWatch, interrupt, read_json, start, wait_for

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]


def exported(version: int, seed: int) -> bytes:
    """Weights as the learner publishes them: PVP4Real.export_policy() of a real SB3 model."""
    from pvp4real.learner import PVP4Real

    model = PVP4Real.from_spaces(spaces.Box(0.0, 1.0, (25,), dtype=np.float32),
                                 spaces.Box(-1.0, 1.0, (2,), dtype=np.float32), batch_size=4, seed=seed, device="cpu")
    spec, params = model.export_policy()
    return encode(Weights(robot="learner", t=time.monotonic(), seq=version, policy="default", version=version,
                          spec=spec, spec_hash=policy_net.spec_hash(spec), params=params))


def test_older_weights_are_refused_and_hostile_ones_never_stop_the_next_good_one(hub: str, tmp_path: Path) -> None:
    stats_file, log = tmp_path / "actor.json", tmp_path / "actor.log"
    v5, v3, v6 = exported(5, 1), exported(3, 2), exported(6, 3)
    hostile_payloads = [data for name, (cls, data) in hostile.payloads().items() if cls is Weights]
    with open_session(NetConfig(listen=[hub])) as session:
        status = StatusWatch(session)
        pub = transport.declare_publisher(session, topics.weights("default"), transport.WEIGHTS)
        actor = start(["actor", "--driver", "fake", "--task", "follow", "--connect", hub, "--stats-file",
                       str(stats_file), "--spool-dir", str(tmp_path / "spool")], log)
        try:
            status.wait(lambda s: s.weights_version == -1, 60, "the actor's first Status")
            assert transport.wait_matching(pub, 10)
            pub.put(v5)
            status.wait(lambda s: s.weights_version == 5, 30, "v5 in use")
            pub.put(v3)
            refusal = "v3 e0000 is not newer than v5 e0000 in use"  # versions as a person reads them
            wait_for(lambda: refusal in log.read_text(), 30, "v3 refused in the log")
            for data in hostile_payloads:
                pub.put(data)
            pub.put(v6)
            status.wait(lambda s: s.weights_version == 6, 60, "v6 in use after v3 and the hostile payloads")
            assert all(s.weights_version in (-1, 5, 6) for _, s in status.history)  # v3 never drove
        finally:
            assert interrupt(actor) == 0
            status.close()
    report = read_json(stats_file)
    assert report["weights_versions"] == [5, 6]
    assert report["weights_accepted"] == 2
    assert report["weights_received"] == 3 + len(hostile_payloads)  # all arrived (reliable, blocking publisher)
    # v3, and each hostile payload the weights thread took (the one-slot mailbox keeps only the newest)
    assert 1 <= report["weights_refused"] <= 1 + len(hostile_payloads)
    assert report["bad_messages"].get("weights-thread", 0) == 0  # nothing reached the thread's catch-all
