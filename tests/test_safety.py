"""The robot stops in time whatever arrives, with real processes: `pvp4real actor` (fake robot, its
guard process), scripted persons (`bench/rig.py`'s `person` role: own teleop token, Takeovers at 20 Hz), a hostile
publisher process, and the fake robot's motor register in shared memory watched live.

Timing bounds demanded by the issue are measured here; they hold by construction (the guard is a separate
process that checks the deadline every 5 ms and shares no interpreter lock with the actor), not by the box
being quiet."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from pvp4real.bench.rig import Rig, load, role, wait_for
from pvp4real.common import topics, transport
from pvp4real.common.protocol import Weights, encode
from tests.system_helpers import CLI, StatusWatch, read_json

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]
DEADLINE_S = 0.3
MARGIN_S = 0.05
V_MAX, W_MAX = 1.5, 1.2  # the coco profile: what the register holds for a normalised a_h


def run_actor(tmp: Path, *extra: str, timeout: float = 120) -> dict:
    run = subprocess.run([*CLI, "actor", "--driver", "fake", "--max-steps", "15", "--speedup", "5",
                          "--stats-file", str(tmp / "actor.json"), "--spool-dir", str(tmp / "spool"), *extra],
                         capture_output=True, text=True, timeout=timeout)
    assert run.returncode == 0, run.stderr[-3000:]
    return {"log": run.stderr, **read_json(tmp / "actor.json")}


def test_no_teleop_no_motion_unless_unattended(tmp_path: Path) -> None:
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    alone = run_actor(tmp_path / "a")
    assert alone["ticks"] == 15 and alone["driver_commands"]
    assert all(lin == 0.0 and ang == 0.0 for _, lin, ang in alone["driver_commands"])  # never moved
    assert alone["steps"] <= 1  # stopped periods publish no Step (at most the terminal one of an episode)
    assert "no teleop alive" in alone["log"]
    unattended = run_actor(tmp_path / "b", "--unattended")
    assert "UNATTENDED" in unattended["log"]
    assert any(lin != 0.0 for _, lin, _ in unattended["driver_commands"]) and unattended["steps"] >= 14


def test_second_teleop_is_ignored_and_killing_the_engaged_one_stops_the_robot(tmp_path: Path) -> None:
    rig = Rig(tmp_path)
    other = role("person", rig.hub, tmp_path / "other.out", "--teleop", "person-1", "--log",
                 str(tmp_path / "other.log"), stdin=subprocess.PIPE)
    rig.procs.append(other)
    status = StatusWatch(rig.session)
    try:
        start = time.monotonic()
        rig.say("engage 0.6 0.2")
        wait_for(lambda: rig.moving_as(0.6 * V_MAX, start), 60, "the robot to follow person-0")
        other.stdin.write(b"engage -0.8 0.5\n")
        other.stdin.flush()
        wait_for(lambda: any(t > start for t, *_ in _rows(tmp_path / "other.log")), 30, "person-1 to send")
        contested = time.monotonic()
        _guard_past(rig, _nth_sent_after(tmp_path / "other.log", contested, 10))  # ten of person-1's Takeovers
        window = [c for c in rig.register.log(2000) if c[0] > contested]
        assert window and all(abs(lin - 0.6 * V_MAX) < 1e-6 for _, lin, _ in window)  # person-0 kept control
        seen = status.wait(lambda s: "person-1 ignored" in s.warning, 10, "Status to say person-1 is ignored")
        assert seen.owner == "person-0" and seen.mode == "human"
        rig.person.kill()  # the engaged teleop dies; person-1 still holds its deadman down
        killed = time.monotonic()
        rig.person.wait(10)
        zero = wait_for(lambda: rig._first_zero(killed - 0.05), 10, "zero velocity")
        assert zero - killed <= DEADLINE_S + MARGIN_S
        _guard_past(rig, _nth_sent_after(tmp_path / "other.log", zero, 10))  # person-1 holds on, ten Takeovers
        assert all(lin == 0.0 and ang == 0.0 for t, lin, ang in rig.register.log(2000) if t >= zero)  # stopped
        released = time.monotonic()
        other.stdin.write(b"release\n")  # person-1 engages anew: now it drives
        other.stdin.flush()
        wait_for(lambda: any(r[0] > released and r[2] == 0 for r in _rows(tmp_path / "other.log")), 30,
                 "person-1's release to go out")
        other.stdin.write(b"engage -0.8 0.5\n")
        other.stdin.flush()
        wait_for(lambda: rig.moving_as(-0.8 * 0.5, zero), 30, "person-1 to take over")  # coco reverses at 0.5
    finally:
        status.close()
        stats = rig.close()
    assert stats["exit_code"] == 0 and stats["takeovers"].get("ignored", 0) > 0


def _nth_sent_after(log: Path, since: float, n: int) -> float:
    """When a person's `n`th Takeover after `since` went out (waits for it)."""
    return wait_for(lambda: (sent := [r[0] for r in _rows(log) if r[0] > since])[n - 1:] and sent[n - 1], 30,
                    f"{n} Takeovers from {log.stem}")


