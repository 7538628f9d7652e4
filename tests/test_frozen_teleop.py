"""A teleop frozen between reading its device and sending (SIGSTOP, as a scheduler stall or a slow read does)
never drives the robot with the old reading, with real processes: `pvp4real actor` (fake robot, its guard),
the real teleop client in its own process (`tests.frozen_teleop`), and the motor register watched live.

Each trial engages, then freezes the teleop right after a reading with an action it never sends fresh, for
longer than the deadline, and resumes it. Half the trials freeze before the client composes the Takeover
(the client itself then sends it released), half inside the sink after the client's check (it goes out
engaged, stamped with its reading time, and the guard finds it stale). The register must never hold that
action.

The second test is the hardest case of the second kind, on a busy box: the sender frozen after its own check
and resumed just past the deadline, so that only the guard, from what it observes of that sender's clock,
can tell the Takeover is late."""

from __future__ import annotations

import dataclasses
import os
import queue
import random
import signal
import subprocess
import time
from pathlib import Path

import pytest

from pvp4real.bench.rig import Rig, role, spawn, wait_for
from tests.teleop_helpers import TakeoverInbox

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]
TRIALS = int(os.environ.get("FROZEN_TRIALS", "100"))  # the acceptance asks for 100
V_MAX, W_MAX = 1.5, 1.2  # the coco profile
FROZEN_S = 0.45  # past the 0.3 s deadline, within the 1 s liveliness lease


def _stopped(pid: int) -> bool:
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "T"


def _frozen_reads(log: Path) -> list[float]:
    return [float(line.split()[1]) for line in log.read_text().splitlines() if line.startswith("frozen ")]


def _drove(rig: Rig, a_h: tuple[float, float], since: float) -> bool:
    return any(t >= since and abs(lin - a_h[0] * V_MAX) < 1e-4 and abs(ang - a_h[1] * W_MAX) < 1e-4
               for t, lin, ang in rig.register.log(3000))


def test_no_engaged_takeover_from_a_stale_reading_reaches_the_robot(tmp_path: Path, sessions) -> None:
    rig = Rig(tmp_path)
    rig.person.kill()  # the rig's scripted person: this test's teleop is the real client
    rig.person.wait(10)
    log = tmp_path / "frozen.out"
    teleop = spawn(["-m", "tests.frozen_teleop", rig.hub, "frozen-0"], log, stdin=subprocess.PIPE)
    inbox = TakeoverInbox(sessions(connect=[rig.hub]), robot="robot0")
    stale_engaged, out_engaged = 0, 0
    try:
        wait_for(lambda: "ready" in log.read_text(), 60, "the teleop")
        for k in range(TRIALS):
            drove, engaged = _trial(rig, teleop, inbox, log, k)
            stale_engaged += drove
            out_engaged += engaged
    finally:
        inbox.close()
        _say(teleop, None)
        stats = rig.close()
    print(f"{TRIALS} frozen-teleop trials: {stale_engaged} stale engaged reached the robot; {out_engaged} went out "
          f"engaged (frozen after the client's check), guard stale {stats['takeovers'].get('stale', 0)}")
    assert stale_engaged == 0
    assert out_engaged == TRIALS // 2  # the sink freezes: sent engaged with the old reading time, refused
    assert stats["takeovers"].get("stale", 0) >= TRIALS // 2


def _engage_then_freeze(rig: Rig, teleop: subprocess.Popen, log: Path, k: int, freeze: str,
                        a_h: tuple[float, float]) -> tuple[float, float]:
    """Engages until the robot follows, then has the teleop freeze itself (`freeze`: "freeze-read" or
    "freeze-send") at a reading of `a_h`: (when the engage began, the frozen reading's time)."""
    start = time.monotonic()
    _say(teleop, "engage 0.6 0.2")
    wait_for(lambda: rig.moving_as(0.6 * V_MAX, start), 60, "the robot to follow the teleop")
    _say(teleop, f"{freeze} {a_h[0]} {a_h[1]}")
    wait_for(lambda: _stopped(teleop.pid), 30, "the teleop to freeze")
    read_at = wait_for(lambda: len(_frozen_reads(log)) > k and _frozen_reads(log)[k], 10, "the reading time")
    return start, read_at


