"""learner/labels.py: a Step's human label counts only when a Takeover the learner received itself backs it."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from pvp4real.common import topics
from pvp4real.common.protocol import Step, Takeover, encode
from pvp4real.learner import labels
from pvp4real.learner.labels import TakeoverLedger, as_novice
from tests.system_helpers import wait_for

A_H = np.array([0.3, -0.7], np.float32)
BOX = np.array([0.5, 0.4, 0.1, 0.3, 1.0], np.float32)


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def takeover(robot: str = "r1", seq: int = 5, teleop: str = "pad-a", engaged: bool = True, estop: bool = False,
             a_h: np.ndarray = A_H) -> bytes:
    return encode(Takeover(robot=robot, t=1.0, seq=seq, engaged=engaged, a_h=a_h, teleop=teleop, estop=estop))


def step(robot: str = "r1", seq: int = 5, teleop: str = "pad-a", a_h: np.ndarray | None = A_H,
         intervened: bool = True, index: int = 0) -> Step:
    return Step(robot=robot, t=1.0, seq=index + 1, episode="e", index=index, a_n=np.zeros(2, np.float32),
                a_h=a_h, intervened=intervened, teleop=teleop, takeover_seq=seq, box=BOX)


@pytest.fixture
def clock() -> Clock:
    return Clock()


@pytest.fixture
def ledger(clock: Clock) -> TakeoverLedger:
    led = TakeoverLedger(clock=clock)
    led.add(topics.takeover("r1"), takeover())
    return led


def test_a_step_naming_a_received_engaged_takeover_with_its_a_h_is_verified(ledger: TakeoverLedger) -> None:
    assert ledger.verify(step())
    assert ledger.report()["verified"] == {"r1": 1} and ledger.report()["forged"] == {}


def test_a_step_without_a_claim_needs_no_takeover(ledger: TakeoverLedger) -> None:
    assert ledger.verify(step(a_h=None, intervened=False, teleop="", seq=-1))
    assert ledger.report()["verified"] == {} and ledger.report()["forged"] == {}


@pytest.mark.parametrize("claim", [
    {"seq": 6}, {"teleop": "pad-b"}, {"robot": "r2"}, {"a_h": A_H + np.float32(1e-3)}, {"a_h": -A_H},
    {"a_h": np.array([np.nan, 0.0], np.float32)}, {"intervened": False}, {"a_h": None},
], ids=str)
def test_claims_no_received_takeover_backs_are_refused_and_counted(ledger: TakeoverLedger, claim: dict) -> None:
    s = step(**claim)
    assert not ledger.verify(s)
    assert ledger.report()["forged"] == {s.robot: 1}


def test_a_h_is_compared_within_float32_quantisation(ledger: TakeoverLedger) -> None:
    one_ulp = np.nextafter(A_H, np.float32(2.0)).astype(np.float32)
    assert ledger.verify(step(a_h=one_ulp))
    assert not ledger.verify(step(a_h=A_H + np.float32(1e-5), index=1))


def test_a_takeover_received_on_another_robots_key_backs_nothing_here(clock: Clock) -> None:
    led = TakeoverLedger(clock=clock)
    led.add(topics.takeover("r2"), takeover(robot="r2"))
    assert not led.verify(step(robot="r1"))
    led.add(topics.takeover("r1"), takeover(robot="r2"))  # a Takeover naming another robot than its key
    assert led.report()["malformed_takeovers"] == 1 and not led.verify(step(robot="r1", index=1))


@pytest.mark.parametrize("kind", ["released", "estop"])
def test_only_engaged_takeovers_back_labels(clock: Clock, kind: str) -> None:
    led = TakeoverLedger(clock=clock)
    led.add(topics.takeover("r1"), takeover(engaged=kind != "released", estop=kind == "estop"))
    assert not led.verify(step())


def test_each_takeover_backs_a_bounded_number_of_steps(ledger: TakeoverLedger) -> None:
    results = [ledger.verify(step(index=i)) for i in range(labels.MAX_STEPS_PER_TAKEOVER + 3)]
    assert results == [True] * labels.MAX_STEPS_PER_TAKEOVER + [False] * 3


def test_a_takeover_older_than_the_horizon_backs_nothing(ledger: TakeoverLedger, clock: Clock) -> None:
    clock.now += labels.HORIZON_S + 0.01
    assert not ledger.verify(step())


def test_a_step_that_came_before_its_takeover_waits_for_it_and_is_verified(clock: Clock) -> None:
    led = TakeoverLedger(clock=clock)
    late = threading.Timer(0.2, led.add, (topics.takeover("r1"), takeover(seq=7)))  # the teleop's copy, later
    late.start()
    assert led.wait_for(step(seq=7, index=1), timeout=30)
    late.join()
    assert led.verify(step(seq=7, index=1))


def test_waiting_accepts_nothing_verify_would_refuse(ledger: TakeoverLedger) -> None:
    assert ledger.wait_for(step(a_h=None, intervened=False, seq=-1), timeout=0)  # no claim: nothing to wait for
    assert not ledger.wait_for(step(seq=6), timeout=0.05)  # never comes: the wait ends, the claim is refused
    assert not ledger.verify(step(seq=6))
    assert ledger.wait_for(step(a_h=-A_H), timeout=0) and not ledger.verify(step(a_h=-A_H))  # arrived, wrong a_h


def test_the_ledger_is_bounded_per_robot(clock: Clock) -> None:
    led = TakeoverLedger(clock=clock)
    for seq in range(labels.MAX_PER_ROBOT + 500):
        led.add(topics.takeover("r1"), takeover(seq=seq))
    assert len(led._robots["r1"]) == labels.MAX_PER_ROBOT
    assert not led.verify(step(seq=0)) and led.verify(step(seq=labels.MAX_PER_ROBOT + 499))
    clock.now += labels.HORIZON_S + 1
    led.add(topics.takeover("r1"), takeover(seq=10_000))  # every older entry is past the horizon: pruned
    assert len(led._robots["r1"]) == 1


@pytest.mark.parametrize("data", [b"", b"\x00" * 50, b"\xff" * 2048, encode(Step(robot="r1", box=BOX))], ids=len)
def test_malformed_takeovers_are_dropped_and_counted(clock: Clock, data: bytes) -> None:
    led = TakeoverLedger(clock=clock)
    led.add(topics.takeover("r1"), data)
    assert led.report()["malformed_takeovers"] == 1 and led.report()["takeovers"] == 0


def test_as_novice_drops_the_claim_and_keeps_the_rest() -> None:
    s = as_novice(step())
    assert (s.intervened, s.takeover_start, s.a_h, s.teleop, s.takeover_seq) == (False, False, None, "", -1)
    assert s.robot == "r1" and np.array_equal(s.box, BOX)


def test_the_ledger_hears_takeovers_on_a_real_session(hub: str, sessions) -> None:
    learner, teleop = sessions(listen=[hub]), sessions(connect=[hub])
    led = TakeoverLedger()
    sub = led.subscribe(learner)
    try:
        pub = teleop.declare_publisher(topics.takeover("r1"))
        wait_for(lambda: pub.matching_status.matching, 10, "the ledger's subscription")
        pub.put(takeover(seq=42))
        wait_for(lambda: led.report()["takeovers"] == 1, 10, "the Takeover")
        assert led.verify(step(seq=42)) and not led.verify(step(seq=43))
    finally:
        sub.undeclare()