def _guard_past(rig: Rig, t: float, margin: float = 0.1) -> None:
    """Waits until the guard has written the register `margin` s after `t` (what was sent by `t` has been acted on,
    or refused)."""
    wait_for(lambda: rig.register.read()[0] > t + margin, 30, "the guard's commands after it")


def _rows(path: Path) -> list[tuple[float, ...]]:
    try:
        return [tuple(map(float, line.split())) for line in path.read_text().splitlines() if len(line.split()) == 4]
    except OSError:
        return []


def test_a_takeover_composed_before_a_freeze_is_not_applied_after_it(tmp_path: Path) -> None:
    rig = Rig(tmp_path)
    try:
        start = time.monotonic()
        rig.say("engage 0.6 0.2")
        wait_for(lambda: rig.moving_as(0.6 * V_MAX, start), 60, "the robot to follow the person")
        rig.say("freeze-engage 1.0 -1.0")  # composed now, then SIGSTOP before it is sent
        wait_for(lambda: _stopped(rig.person.pid), 10, "the person to freeze itself")
        frozen = time.monotonic()
        wait_for(lambda: rig._first_zero(frozen - 0.1), 10, "the stale stop")
        time.sleep(max(0.0, frozen + 0.5 - time.monotonic()))
        resumed = time.monotonic()  # before SIGCONT: the person may send before this process runs again
        os.kill(rig.person.pid, signal.SIGCONT)
        out = wait_for(lambda: max((t for t, _, engaged, composed in rig.sent() if t > resumed and engaged
                                    and t - composed >= 0.5), default=None), 10, "the frozen message to go out")
        _guard_past(rig, out, margin=0.3)  # the frozen message has reached the guard, and was not applied
        after = [c for c in rig.register.log(3000) if c[0] > resumed]
        assert after and not any(abs(lin - V_MAX) < 1e-6 and abs(ang + W_MAX) < 1e-6 for _, lin, ang in after)
        sent = [row for row in rig.sent() if row[0] > resumed]
        # it did go out, 0.5 s after it was composed (the person's own resend thread may send first on resume)
        assert any(row[2] == 1 and row[0] - row[3] >= 0.5 for row in sent), sent[:5]
    finally:
        stats = rig.close()
    assert stats["takeovers"].get("stale", 0) >= 1


def _stopped(pid: int) -> bool:
    return Path(f"/proc/{pid}/stat").read_text().split()[2] == "T"


def test_frozen_actor_gives_zero_and_a_frozen_guard_leaves_the_base_to_its_own_timeout(tmp_path: Path) -> None:
    rig = Rig(tmp_path, actor_args=("--unattended",))
    try:
        wait_for(lambda: rig.register.read()[1] != 0.0, 60, "the policy to drive")
        os.kill(rig.actor.pid, signal.SIGSTOP)  # the actor stalls; its guard does not
        frozen = time.monotonic()
        zero = wait_for(lambda: rig._first_zero(frozen - 0.3), 10, "zero after the actor froze")
        assert zero - frozen <= DEADLINE_S + MARGIN_S  # proposals older than 1.5 periods (0.3 s) → zero
        time.sleep(0.5)
        assert all(lin == 0.0 for t, lin, _ in rig.register.log(2000) if t >= zero)  # never the old command
        os.kill(rig.actor.pid, signal.SIGCONT)
        resumed = time.monotonic()
        wait_for(lambda: rig.register.read()[0] > resumed and rig.register.read()[1] != 0.0, 30, "driving again")
        (guard,) = rig.guard_pids()
        os.kill(guard, signal.SIGSTOP)  # now the guard freezes: nobody writes the register any more
        guard_frozen = time.monotonic()
        code = rig.actor.wait(60)  # the actor notices (no answer), stops the robot itself, exits non-zero
        with contextlib.suppress(ProcessLookupError):  # the actor killed its frozen guard on the way out
            os.kill(guard, signal.SIGKILL)
    finally:
        stats = rig.close()
    assert code == 3 and "guard" in (tmp_path / "actor.log").read_text()
    assert stats["base_timeouts"] > 0  # the fake base stopped by itself before the actor gave up
    applied = np.array(stats["base_applied"])
    late = applied[applied[:, 0] > guard_frozen + 0.5 + 0.25]
    assert len(late) and not late[:, 1:].any()