def _trial(rig: Rig, teleop: subprocess.Popen, inbox: TakeoverInbox, log: Path, k: int) -> tuple[bool, bool]:
    """One trial: (the robot drove the frozen reading's action, the frozen reading went out engaged)."""
    a_h = (round(0.3 + 0.004 * k, 3), -0.5)  # this trial's frozen action: never read fresh after
    start, read_at = _engage_then_freeze(rig, teleop, log, k, "freeze-read" if k % 2 == 0 else "freeze-send", a_h)
    time.sleep(max(0.0, read_at + FROZEN_S - time.monotonic()))
    resumed = time.monotonic()
    os.kill(teleop.pid, signal.SIGCONT)
    msg = inbox.wait_for(lambda m: abs(m.t - read_at) < 1e-6 or _is(m, a_h), 30)  # the frozen reading went out
    wait_for(lambda: rig.register.read()[0] > resumed + 0.15, 30, "the guard's next commands")
    drove = _drove(rig, a_h, start)
    _say(teleop, "release")
    return drove, bool(msg.engaged)


def _is(msg: object, a_h: tuple[float, float]) -> bool:
    return bool(msg.engaged) and abs(msg.a_h[0] - a_h[0]) < 1e-6 and abs(msg.a_h[1] - a_h[1]) < 1e-6


def _say(proc: subprocess.Popen, line: str | None) -> None:
    if line is None:
        proc.send_signal(signal.SIGCONT)
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
        return
    proc.stdin.write((line + "\n").encode())
    proc.stdin.flush()


DELAYED_TRIALS = int(os.environ.get("DELAYED_TRIALS", "100"))  # the acceptance asks for 100
DEADLINE_S, MARGIN_S = 0.3, 0.05
LATE_S = (0.0, 0.004)  # each Takeover is put this long past the deadline (uniform): just late, the hardest case
BUSY_S = 240.0  # the load ends by itself even if this test does not


@dataclasses.dataclass
class Delayed:
    """One trial's outcome."""

    drove: bool  # the robot drove the late Takeover's action
    moved: bool  # the robot moved at all between its stop and the late put
    stop_s: float  # the last put before the freeze → the robot's stop
    seen: bool  # another session saw the late one go out engaged
    put_age_s: float  # the late one's reading age when it was put
    wake_s: float  # SIGCONT → the put


