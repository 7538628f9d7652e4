"""Arbitration and safety (the guard's core): immediate engage, freshness by arrival and by the sender's clock,
one person in control, no motion without a person, liveliness loss, NaN guard, e-stop, stale proposals."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from pvp4real.actor.arbiter import Arbiter
from pvp4real.actor.takeovers import (
    ASSUMED_DELAY_S,
    MIN_HISTORY,
    WINDOW_S,
    SenderClock,
    TakeoverError,
    decode_takeover,
)
from pvp4real.common.protocol import Takeover, encode


class RecordingRobot:
    """A command side whose only hardware is a list of the velocities it was sent."""

    def __init__(self) -> None:
        self.sent: list[tuple[float, float]] = []

    def velocity(self, action: tuple[float, float]) -> tuple[float, float]:
        return float(np.clip(action[0], -1, 1)) * 2.0, float(np.clip(action[1], -1, 1)) * 1.0

    def send_velocity(self, linear: float, angular: float) -> None:
        self.sent.append((linear, angular))

    def stop(self) -> None:
        self.send_velocity(0.0, 0.0)


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


class Teleop:
    """One teleop's Takeovers, stamped with its own clock (here: ours minus an offset)."""

    def __init__(self, clock: Clock, name: str = "pad-a", offset: float = 5.0) -> None:
        self.clock, self.name, self.offset, self.seq = clock, name, offset, 0

    def msg(self, engaged: bool, a_h: tuple[float, float] = (0.5, -0.5), estop: bool = False,
            composed_ago: float = 0.0) -> bytes:
        self.seq += 1
        return encode(Takeover(robot="r0", t=self.clock.now - self.offset - composed_ago, seq=self.seq,
                               engaged=engaged, a_h=np.array(a_h if engaged else (0, 0), np.float32), estop=estop,
                               device="pad", teleop=self.name))


def make(unattended: bool = False) -> tuple[Arbiter, RecordingRobot, Clock, list[tuple[str, str]]]:
    robot, clock, modes = RecordingRobot(), Clock(), []
    arbiter = Arbiter(robot, deadline_s=0.3, proposal_timeout_s=0.3, robot="r0", unattended=unattended, clock=clock,
                      on_mode=lambda m, r: modes.append((m, r)))
    return arbiter, robot, clock, modes


def attended(teleops: tuple[str, ...] = ("pad-a",)) -> tuple[Arbiter, RecordingRobot, Clock, list, Teleop]:
    arbiter, robot, clock, modes = make()
    arbiter.set_alive(set(teleops))
    pad = Teleop(clock, teleops[0])
    for _ in range(MIN_HISTORY):  # a teleop's released stream from its start: its clock is known before it engages
        assert arbiter.offer(pad.msg(False)) == "accepted"
        clock.now += 0.05
    arbiter.propose((0.1, 0.0))
    arbiter.update()
    return arbiter, robot, clock, modes, pad


def test_policy_action_is_clamped_and_mapped_to_velocity_when_unattended() -> None:
    arbiter, robot, _, _ = make(unattended=True)
    arbiter.propose((0.5, 3.0))
    arbiter.update()
    assert robot.sent[-1] == (1.0, 1.0) and arbiter.mode == "agent"


def test_no_teleop_no_motion_and_status_says_why() -> None:
    arbiter, robot, clock, _ = make()
    arbiter.propose((0.5, 0.0))
    arbiter.update()
    assert arbiter.mode == "stopped" and robot.sent[-1] == (0.0, 0.0) and "no teleop alive" in arbiter.reason
    arbiter.set_alive({"pad-a"})
    arbiter.update()
    assert arbiter.mode == "stopped" and "deadman channel silent" in arbiter.reason  # alive but no Takeover yet
    arbiter.offer(Teleop(clock).msg(False))  # released messages count: someone watches
    arbiter.update()
    assert arbiter.mode == "agent" and robot.sent[-1] == (1.0, 0.0)
    clock.now += 0.31  # the stream goes silent: no one is known to watch any more
    arbiter.update()
    assert arbiter.mode == "stopped" and robot.sent[-1] == (0.0, 0.0)


