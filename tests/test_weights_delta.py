"""Delta Weights: the learner's keyframes and deltas, the robot that applies them only to their base.

Unit tests of `common.weights_delta` and of `PolicyHolder.offer_delta`, then one run over real Zenoh sessions with
the learner's real publisher and queryable and the actor's real weights feed.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Callable
from pathlib import Path

import msgpack
import numpy as np
import pytest

from pvp4real.actor.weights import PolicyHolder
from pvp4real.bench import weights_wire
from pvp4real.common import protocol as p
from pvp4real.common import topics, transport
from pvp4real.common.weights_delta import KEYFRAME_LEVELS, DeltaEncoder, NoBase, apply_delta
from tests.system_helpers import wait_for

WAIT_S = 20.0
# the q8 form's 0.05 (tests/test_weights_wire.py) on a random policy, scaled by the keyframe grid's coarser step
# (127 / KEYFRAME_LEVELS): deltas keep it, however many
ACTION_TOLERANCE = 0.05 * 127 / KEYFRAME_LEVELS


def _chain(task: str, versions: int, seed: int = 0) -> tuple[DeltaEncoder, list[p.Weights], list[tuple[bytes, bytes]]]:
    """A learner's encoder over `versions` drifting versions: (encoder, float32 messages, (wire, full) each)."""
    rng = np.random.default_rng(seed)
    encoder, msgs, wires = DeltaEncoder(), [weights_wire.spread_policy(task, seed)], []
    for version in range(2, versions + 2):
        wires.append(encoder.encode(msgs[-1]))
        msgs.append(weights_wire.drifted(msgs[-1], rng, version))
    return encoder, msgs[:-1], wires


def _kind(data: bytes) -> str:
    return p.message_kind(data)


def test_deltas_rebuild_exactly_the_codes_the_learner_tracks_and_its_full_form() -> None:
    encoder, _, wires = _chain("follow", 12)
    assert [_kind(w) for w, _ in wires] == ["Weights"] + ["WeightsDelta"] * 11
    held = p.decode(wires[0][1], p.Weights)
    assert held.keyframe == held.version and held.codes
    for wire, full in wires[1:]:
        delta = p.decode(wire, p.WeightsDelta)
        assert delta.base == held.version and delta.keyframe == held.keyframe
        held = apply_delta(held, delta)
        learner = p.decode(full, p.Weights)
        for name, (q, scale) in learner.codes.items():
            np.testing.assert_array_equal(held.codes[name][0], q)
            np.testing.assert_array_equal(held.codes[name][1], scale)
        assert p.encode(held, weights_form="q8") == full  # the queryable's bytes, rebuilt on the robot
        assert len(wire) < 0.2 * len(full)
    for name, (q, _) in encoder.last.codes.items():
        np.testing.assert_array_equal(held.codes[name][0], q)
    assert encoder.report()["weights_keyframes"] == 1 and encoder.report()["weights_deltas"] == 11


def test_a_robot_without_the_base_ignores_the_delta_and_recovers_through_the_full_form() -> None:
    _, msgs, wires = _chain("follow", 4)
    robot = PolicyHolder("follow")
    assert robot.offer(p.decode(wires[0][1], p.Weights))
    skipped = p.decode(wires[2][0], p.WeightsDelta)  # v3's delta, against v2 this robot never got
    assert robot.offer_delta(skipped) is None
    assert robot.version == msgs[0].version and robot.stats.without_base == 1 and robot.weights_refused == 0
    assert "fetching the full weights" in robot.stats.last_reason
    robot.stats.last_reason = ""
    assert robot.offer_delta(skipped) is None and robot.stats.last_reason == ""  # counted, logged once a while
    assert robot.offer(p.decode(wires[2][1], p.Weights))  # the queryable's full form of v3
    installed = robot.offer_delta(p.decode(wires[3][0], p.WeightsDelta))
    assert installed is not None and robot.version == msgs[3].version and robot.stats.deltas == 1


def test_a_saved_float32_policy_is_no_base_for_a_delta() -> None:
    _, _, wires = _chain("follow", 2)
    full = p.decode(wires[0][1], p.Weights)
    as_float32 = p.decode(p.encode(full), p.Weights)  # what a policy.weights file holds: no codes
    with pytest.raises(NoBase, match="not as q8 codes"):
        apply_delta(as_float32, p.decode(wires[1][0], p.WeightsDelta))


def test_a_value_off_the_keyframes_grid_makes_a_keyframe() -> None:
    encoder, msgs, _ = _chain("follow", 3)
    name = next(k for k, v in msgs[-1].params.items() if p.quantizable(v))
    grown = {k: v.copy() for k, v in msgs[-1].params.items()}
    grown[name][0, 0] = 2 * np.abs(grown[name][0]).max()  # a row's largest value doubles: past the headroom
    wire, full = encoder.encode(dataclasses.replace(msgs[-1], version=10, params=grown))
    assert wire == full and _kind(wire) == "Weights"
    assert p.decode(full, p.Weights).keyframe == 10 and encoder.reasons == {"first": 1, "off the grid": 1}