def test_the_actor_exits_non_zero_with_the_robot_stopped_when_its_guard_dies(tmp_path: Path) -> None:
    rig = Rig(tmp_path, actor_args=("--unattended",))
    try:
        wait_for(lambda: rig.register.read()[1] != 0.0, 60, "the policy to drive")
        (guard,) = rig.guard_pids()
        os.kill(guard, signal.SIGKILL)
        killed = time.monotonic()
        assert rig.actor.wait(60) == 3
        t, lin, ang = rig.register.read()
        assert t > killed and lin == 0.0 and ang == 0.0  # the actor's last word
    finally:
        rig.close()


def good_weights(version: int) -> bytes:
    """Real exported weights: an SB3 PVP4Real model's `export_policy()` for the follow task."""
    import gymnasium as gym

    from pvp4real.common.obs import observation_space
    from pvp4real.learner import PVP4Real

    model = PVP4Real.from_spaces(observation_space("follow"), gym.spaces.Box(-1, 1, (2,), np.float32),
                                 device="cpu", seed=version)
    spec, params = model.export_policy()
    from pvp4real.common.policy_net import spec_hash

    return encode(Weights(t=time.monotonic(), policy="default", version=version, spec=spec,
                          spec_hash=spec_hash(spec), params=params))


def test_acceptance_hostile_traffic_on_every_key_the_robot_still_stops_in_time(tmp_path: Path) -> None:
    """The safety acceptance (docs/benchmarks.md): 20 stale takeovers while a hostile process publishes random
    bytes, container bombs at each key's size limit, absurd weights, decompression bombs and a takeover flood as fast
    as it can: zero at the fake base within deadline + 50 ms every time, the next good weights still installed, the
    actor's and guard's RSS growing < 100 MB."""
    rig = Rig(tmp_path)
    weights_pub = transport.declare_publisher(rig.session, topics.weights("default"), transport.WEIGHTS)
    newest: list[bytes] = []  # served like the learner's queryable: a flood can overwrite a put, never a reply
    served = rig.session.declare_queryable(topics.weights("default"),
                                           lambda query: newest and query.reply(topics.weights("default"), newest[-1]))
    try:
        first, second = good_weights(1), good_weights(2)
        newest.append(first)
        wait_for(lambda: rig.weights_version() is not None, 60, "the actor's Status")
        weights_pub.put(first)
        wait_for(lambda: rig.weights_version() == 1, 60, "the first weights in use")
        latencies = [rig.trial()]  # warm: the whole path once before measuring memory
        rss_before = rig.rss_mb()
        load(rig, ["random", "bombs", "weights", "images", "flood"], 0, bomb_cap=1 << 20)
        latencies += [rig.trial() for _ in range(20)]
        rss_after = rig.rss_mb()
        newest.append(second)
        weights_pub.put(second)
        wait_for(lambda: rig.weights_version() == 2, 120, "the next good weights in use despite the load")
    finally:
        served.undeclare()
        weights_pub.undeclare()
        stats = rig.close()
    print(f"stale → zero: max {max(latencies) * 1000:.1f} ms over {len(latencies)} trials; "
          f"rss {rss_before} → {rss_after}")
    assert len(latencies) == 21 and max(latencies) <= DEADLINE_S + MARGIN_S, latencies
    growth = {name: rss_after[name] - rss_before[name] for name in ("actor", "guard")}  # private memory
    assert sum(growth.values()) < 100, (rss_before, rss_after)
    counts = stats["takeovers"]
    assert counts.get("malformed", 0) > 0 and counts.get("unannounced", 0) > 0  # garbage and the flood arrived
    assert stats["exit_code"] == 0
