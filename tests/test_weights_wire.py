"""The Weights wire forms (float32, q8) and the cadence that keeps one Weights in flight.

The q8 form's tolerance is stated here: the decoded policy's actions differ from the float32 one's by at most
ACTION_TOLERANCE on every one of a few thousand fake-robot observations (nav's RGB-D stacks, follow's boxes),
for random He-normal weights (Gaussian rows, whose largest value sets each row's step: the worst measured,
0.033 on nav); a trained policy's are smaller (TRAINED_TOLERANCE; follow trained for 1,000 steps: 0.0077,
nav for 300: 0.0018, `pvp4real bench codec --nav-weights ... --follow-weights ...`).
"""

from __future__ import annotations

import threading
from pathlib import Path

import msgpack
import numpy as np
import pytest

from pvp4real.bench import weights_wire
from pvp4real.common import protocol as p
from pvp4real.common import topics, transport
from pvp4real.learner.publication import DeliveryGate
from tests.messages import examples
from tests.system_helpers import wait_for

WAIT_S = 10.0

ACTION_TOLERANCE = 0.05  # of an action in [-1, 1]: 2.5 % of its range
TRAINED_TOLERANCE = 0.02
OBSERVATIONS = 2000


def _q8_example() -> p.Weights:
    return weights_wire.spread_policy("follow")


def _raw(msg: p.Weights, form: str = "q8") -> dict:
    return msgpack.unpackb(p.encode(msg, weights_form=form))


def test_q8_values_are_within_half_a_step_and_small_tensors_stay_float32() -> None:
    msg = _q8_example()
    got = p.decode(p.encode(msg, weights_form="q8"), p.Weights)
    for name, a in msg.params.items():
        assert got.params[name].dtype == np.float32 and got.params[name].shape == a.shape
        if p.quantizable(a):
            step = np.abs(a.reshape(a.shape[0], -1)).max(axis=1) / p.Q8_LEVELS
            error = np.abs(got.params[name] - a).reshape(a.shape[0], -1)
            assert (error <= step[:, None] / 2 + 1e-7).all(), name
        else:
            np.testing.assert_array_equal(got.params[name], a)


def test_q8_is_four_times_smaller_and_v2_while_float32_stays_v1_and_unchanged() -> None:
    msg = weights_wire.spread_policy("nav")
    q8, f32 = p.encode(msg, weights_form="q8"), p.encode(msg)
    assert len(q8) < 0.26 * len(f32)
    assert msgpack.unpackb(q8)["v"] == p.Q8_VERSION and msgpack.unpackb(f32)["v"] == p.PROTOCOL_VERSION
    assert all(a["dtype"] == "float32" for a in msgpack.unpackb(f32)["params"].values())  # what files hold
    assert p.decode(f32, p.Weights).params.keys() == msg.params.keys()


def test_an_int8_tensor_in_a_v1_message_is_refused() -> None:
    obj = _raw(_q8_example())
    obj["v"] = 1
    with pytest.raises(p.DecodeError, match="int8 tensors need Weights v2"):
        p.decode(msgpack.packb(obj), p.Weights)


def test_other_types_still_read_only_v1() -> None:
    obj = msgpack.unpackb(p.encode(examples()["Takeover"]))
    obj["v"] = 2
    with pytest.raises(p.DecodeError, match="unknown protocol version 2 of Takeover"):
        p.decode(msgpack.packb(obj), p.Takeover)


NAME = "mu.2.weight"  # 256 x 256: int8 in the q8 form


def _poison(field: str, value: object) -> bytes:
    obj = _raw(_q8_example())
    tensor = obj["params"][NAME]
    if value is KeyError:
        del tensor[field]
    else:
        tensor[field] = value
    return msgpack.packb(obj)