def test_engage_is_applied_at_once_and_release_hands_back_to_the_policy() -> None:
    arbiter, robot, _, modes, pad = attended()
    arbiter.offer(pad.msg(True, (0.5, -0.5)))
    arbiter.update()
    assert robot.sent[-1] == (1.0, -0.5) and arbiter.mode == "human" and modes[-1][0] == "human"
    period = arbiter.end_period()
    assert period.mode == "human" and period.a_h == (0.5, -0.5) and period.teleop == "pad-a"
    assert period.takeover_seq == pad.seq and arbiter.owner == "pad-a"
    arbiter.offer(pad.msg(False))
    arbiter.update()
    assert robot.sent[-1] == (0.2, 0.0) and arbiter.mode == "agent" and arbiter.end_period().a_h is None
    assert arbiter.stats.engages == 1


def test_stale_takeover_stops_and_stays_stopped_until_that_teleop_is_fresh_again() -> None:
    arbiter, robot, clock, modes, pad = attended()
    arbiter.offer(pad.msg(True))
    arbiter.update()
    clock.now += 0.2
    arbiter.update()
    assert arbiter.mode == "human"
    clock.now += 0.11
    arbiter.update()
    assert arbiter.mode == "stopped" and robot.sent[-1] == (0.0, 0.0) and "stale" in modes[-1][1]
    for _ in range(3):
        arbiter.propose((0.9, 0.9))
        arbiter.update()
        assert robot.sent[-1] == (0.0, 0.0) and arbiter.end_period().mode == "stopped"
    arbiter.offer(pad.msg(True, (0.25, 0.0)))  # fresh again, deadman still held: the same person drives on
    arbiter.update()
    assert arbiter.mode == "human" and arbiter.owner == "pad-a" and robot.sent[-1] == (0.5, 0.0)
    arbiter.offer(pad.msg(False))
    arbiter.propose((0.5, 0.0))
    arbiter.update()
    assert arbiter.mode == "agent" and robot.sent[-1] == (1.0, 0.0)


def test_a_message_composed_long_before_it_arrived_is_not_applied() -> None:
    """SIGSTOP right after composing, SIGCONT 0.5 s later: the engaged message arrives 'new' but is old."""
    arbiter, robot, clock, _, pad = attended()
    for _ in range(5):
        clock.now += 0.05
        arbiter.offer(pad.msg(False))
    clock.now += 0.5
    assert arbiter.offer(pad.msg(True, (1.0, 1.0), composed_ago=0.5)) == "stale"
    arbiter.update()
    assert arbiter.mode != "human" and (2.0, 1.0) not in robot.sent
    assert arbiter.offer(pad.msg(True, (1.0, 1.0))) == "accepted"  # composed now: applied
    arbiter.update()
    assert arbiter.mode == "human"


def _stream(clock: SenderClock, sent: float, seconds: float, delay: float = 0.002, offset: float = 5.0,
            hz: float = 20.0) -> tuple[float, list[float]]:
    """A sender's messages at `hz` for `seconds` from `sent` (its clock: ours minus `offset`), each arriving
    `delay` after it was sent; returns the next send instant and each message's estimated age."""
    ages = []
    for _ in range(round(seconds * hz)):
        ages.append(clock.age(sent + offset + delay, sent))
        sent += 1.0 / hz
    return sent, ages


