"""Weights at the robot: verified (hash, architecture, shapes, finiteness), the previous kept on reject."""

from __future__ import annotations

import time

import numpy as np
import pytest

from pvp4real.actor.weights import PolicyHolder, initial_spec
from pvp4real.common import policy_net
from pvp4real.common.protocol import Weights, decode, encode


def weights(version: int, spec: dict | None = None, scale: float = 0.01, seed: int = 0) -> Weights:
    spec = spec or initial_spec("follow")
    rng = np.random.default_rng(seed)
    params = {k: (rng.standard_normal(v.shape) * scale).astype(np.float32)
              for k, v in policy_net.build_policy(spec).state_dict().items()}
    return Weights(t=time.monotonic(), policy="default", version=version, spec=spec,
                   spec_hash=policy_net.spec_hash(spec), params=params)


def test_accepted_weights_change_the_policy_output() -> None:
    holder = PolicyHolder("follow")
    obs = np.full(25, 0.5, np.float32)
    before, _ = holder.act(obs)
    assert holder.offer(decode(encode(weights(3, scale=0.5)), Weights))
    assert holder.act(obs)[1] == 3 and not np.allclose(holder.act(obs)[0], before)
    assert list(holder.stats.versions) == [3] and len(holder.stats.latencies_ms) == 1


def test_wrong_hash_architecture_shape_or_nan_are_rejected_and_the_previous_kept() -> None:
    holder = PolicyHolder("follow")
    assert holder.offer(weights(1, scale=0.5))
    obs = np.full(25, 0.5, np.float32)
    good, _ = holder.act(obs)
    bad_hash = weights(2)
    bad_hash.spec_hash = "0" * 16
    other_arch = weights(3, spec=policy_net.mlp_spec(25, hidden=(64, 64)))
    wrong_task = weights(4, spec=policy_net.mlp_spec(30))
    bad_shape = weights(5)
    bad_shape.params["mu.0.weight"] = bad_shape.params["mu.0.weight"][:, :-1].copy()
    with_nan = weights(6)
    with_nan.params["mu.0.bias"][0] = np.nan
    for msg in (bad_hash, other_arch, wrong_task, bad_shape, with_nan):
        assert not holder.offer(msg)
        assert holder.stats.last_reason
    assert holder.stats.rejected == 5 and holder.version == 1
    np.testing.assert_array_equal(holder.act(obs)[0], good)


def test_a_query_reply_is_not_timed_as_a_publication() -> None:
    holder = PolicyHolder("follow")
    assert holder.offer(weights(1), live=False)
    assert not holder.stats.latencies_ms and holder.version == 1


def test_versions_only_go_up_older_refused_and_counted_same_ignored() -> None:
    holder = PolicyHolder("follow")
    assert holder.offer(weights(5, scale=0.5, seed=1))
    obs = np.full(25, 0.5, np.float32)
    in_use, _ = holder.act(obs)
    assert not holder.offer(weights(3, scale=0.5, seed=2))  # replayed / from a learner that lost its epoch
    assert holder.stats.refused == 1 and holder.weights_refused == 1
    assert holder.warning() == "weights v3 e0000 refused: v3 e0000 is not newer than v5 e0000 in use"
    assert not holder.offer(weights(5, scale=0.5, seed=3))  # the version in use again: never re-installed
    assert holder.stats.duplicates == 1 and holder.weights_refused == 1
    np.testing.assert_array_equal(holder.act(obs)[0], in_use)
    assert holder.act(obs)[1] == 5
    assert holder.offer(weights(6, scale=0.5, seed=4))
    assert holder.act(obs)[1] == 6 and list(holder.stats.versions) == [5, 6]
    assert holder.warning(now=time.monotonic() + 61.0) == ""  # the warning fades once refusals stop


def test_any_exception_while_verifying_is_a_counted_rejection_not_a_crash() -> None:
    holder = PolicyHolder("follow")
    broken = weights(1)
    broken.params = None  # type: ignore[assignment] - what no decoder would pass: load_params raises TypeError
    assert not holder.offer(broken)
    over = weights(2)
    over.spec = policy_net.mlp_spec(25, hidden=(4096, 4096, 4096))  # 33.6 M parameters: refused before building
    over.spec_hash = policy_net.spec_hash(over.spec)
    assert not holder.offer(over)
    assert "parameters exceed" in holder.warning()
    holder.note_bad("payload: not a msgpack message")
    assert holder.stats.rejected == 3 and holder.weights_refused == 3 and holder.version == -1


@pytest.mark.slow
def test_the_weights_thread_survives_an_unexpected_error_logs_counts_and_goes_on(hub, sessions, tmp_path,
                                                                                  caplog) -> None:
    """An error nobody foresaw (here: injected into the holder) is logged with its traceback and counted;
    the thread then installs the next weights, on real Zenoh sessions."""
    import pvp4real.actor.drivers  # noqa: F401 - registers the fake driver
    from pvp4real.actor.config import ActorConfig
    from pvp4real.actor.driver import make_driver
    from pvp4real.actor.loop import Actor
    from pvp4real.common import topics, transport
    from tests.system_helpers import wait_for

    cfg = ActorConfig(task="follow", connect=[hub], spool_dir=str(tmp_path / "spool"))
    learner = sessions(listen=[hub])
    session = sessions(connect=[hub])
    driver = make_driver(cfg, session)
    driver.connect()
    actor = Actor(cfg, session, driver)
    real_offer, calls = actor.policy.offer, []

    def offer_failing_once(msg: Weights, live: bool = True) -> bool:
        calls.append(msg.version)
        if len(calls) == 1:
            raise RuntimeError("injected: a bug in the weights path")
        return real_offer(msg, live)

    actor.policy.offer = offer_failing_once  # type: ignore[method-assign]
    pub = transport.declare_publisher(learner, topics.weights(cfg.policy), transport.WEIGHTS)
    try:
        actor._start_threads()
        assert transport.wait_matching(pub, 10)
        with caplog.at_level("ERROR", logger="pvp4real.actor"):
            pub.put(encode(weights(1)))
            wait_for(lambda: actor.bad.counts["weights-thread"] == 1, 20, "the error to be counted")
            pub.put(encode(weights(2)))
            wait_for(lambda: actor.policy.version == 2, 20, "the next weights in use")
    finally:
        actor.close()
        driver.close()
    assert calls == [1, 2]
    assert any(r.exc_info and "injected" in str(r.exc_info[1]) for r in caplog.records)  # with its traceback