ROWS = 256
BAD_FORMS = [
    ("dtype", "uint8", "a tensor with scales is 'int8'"),
    ("extra", 1, "keys dtype, shape, data, scale"),
    ("data", KeyError, "keys dtype, shape, data, scale"),
    ("shape", [ROWS * ROWS], "2 or more dimensions"),
    ("shape", [ROWS * ROWS, 1], "rows of 2 or more values"),
    ("shape", [2**31, 2**31], "exceeds the limit"),
    ("shape", [ROWS, ROWS + 1], "data must be"),
    ("data", b"\0" * 10, "data must be"),
    ("scale", b"\0" * 12, "scale must be"),
    ("scale", "x", "scale must be"),
    ("scale", np.full(ROWS, np.nan, np.float32).tobytes(), "scale holds NaN"),
    ("scale", np.full(ROWS, -1.0, np.float32).tobytes(), "negative"),
    ("scale", np.full(ROWS, np.finfo(np.float32).max, np.float32).tobytes(), "overflows float32"),
]


@pytest.mark.parametrize(("field", "value", "reason"), BAD_FORMS)
def test_a_malformed_int8_tensor_is_refused_with_its_reason(field: str, value: object, reason: str) -> None:
    with pytest.raises(p.DecodeError, match=reason):
        p.decode(_poison(field, value), p.Weights)


def test_an_unknown_form_is_an_encoder_error() -> None:
    with pytest.raises(ValueError, match="weights form 'q4'"):
        p.encode(_q8_example(), weights_form="q4")


@pytest.mark.parametrize("task", ["follow", "nav"])
def test_the_decoded_q8_policy_acts_within_the_tolerance_on_fake_robot_observations(task: str) -> None:
    msg = weights_wire.spread_policy(task)
    obs = weights_wire.fake_observations(task, OBSERVATIONS)
    reference = weights_wire.actions(msg, obs)
    assert reference.std(axis=0).max() > 0.05  # the actions vary: the error is measured where it shows
    _, error = weights_wire.action_error(msg, obs, "q8")
    assert 0 < error <= ACTION_TOLERANCE


@pytest.mark.slow
def test_a_trained_follow_policy_acts_within_the_trained_tolerance(trained_run: Path) -> None:
    msg = weights_wire.read_policy(trained_run / "policy.weights")
    _, error = weights_wire.action_error(msg, weights_wire.fake_observations("follow", OBSERVATIONS), "q8")
    assert 0 < error <= TRAINED_TOLERANCE


# ---------------------------------------------------------------------------------------------------------
# One Weights in flight

def _status(robot: str, version: int, refused: int = 0, frozen: bool = False) -> p.Status:
    return p.Status(robot=robot, weights_version=version, weights_refused=refused, frozen=frozen)


def _gate(robots: set[str], max_mbit: float = 0.0) -> DeliveryGate:
    return DeliveryGate(3.0, max_mbit, alive=lambda: set(robots))


def test_the_gate_waits_for_each_robot_using_these_weights_to_report_the_last_in_use() -> None:
    robots = {"r0", "r1"}
    gate = _gate(robots)
    gate.published(10, now=0.0)  # the first: nobody had these weights yet
    assert gate.clear(0.0)
    gate.on_status(_status("r0", 10))
    gate.on_status(_status("r1", 10))
    gate.published(11, now=1.0)
    assert not gate.clear(1.1)
    assert gate.on_status(_status("r0", 11), now=1.1)
    assert not gate.clear(1.2)  # r1 still has 10
    assert not gate.on_status(_status("r1", 10), now=1.2)  # a Status sent before the weights came
    assert gate.on_status(_status("r1", 11, refused=0), now=1.3)
    assert gate.clear(1.3)


def test_a_refusal_a_vanished_robot_and_the_timeout_each_end_the_wait() -> None:
    robots = {"r0", "r1"}
    gate = _gate(robots)
    gate.published(10, now=0.0)
    gate.on_status(_status("r0", 10))
    gate.on_status(_status("r1", 10, refused=2))
    gate.published(11, now=1.0)
    assert gate.on_status(_status("r1", 10, refused=3), now=1.1)  # it got 11 and said no
    robots.discard("r0")
    assert gate.clear(1.1)  # r0's actor is gone
    robots.add("r0")
    gate.on_status(_status("r0", 10))
    gate.published(12, now=2.0)
    assert not gate.clear(4.9)
    assert gate.clear(5.0) and gate.timeouts == 1