def test_sender_clock_a_paused_sender_is_seen_as_late_as_its_pause_whatever_its_own_clock_says() -> None:
    rng = np.random.default_rng(1)
    clock, sent = SenderClock(), 100.0
    for _ in range(200):  # 10 s at 20 Hz, 1-20 ms late each (a busy box, a WiFi link)
        delay = float(rng.uniform(0.001, 0.02))
        assert clock.age(sent + 5.0 + delay, sent) <= delay + ASSUMED_DELAY_S  # older by the assumption at most
        sent += 0.05
    for pause in (0.301, 0.31, 0.5, 2.0, 8.0):  # composed (after its own checks), paused, then sent: its old t
        estimate = clock.age(sent + 5.0 + pause, sent)
        # the window's best was under 5 ms late: never judged younger than it is
        assert pause <= estimate <= pause + ASSUMED_DELAY_S and clock.judged()
        sent += 0.05
    bare = SenderClock(assumed_delay_s=0.0)  # the offsets alone: short by the reference's own delay
    sent, _ = _stream(bare, 100.0, 1.0, delay=0.004)
    assert bare.age(sent + 5.0 + 0.004 + 0.5, sent) == pytest.approx(0.5)  # 0.504 s old: 4 ms of it unseen
    assert bare.age(sent + 0.05 + 5.0 + 1.0, sent + 0.05) == pytest.approx(1.0 - 0.004)
    assert len(clock._buckets) <= WINDOW_S + 1  # bounded memory: one number per second of the window


def test_sender_clock_forgets_a_slower_route_after_the_window_and_reads_skew_within_its_bound() -> None:
    clock = SenderClock(assumed_delay_s=0.0)
    sent, _ = _stream(clock, 100.0, 5.0)
    _, ages = _stream(clock, sent, WINDOW_S + 2.0, delay=0.402)  # the route gets 0.4 s slower for good
    assert ages[0] == pytest.approx(0.4) and ages[-1] == pytest.approx(0.0)
    held = ages[:int((WINDOW_S - 1.5) * 20)]  # the old best stays in the window 29-30 s after it arrived
    assert all(a == pytest.approx(0.4) for a in held)
    clock = SenderClock(assumed_delay_s=0.0)
    sent, _ = _stream(clock, 100.0, 5.0)
    creep = [clock.age(sent + 0.05 * k + 5.002 + 0.012 * 0.05 * k, sent + 0.05 * k) for k in range(40 * 20)]
    assert max(creep) > 0.3  # a delay creeping up 12 ms a second: past the deadline within the window
    for ppm in (100.0, -100.0):  # the sender's clock runs fast / slow: 10 minutes at 20 Hz, 2 ms late each
        clock, worst = SenderClock(assumed_delay_s=0.0), 0.0
        for k in range(12_000):
            ours = 0.05 * k
            worst = max(worst, abs(clock.age(ours + 0.002, ours * (1 + ppm * 1e-6))))
        assert worst <= abs(ppm) * 1e-6 * WINDOW_S + 1e-9


def test_sender_clock_a_clock_that_goes_back_or_a_silent_window_is_judged_anew() -> None:
    clock = SenderClock(assumed_delay_s=0.0)
    sent, _ = _stream(clock, 100.0, 1.0)
    now = sent + 5.002
    assert clock.age(now, sent) == pytest.approx(0.0) and clock.judged()
    assert clock.age(now + 0.05, 3.0) == 0.0 and not clock.judged()  # t went back: a restarted clock, no reference
    for k in range(1, MIN_HISTORY + 1):
        clock.age(now + 0.05 * (k + 1), 3.0 + 0.05 * k)
    assert clock.judged()
    assert clock.age(now + 0.5, 1000.0) == 0.0  # jumped ahead: a smaller offset, the new reference at once
    assert clock.age(now + 0.55, 1000.05) == pytest.approx(0.0)
    assert clock.age(now + 0.55 + WINDOW_S + 1.0, 1000.1) == 0.0 and not clock.judged()  # silent a window: unknown