def test_a_difference_past_int8_makes_a_keyframe() -> None:
    encoder, msgs, _ = _chain("follow", 2)
    name = next(k for k, v in msgs[-1].params.items() if p.quantizable(v))
    flipped = {k: v.copy() for k, v in msgs[-1].params.items()}
    row = flipped[name][0]
    big = int(np.argmax(np.abs(row)))
    row[big] = -row[big]  # from about +120 codes to about -120: a difference of 240
    encoder.encode(dataclasses.replace(msgs[-1], version=10, params=flipped))
    assert encoder.reasons.get("difference past int8") == 1


def test_a_keyframe_goes_every_keyframe_every_versions() -> None:
    encoder = DeltaEncoder(keyframe_every=3)
    msg, rng = weights_wire.spread_policy("follow"), np.random.default_rng(1)
    kinds = []
    for version in range(1, 8):
        msg = weights_wire.drifted(msg, rng, version)
        kinds.append(_kind(encoder.encode(msg)[0]))
    assert kinds == ["Weights", "WeightsDelta", "WeightsDelta"] * 2 + ["Weights"]


def _delta_obj(wires: list[tuple[bytes, bytes]], index: int = 1) -> dict:
    return msgpack.unpackb(wires[index][0])


def _one_int8_name(obj: dict) -> str:
    return next(k for k, v in obj["params"].items() if "zdata" in v)


BAD_DELTAS = [
    (lambda o, n: o.update(base=o["version"]), "keyframe <= base < version"),
    (lambda o, n: o.update(keyframe=o["base"] + 1), "keyframe <= base < version"),
    (lambda o, n: o["params"][n].update(zdata=b"not zlib"), "not a zlib stream"),
    (lambda o, n: o["params"][n].update(zdata=__import__("zlib").compress(b"\0" * 10)), "inflates to 10 bytes"),
    (lambda o, n: o["params"][n].update(dtype="uint8"), "is 'int8'"),
    (lambda o, n: o["params"][n].pop("zdata"), "keys dtype, shape, data"),
    (lambda o, n: o["params"][n].update(scale=b""), "keys dtype, shape, zdata"),
    (lambda o, n: o.pop("base"), "base: missing field"),
]


@pytest.mark.parametrize(("poison", "reason"), BAD_DELTAS)
def test_a_malformed_delta_is_refused_with_its_reason(poison: Callable[[dict, str], None], reason: str) -> None:
    _, _, wires = _chain("follow", 2)
    obj = _delta_obj(wires)
    poison(obj, _one_int8_name(obj))
    with pytest.raises(p.DecodeError, match=reason):
        p.decode(msgpack.packb(obj), p.WeightsDelta)


def test_a_delta_that_does_not_fit_its_base_is_rejected_and_counted() -> None:
    _, _, wires = _chain("follow", 2)
    robot = PolicyHolder("follow")
    assert robot.offer(p.decode(wires[0][1], p.Weights))
    delta = p.decode(wires[1][0], p.WeightsDelta)
    name = next(k for k, v in delta.params.items() if v.dtype == np.int8)
    wrong = dataclasses.replace(delta, params={**delta.params, name: delta.params[name][:, :-1].copy()})
    assert robot.offer_delta(wrong) is None
    assert robot.weights_refused == 1 and "shape" in robot.stats.last_refusal
    past = np.full_like(delta.params[name], 127)  # base codes + 127 leave [-127, 127]
    assert robot.offer_delta(dataclasses.replace(delta, params={**delta.params, name: past})) is None
    assert "leaves [-127, 127]" in robot.stats.last_refusal
    assert robot.offer_delta(delta) is not None  # the real one still applies


@pytest.mark.parametrize("task", ["follow", "nav"])
def test_actions_after_many_deltas_stay_within_the_q8_tolerance(task: str) -> None:
    versions = 40 if task == "follow" else 12
    _, msgs, wires = _chain(task, versions, seed=2)
    held = p.decode(wires[0][1], p.Weights)
    for wire, _ in wires[1:]:
        held = apply_delta(held, p.decode(wire, p.WeightsDelta))
    obs = weights_wire.fake_observations(task, 1000 if task == "follow" else 300)
    error = np.abs(weights_wire.actions(held, obs) - weights_wire.actions(msgs[-1], obs)).max()
    assert 0 < error <= ACTION_TOLERANCE


# ---------------------------------------------------------------------------------------------------------
# Over Zenoh: the learner's publisher and queryable, the actor's weights feed


@dataclasses.dataclass
class _Robot:
    policy: PolicyHolder
    feed: object
    thread: threading.Thread
    entities: list