def test_frozen_robots_others_weights_and_silent_robots_are_not_waited_on() -> None:
    gate = _gate({"frozen", "other", "new"})
    gate.published(10, now=0.0)
    gate.on_status(_status("frozen", 10, frozen=True))
    gate.on_status(_status("other", 3))  # another learner's (or a saved policy's) version
    gate.published(11, now=1.0)
    assert gate.clear(1.0)


def test_the_bitrate_bound_spaces_publications_by_their_bytes_and_copies() -> None:
    gate = _gate({"r0", "r1"}, max_mbit=5.0)
    gate.published(10, now=0.0, nbytes=1_000_000)  # 2 copies of 8 Mbit at 5 Mbit/s: 3.2 s
    assert not gate.clear(3.19)
    assert gate.clear(3.2)


def test_over_zenoh_the_robot_gets_the_newest_weights_never_a_backlog(sessions, hub, tmp_path: Path) -> None:
    from pvp4real.learner import PVP4Real
    from pvp4real.learner.baselines import make_env
    from pvp4real.learner.config import LearnerConfig
    from pvp4real.learner.publication import QueryDesk, WeightsPublisher, WeightsVersions
    from pvp4real.learner.training import Training

    learner, robot = sessions(listen=[hub]), sessions(connect=[hub])
    cfg = LearnerConfig()
    model = PVP4Real("MlpPolicy", make_env("follow"), batch_size=8, seed=0, device="cpu")
    publisher = WeightsPublisher(cfg, learner, Training(model, cfg.utd_max), WeightsVersions(tmp_path, -1),
                                 lambda version: None)
    publisher.pub = transport.declare_publisher(learner, topics.weights(cfg.policy), transport.WEIGHTS)
    watch = publisher.watch(learner)
    got: list[int] = []
    def on_weights(sample: object) -> None:  # a keyframe (Weights) or a delta (WeightsDelta): both name a version
        data = sample.payload.to_bytes()
        got.append(p.decode(data, p.MESSAGE_TYPES[p.message_kind(data)]).version)

    sub = robot.declare_subscriber(topics.weights(cfg.policy), on_weights)
    token = transport.declare_token(robot, topics.robot_alive("r0", "actor"))
    status = transport.declare_publisher(robot, topics.status("r0"), transport.STATUS)
    stop = threading.Event()
    thread = threading.Thread(target=publisher.loop, args=(stop, QueryDesk({}), lambda what, fn, *a: fn(*a)))
    thread.start()
    try:
        assert transport.wait_matching(publisher.pub, WAIT_S) and transport.wait_matching(status, WAIT_S)
        wait_for(lambda: watch.alive() == {"r0"}, WAIT_S, "the robot's actor alive")

        def in_use(version: int) -> None:  # the robot's Status, as its actor sends it once the weights are in use
            status.put(p.encode(p.Status(robot="r0", weights_version=version)))
            wait_for(lambda: getattr(publisher.gate.status.get("r0"), "weights_version", -1) == version, WAIT_S,
                     "the robot's Status naming the version")

        publisher.queue()
        wait_for(lambda: len(got) == 1, WAIT_S, "the first weights")
        in_use(got[0])
        publisher.queue()
        wait_for(lambda: len(got) == 2, WAIT_S, "the second weights")  # the robot had the last: this one goes at once
        for _ in range(2):  # two more while the robot has not said it uses got[1]: held, the newer replacing
            held = publisher.held
            publisher.queue()
            wait_for(lambda: publisher.held > held, WAIT_S, "the newest held back")  # noqa: B023
        assert got == [got[0], got[1]] and publisher.published_version == got[1]
        newest = publisher.queued_version
        in_use(got[1])
        wait_for(lambda: len(got) == 3, WAIT_S, "the third weights")
        assert got[2] == newest  # the newest, not the one queued in between
    finally:
        stop.set()
        thread.join(WAIT_S)
        for entity in (sub, token, status, publisher.pub):
            entity.undeclare()
        watch.close()