def test_an_engage_needs_its_senders_clock_known_and_any_delay_past_the_deadline_is_refused() -> None:
    arbiter, robot, clock, _ = make()
    arbiter.set_alive({"pad-a"})
    pad = Teleop(clock)
    outcomes = []
    for _ in range(MIN_HISTORY + 1):  # a teleop that starts with its deadman down
        outcomes.append(arbiter.offer(pad.msg(True, (1.0, 1.0))))
        arbiter.update()
        clock.now += 0.05
    assert outcomes == ["unjudged"] * MIN_HISTORY + ["accepted"] and arbiter.mode == "human"
    rng = np.random.default_rng(2)
    for _ in range(50):  # pauses between compose and send, each past the deadline, the stream busy between them
        for _ in range(5):
            arbiter.offer(pad.msg(True, (0.5, 0.0), composed_ago=float(rng.uniform(0.0, 0.02))))
            clock.now += 0.05
        pause = float(rng.uniform(0.301, 3.0))
        clock.now += pause
        assert arbiter.offer(pad.msg(True, (1.0, -1.0), composed_ago=pause)) == "stale"
        arbiter.update()
        assert arbiter.mode == "stopped" and (2.0, -1.0) not in robot.sent
        clock.now += 0.05
        arbiter.offer(pad.msg(False))
        arbiter.update()


def test_a_restarted_sender_is_a_new_clock_its_engage_waits_for_its_history() -> None:
    arbiter, robot, clock, _, pad = attended()
    arbiter.offer(pad.msg(True, (0.5, 0.0)))
    arbiter.update()
    assert arbiter.mode == "human"
    pad.seq, pad.offset = 0, -40.0  # restarted with the same id: seq from 0 again, another clock
    assert arbiter.offer(pad.msg(True, (0.25, 0.0))) == "unjudged"
    arbiter.update()
    assert arbiter.mode == "stopped" and robot.sent[-1] == (0.0, 0.0)  # its old message no longer drives
    for _ in range(MIN_HISTORY):
        clock.now += 0.05
        arbiter.offer(pad.msg(False))
    clock.now += 0.05
    assert arbiter.offer(pad.msg(True, (0.25, 0.0))) == "accepted"
    arbiter.update()
    assert arbiter.mode == "human" and robot.sent[-1] == (0.5, 0.0)


def test_teleop_gone_while_engaged_stops_and_the_policy_does_not_take_over() -> None:
    arbiter, robot, clock, _, pad = attended(("pad-a", "pad-b"))
    other = Teleop(clock, "pad-b")
    arbiter.offer(other.msg(False))
    arbiter.offer(pad.msg(True))
    arbiter.update()
    assert arbiter.owner == "pad-a"
    arbiter.set_alive({"pad-b"})
    arbiter.update()
    assert arbiter.mode == "stopped" and robot.sent[-1] == (0.0, 0.0) and "gone" in arbiter.reason
    for _ in range(5):  # the bystander's released stream does not hand the robot to the policy
        clock.now += 0.05
        arbiter.offer(other.msg(False))
        arbiter.propose((0.5, 0.0))
        arbiter.update()
        assert arbiter.mode == "stopped"
    arbiter.offer(other.msg(True, (0.2, 0.0)))  # a person engages (anew): they take control
    arbiter.update()
    assert arbiter.mode == "human" and arbiter.owner == "pad-b" and robot.sent[-1] == pytest.approx((0.4, 0.0))


def test_the_first_teleop_to_engage_owns_the_robot_others_are_ignored_and_told() -> None:
    arbiter, robot, clock, _, pad = attended(("pad-a", "pad-b"))
    other = Teleop(clock, "pad-b", offset=-3.0)
    arbiter.offer(pad.msg(True, (0.5, 0.0)))
    arbiter.update()
    for _ in range(10):
        clock.now += 0.01
        arbiter.offer(other.msg(True, (-1.0, 1.0)))
        arbiter.offer(pad.msg(True, (0.5, 0.0)))
        arbiter.update()
        assert arbiter.owner == "pad-a" and robot.sent[-1] == (1.0, 0.0)
    snap = arbiter.snapshot()
    assert snap["owner"] == "pad-a" and "pad-b ignored" in snap["warning"]
    arbiter.offer(pad.msg(False))  # the owner releases: the other, still engaged, must engage anew
    arbiter.offer(other.msg(True, (-1.0, 1.0)))
    arbiter.update()
    assert arbiter.owner == "" and arbiter.mode == "agent"
    arbiter.offer(other.msg(False))
    arbiter.offer(other.msg(True, (-1.0, 1.0)))
    arbiter.update()
    assert arbiter.owner == "pad-b" and robot.sent[-1] == (-2.0, 1.0)