def _robot(session: object, policy_name: str, stop: threading.Event) -> _Robot:
    from pvp4real.actor.inbox import BadMessages, Latest
    from pvp4real.actor.weights_feed import WeightsFeed

    policy, box = PolicyHolder("follow"), Latest()
    sub = session.declare_subscriber(topics.weights(policy_name), box)
    learner = transport.LivelinessWatch(session, topics.learner_alive(policy_name))
    feed = WeightsFeed(session, policy_name, policy, box, learner, BadMessages())
    thread = threading.Thread(target=feed.loop, args=(stop,), daemon=True)
    thread.start()
    return _Robot(policy, feed, thread, [sub, learner])


def _assert_holds(codes: dict, held: list[p.Weights]) -> None:
    """Each robot's weights in use have exactly the codes and scales the learner tracks."""
    for name, (q, scale) in codes.items():
        for weights in held:
            np.testing.assert_array_equal(weights.codes[name][0], q)
            np.testing.assert_array_equal(weights.codes[name][1], scale)


def test_over_zenoh_a_robot_gets_a_keyframe_then_deltas_and_a_late_one_joins_through_the_full_form(
        sessions, hub, tmp_path: Path) -> None:
    import torch

    from pvp4real.learner import PVP4Real
    from pvp4real.learner.baselines import make_env
    from pvp4real.learner.config import LearnerConfig
    from pvp4real.learner.publication import QueryDesk, WeightsPublisher, WeightsVersions
    from pvp4real.learner.training import Training

    learner = sessions(listen=[hub])
    cfg = LearnerConfig()
    model = PVP4Real("MlpPolicy", make_env("follow"), batch_size=8, seed=0, device="cpu")
    publisher = WeightsPublisher(cfg, learner, Training(model, cfg.utd_max), WeightsVersions(tmp_path, -1),
                                 lambda version: None)
    publisher.pub = transport.declare_publisher(learner, topics.weights(cfg.policy), transport.WEIGHTS)
    answered: list[int] = []  # weights queries answered (a robot's first comes once it sees the learner)

    def answer(query: object) -> None:
        publisher.answer(query)
        answered.append(publisher.published_version)

    desk = QueryDesk({"weights": answer})
    queryable = learner.declare_queryable(topics.weights(cfg.policy), desk.callback("weights"))
    token = transport.declare_token(learner, topics.learner_alive(cfg.policy))
    stop = threading.Event()
    thread = threading.Thread(target=publisher.loop, args=(stop, desk, lambda what, fn, *a: fn(*a)))
    thread.start()
    robots: list[_Robot] = []
    generator = torch.Generator().manual_seed(0)

    def train_and_publish() -> int:  # the policy moves as a few updates move it, then the learner publishes
        with torch.no_grad():
            for param in model.policy.actor.parameters():
                param.add_(torch.randn(param.shape, generator=generator) * 5e-5)
        publisher.queue()
        return publisher.queued_version

    try:
        robots.append(_robot(sessions(connect=[hub]), cfg.policy, stop))
        assert transport.wait_matching(publisher.pub, WAIT_S)
        # its query, before any weights: from now on, the stream
        wait_for(lambda: len(answered) == 1, WAIT_S, "robot 0's query")
        first = train_and_publish()
        wait_for(lambda: robots[0].policy.version == first, WAIT_S, "robot 0 on the first version")
        for _ in range(3):
            version = train_and_publish()
            wait_for(lambda: robots[0].policy.version == version, WAIT_S, "robot 0 on the delta")  # noqa: B023
        assert robots[0].policy.stats.deltas == 3 and robots[0].policy.stats.without_base == 0
        robots.append(_robot(sessions(connect=[hub]), cfg.policy, stop))  # joins late: queries the full form
        wait_for(lambda: robots[1].policy.version == version, WAIT_S, "the late robot on the full form")
        assert answered[-1] == version
        assert robots[1].policy.stats.deltas == 0 and robots[1].policy.held.keyframe == first
        newest = train_and_publish()
        for robot in robots:
            wait_for(lambda: robot.policy.version == newest, WAIT_S, "each robot on the newest delta")  # noqa: B023
        assert robots[1].policy.stats.deltas == 1 and robots[0].policy.stats.deltas == 4
        _assert_holds(publisher.deltas.last.codes, [r.policy.held for r in robots])
        assert robots[0].policy.policy_hash == robots[1].policy.policy_hash != ""
        report = publisher.report()
        assert report["weights_keyframes"] == 1 and report["weights_deltas"] == 4
        assert report["weights_delta_bytes_mean"] < report["weights_full_bytes"] / 4
    finally:
        stop.set()
        thread.join(WAIT_S)
        for robot in robots:
            robot.thread.join(WAIT_S)
            for entity in robot.entities:
                getattr(entity, "undeclare", getattr(entity, "close", lambda: None))()
        for entity in (queryable, token, publisher.pub):
            entity.undeclare()