def test_an_engaged_takeover_delayed_by_its_own_sender_on_a_busy_box_is_never_applied(tmp_path: Path,
                                                                                       sessions) -> None:
    """The real client frozen (SIGSTOP) after composing an engaged Takeover and passing its own age check, just
    before the put, while two busy loops keep both cores loaded, and resumed so that it puts it 0-4 ms after
    its reading turned older than the deadline: it goes out engaged with its old `t`, the newest its sender
    has, just late. The guard must refuse every one (judged against the smallest offset of that sender's
    recent messages), and the robot must stop within the deadline + 50 ms of the last Takeover put before the
    freeze and stay stopped until the late one is put. A trial whose put came before the deadline (the resume
    is aimed by the wake-up times seen so far) is not one of the delayed ones: run again, at most 2x."""
    rig = Rig(tmp_path)
    rig.person.kill()
    rig.person.wait(10)
    log = tmp_path / "frozen.out"
    teleop = spawn(["-m", "tests.frozen_teleop", rig.hub, "frozen-0"], log, stdin=subprocess.PIPE)
    rig.procs += [role("busy", rig.hub, tmp_path / f"busy-{i}.log", "--seconds", str(BUSY_S)) for i in range(2)]
    inbox = TakeoverInbox(sessions(connect=[rig.hub]), robot="robot0")
    trials: list[Delayed] = []
    rng = random.Random(28)
    try:
        wait_for(lambda: "ready" in log.read_text(), 60, "the teleop")
        while sum(t.put_age_s > DEADLINE_S for t in trials) < DELAYED_TRIALS and len(trials) < 2 * DELAYED_TRIALS:
            wake = sorted(t.wake_s for t in trials)[len(trials) // 2] if trials else 0.001
            trials.append(_delayed_trial(rig, teleop, inbox, log, len(trials), rng.uniform(*LATE_S) - wake))
    finally:
        inbox.close()
        _say(teleop, None)
        stats = rig.close()
    late = [t for t in trials if t.put_age_s > DEADLINE_S]
    past = sorted(1000 * (t.put_age_s - DEADLINE_S) for t in late)
    stops = sorted(1000 * t.stop_s for t in trials)
    print(f"{len(late)} engaged Takeovers put {past[0]:.1f}-{past[-1]:.1f} ms past the deadline (p50 "
          f"{past[len(past) // 2]:.1f}) by their frozen sender on a busy box ({len(trials) - len(late)} more put "
          f"before it): {sum(t.drove for t in late)} applied, {sum(t.moved for t in trials)} times moving while "
          f"frozen; stop after the last put: p50 {stops[len(stops) // 2]:.1f} ms, max {stops[-1]:.1f} ms; "
          f"seen going out engaged {sum(t.seen for t in late)}; guard stale {stats['takeovers'].get('stale', 0)}")
    assert len(late) == DELAYED_TRIALS
    assert not any(t.drove or t.moved for t in late)
    assert stops[-1] <= 1000 * (DEADLINE_S + MARGIN_S)
    assert stats["takeovers"].get("stale", 0) >= DELAYED_TRIALS


def _delayed_trial(rig: Rig, teleop: subprocess.Popen, inbox: TakeoverInbox, log: Path, k: int,
                   resume_after_s: float) -> Delayed:
    """One trial: engaged, then frozen just before putting the engaged Takeover of a new reading; SIGCONT
    `resume_after_s` after that reading turned older than the deadline."""
    a_h = (round(0.3 + 0.002 * k, 3), -0.5)  # this trial's late action: never sent in time
    start, read_at = _engage_then_freeze(rig, teleop, log, k, "freeze-send", a_h)
    last_put = _lines(log, "last-put")[k]
    resume = read_at + DEADLINE_S + resume_after_s
    while time.monotonic() < resume:  # to the 0.1 ms: a sleep alone oversleeps by more
        time.sleep(max(0.0, resume - time.monotonic() - 0.002))
    resumed = time.monotonic()
    os.kill(teleop.pid, signal.SIGCONT)
    put = wait_for(lambda: len(_lines(log, "put-frozen")) > k and _lines(log, "put-frozen")[k], 30, "the put")
    wait_for(lambda: rig.register.read()[0] > put + 0.15, 30, "the guard's commands after it")
    try:  # another session saw it go out engaged (Takeovers are dropped, not queued, on a congested link)
        seen = inbox.wait_for(lambda m: abs(m.t - read_at) < 1e-6, 2.0).engaged
    except queue.Empty:
        seen = False
    zero = rig._first_zero(last_put)
    assert zero is not None, "the robot did not stop while the teleop was frozen"
    held = [c for c in rig.register.log(3000) if zero <= c[0] <= put]
    moved = not all(lin == 0.0 and ang == 0.0 for _, lin, ang in held)
    drove = _drove(rig, a_h, start)
    _say(teleop, "release")
    return Delayed(drove, moved, zero - last_put, seen, put - read_at, put - resumed)


def _lines(log: Path, word: str) -> list[float]:
    return [float(line.split()[1]) for line in log.read_text().splitlines() if line.startswith(word + " ")]