@pytest.mark.slow
def test_garbage_and_floods_cannot_displace_the_owner_or_cause_a_stale_stop() -> None:
    arbiter, robot, clock, _, pad = attended()
    flood = Teleop(clock, "intruder")
    rng = np.random.default_rng(0)
    arbiter.offer(pad.msg(True, (0.5, 0.0)))
    for step in range(60):  # 3 s: the owner re-sends at 20 Hz, 500 foreign payloads between each
        clock.now += 0.05
        for _ in range(250):
            arbiter.offer(rng.bytes(int(rng.integers(1, 900))))
            arbiter.offer(flood.msg(bool(step % 2), (-1.0, -1.0)))
        arbiter.offer(pad.msg(True, (0.5, 0.0)))
        arbiter.update()
        assert arbiter.mode == "human" and robot.sent[-1] == (1.0, 0.0)
    counts = arbiter.stats.takeovers
    assert counts["malformed"] == 60 * 250 and counts["rate_limited"] > 0


def test_container_bombs_and_wrong_shapes_are_rejected_before_allocation() -> None:
    bomb = msgpack.packb({"k": "Takeover", "v": 1, "a_h": [[]] * 200})
    with pytest.raises(TakeoverError):
        decode_takeover(bomb)
    with pytest.raises(TakeoverError):
        decode_takeover(b"\xdd\xff\xff\xff\xff")  # an array header claiming 4 billion items
    good = Teleop(Clock()).msg(True, (0.25, -1.0))
    assert decode_takeover(good).a_h == (0.25, -1.0) and decode_takeover(good).teleop == "pad-a"
    with pytest.raises(TakeoverError):
        decode_takeover(good + b"\0" * 1024)


def test_nan_policy_output_gives_zero_velocity_for_that_tick_and_is_counted() -> None:
    arbiter, robot, _, _, _ = attended()
    arbiter.propose((math.nan, 0.2))
    arbiter.update()
    assert robot.sent[-1] == (0.0, 0.0) and arbiter.mode == "stopped" and arbiter.stats.nan_actions == 1
    arbiter.propose((0.5, 0.0))
    arbiter.update()
    assert robot.sent[-1] == (1.0, 0.0) and arbiter.mode == "agent"


def test_stale_proposals_give_zero_never_the_old_command() -> None:
    arbiter, robot, clock, _, pad = attended()
    arbiter.propose((0.5, 0.0))
    arbiter.update()
    clock.now += 0.2
    arbiter.offer(pad.msg(False))
    arbiter.update()
    assert robot.sent[-1] == (1.0, 0.0)
    clock.now += 0.11  # no proposal for 0.31 s: the actor is stalled
    arbiter.offer(pad.msg(False))
    arbiter.update()
    assert robot.sent[-1] == (0.0, 0.0) and "stale" in arbiter.reason


def test_estop_from_any_teleop_latches_until_that_teleop_clears_it() -> None:
    arbiter, robot, clock, _, pad = attended(("pad-a", "pad-b"))
    other = Teleop(clock, "pad-b")
    arbiter.offer(other.msg(False, estop=True))
    arbiter.update()
    assert arbiter.mode == "stopped" and robot.sent[-1] == (0.0, 0.0) and "e-stop" in arbiter.reason
    arbiter.offer(pad.msg(False))
    arbiter.update()
    assert arbiter.mode == "stopped"  # only the one who pressed it clears it
    arbiter.offer(other.msg(False))
    arbiter.update()
    assert arbiter.mode == "agent"


def test_a_takeover_for_another_robot_or_replayed_is_dropped() -> None:
    arbiter, _, clock, _, pad = attended()
    replay = pad.msg(True)
    assert arbiter.offer(replay) == "accepted"
    assert arbiter.offer(replay) == "old"
    foreign = encode(Takeover(robot="r9", t=clock.now, seq=99, engaged=True, a_h=np.zeros(2, np.float32),
                              teleop="pad-a"))
    assert arbiter.offer(foreign) == "foreign"


def _sim_takeover(clock: Clock, seq: int, sim_seq: int, teleop: str = "sim-a", engaged: bool = False) -> bytes:
    return encode(Takeover(robot="r0", t=clock.now, seq=seq, engaged=engaged, a_h=np.zeros(2, np.float32),
                           device="simulated", teleop=teleop, sim_seq=sim_seq))


def test_the_guard_hears_the_simulated_humans_answers_only_from_a_live_teleop_and_once_decided() -> None:
    """A paced robot waits for `heard_sim_seq`: the highest Takeover.sim_seq of a live teleop, taken
    into account by a decision (update), so the command the world steps with reflects that answer."""
    arbiter, _, clock, _ = make()
    arbiter.propose((0.2, 0.0))
    assert arbiter.offer(_sim_takeover(clock, 1, 4, teleop="ghost")) == "unannounced"
    arbiter.update()
    assert arbiter.heard_sim_seq == -1  # not a live teleop
    arbiter.set_alive({"sim-a"})
    assert arbiter.offer(_sim_takeover(clock, 1, 0)) == "accepted"  # "a simulated human, nothing answered yet"
    assert arbiter.heard_sim_seq == -1  # routed, not yet decided on
    arbiter.update()
    assert arbiter.heard_sim_seq == 0 and arbiter.mode == "agent"
    arbiter.offer(_sim_takeover(clock, 2, 7))
    arbiter.offer(_sim_takeover(clock, 3, 6))  # an older answer later: the highest stays
    arbiter.update()
    assert arbiter.heard_sim_seq == 7


def test_a_stop_only_from_a_stale_input_is_told_apart_from_a_real_one() -> None:
    arbiter, _, clock, _ = make()
    arbiter.set_alive({"sim-a"})
    arbiter.propose((0.2, 0.0))
    arbiter.offer(_sim_takeover(clock, 1, 0))
    arbiter.update()
    assert arbiter.mode == "agent" and not arbiter.stale_stop()
    clock.now += 0.5  # the teleop starved: its stream is stale (and so is the proposal)
    arbiter.update()
    assert arbiter.mode == "stopped" and arbiter.stale_stop()
    arbiter.propose((0.2, 0.0))
    arbiter.offer(_sim_takeover(clock, 2, 1))
    arbiter.update()
    assert arbiter.mode == "agent" and not arbiter.stale_stop()
    arbiter.offer(encode(Takeover(robot="r0", t=clock.now, seq=3, a_h=np.zeros(2, np.float32), estop=True,
                                  teleop="sim-a", sim_seq=1)))
    arbiter.update()
    assert arbiter.mode == "stopped" and not arbiter.stale_stop()  # an e-stop is no stale input


def test_a_takeover_without_sim_seq_is_refused_by_the_guards_decoder() -> None:
    """The field set is strict (every part ships together): a Takeover of the old layout is malformed."""
    raw = msgpack.unpackb(encode(Takeover(robot="r0", a_h=np.zeros(2, np.float32), teleop="t", sim_seq=3)))
    assert decode_takeover(msgpack.packb(raw)).sim_seq == 3
    del raw["sim_seq"]
    with pytest.raises(TakeoverError):
        decode_takeover(msgpack.packb(raw))
    for bad in (-2, True, 1.0, "3", 2**63):
        with pytest.raises(TakeoverError, match="sim_seq"):
            decode_takeover(msgpack.packb({**raw, "sim_seq": bad}))
