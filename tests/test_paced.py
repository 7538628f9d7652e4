"""The paced clock: a paced fake robot ticks only as fast as a paced learner trains.

Real parts: the learner service, the actor (its guard a real process) and the simulated-human teleop, each on
its own Zenoh session in this process, on a free loopback port; the learner's MCAP record is what is compared.
"""

from __future__ import annotations

import subprocess
import threading
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

import pvp4real.actor.drivers  # noqa: F401 - registers the fake driver
from pvp4real.actor.config import ActorConfig
from pvp4real.actor.driver import make_driver
from pvp4real.actor.loop import Actor
from pvp4real.actor.pace import PaceError, Pacer
from pvp4real.common import topics
from pvp4real.common.config import ConfigError, parse
from pvp4real.common.protocol import DecodeError, Step, Trained, decode, encode
from pvp4real.learner.config import LearnerConfig
from pvp4real.learner.service import LearnerService
from pvp4real.teleop.config import TeleopConfig
from tests.conftest import endpoint, free_port
from tests.system_helpers import (
    CLI,
    drive,
    in_thread,
    interrupt,
    read_json,
    recorded_steps,
    simulated_teleop,
    start,
    wait_for,
)

TASK = "follow"
UTD = 2.0
TICKS_SAME = 120


def paced_run(tmp_path: Path, sessions: Any, ticks: int, seed: int = 0,
              speedup: float = 50.0) -> tuple[LearnerService, Actor, dict]:
    """Learner, simulated human and actor, all paced, for `ticks` ticks; returns them once all is closed."""
    hub = endpoint(free_port())
    run_dir = tmp_path / "run"
    lcfg = LearnerConfig(task=TASK, listen=[hub], batch_size=8, utd=UTD, run_dir=str(run_dir), paced=True,
                         checkpoint_every_steps=10_000, device="cpu", seed=seed)
    service = LearnerService(lcfg, sessions(listen=[hub]), run_dir)
    learner_stop = threading.Event()
    learner = in_thread(service.run, learner_stop)
    actor, report = paced_robot(tmp_path, sessions, hub, ticks, seed, speedup)
    wait_for(lambda: service.ingest.stats.steps >= actor.stats.steps, 60, "the learner to receive every Step")
    learner_stop.set()
    learner.join(60)
    service.close()
    return service, actor, report


def paced_robot(tmp_path: Path, sessions: Any, hub: str, ticks: int, seed: int, speedup: float) -> tuple[Actor, dict]:
    """The simulated human and the paced actor (in this process) for `ticks` ticks, against the learner at `hub`."""
    acfg = ActorConfig(task=TASK, speedup=speedup, max_steps=ticks, wait_learner_s=30, paced=True, seed=seed,
                       spool_dir=str(tmp_path / "spool"), connect=[hub])
    with simulated_teleop(sessions, hub):
        return drive(acfg, sessions(connect=[hub]))


def paced_learner_process(tmp_path: Path, sessions: Any, ticks: int, speedup: float) -> tuple[dict, dict, Path]:
    """As `paced_run`, with the learner a real `pvp4real learner --paced` process: its torch generator is its
    own, as in the demo (in one process, the actor's network building would draw from the learner's)."""
    hub, run_dir = endpoint(free_port()), tmp_path / "run"
    tmp_path.mkdir(parents=True, exist_ok=True)
    learner = start(["learner", "--task", TASK, "--listen", hub, "--run-dir", str(run_dir), "--batch-size", "8",
                     "--utd", str(UTD), "--paced", "--device", "cpu", "--checkpoint-every-steps", "10000"],
                    tmp_path / "learner.log")
    try:
        actor, report = paced_robot(tmp_path, sessions, hub, ticks, 0, speedup)
        wait_for(lambda: read_json(run_dir / "stats.json").get("steps", 0) >= actor.stats.steps, 60,
                 "the learner to receive every Step")
    finally:
        assert interrupt(learner) == 0, (tmp_path / "learner.log").read_text()[-3000:]
    return report, read_json(run_dir / "stats.json"), run_dir


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_paced_robot_never_runs_ahead_of_training_and_waits_for_the_human(tmp_path: Path, sessions: Any) -> None:
    service, actor, report = paced_run(tmp_path, sessions, ticks=80)
    pace = report["pace"]
    assert report["paced"] and report["ticks"] == 80
    assert len(pace["lag"]) == 80  # one record per tick: (newest Step sent, the mark it went on with)
    # pace_lag = 1: no tick while a Step sent (or the transition it completes) was untrained
    assert all(mark >= sent for sent, mark in pace["lag"]), pace["lag"]
    assert [sent for sent, _ in pace["lag"]] == sorted(sent for sent, _ in pace["lag"])
    assert pace["lag"][-1][0] > 50  # Steps went out (the bound held while they did)
    assert pace["human_seen"] and pace["human_late"] == 0  # every SimState was answered before the world stepped
    s = service.report()
    assert s["transitions"] == s["fed"] > 0 and s["updates"] == int(UTD * s["fed"])  # exactly utd x transitions
    assert s["trained_marks"]["robot0"] == actor.stats.steps  # the last Steps trained too (after the actor ended)
    assert report["speedup_achieved"] is not None and report["speedup_achieved"] > 0


@pytest.mark.slow
@pytest.mark.timeout(400)
def test_same_seed_gives_the_same_run_whatever_the_timing(tmp_path: Path, sessions: Any) -> None:
    runs, detail = [], []
    for i, speedup in enumerate((50.0, 20.0)):  # another clock, another timing: the same learning
        report, learned, run_dir = paced_learner_process(tmp_path / f"run{i}", sessions, TICKS_SAME, speedup)
        steps = recorded_steps(run_dir)
        runs.append(([(s.episode.rsplit("-", 1)[-1], s.index, s.intervened, s.a_n.tobytes()) for s in steps],
                     report["pace"]["human_late"], learned["updates"]))
        detail.append((steps, {k: report[k] for k in ("stops", "base_timeouts", "engages", "nan_actions")}))
    (first, late0, updates0), (second, late1, updates1) = runs
    assert late0 == late1 == 0 and updates0 == updates1
    diverged = next((i for i, (a, b) in enumerate(zip(first, second, strict=False)) if a != b), None)
    assert diverged is None, f"the runs differ from Step {diverged}: {_divergence(detail, diverged)}"
    assert len(first) == len(second) > TICKS_SAME // 2
    assert any(intervened for _, _, intervened, _ in first)  # the simulated human took part


def _divergence(detail: list, at: int) -> str:
    """What each run did around the first Step where they differ (for the failure message)."""
    lines = []
    for steps, counters in detail:
        lines.append(f"run: {counters}")
        for s in steps[max(at - 2, 0):at + 2]:
            lines.append(f"  seq {s.seq} {s.episode[-5:]}/{s.index} done={s.done} I={s.intervened} a_n={s.a_n} "
                         f"a_h={s.a_h} box={s.box} weights#{s.weights_version & 0xFFFFFF}")
    return "\n".join(lines)


@pytest.mark.slow
def test_paced_needs_the_fake_robot() -> None:
    with pytest.raises(ConfigError, match="paced: only the fake robot can wait for the learner, not --driver ros2"):
        parse(ActorConfig, ["--paced", "--driver", "ros2"])
    done = subprocess.run([*CLI, "actor", "--paced", "--driver", "ros2"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "paced: only the fake robot" in lines[0], done.stderr


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_a_paced_robot_without_a_learner_ends_with_a_clear_error(tmp_path: Path, sessions: Any) -> None:
    hub = endpoint(free_port())
    acfg = ActorConfig(task=TASK, paced=True, max_steps=10, listen=[hub], spool_dir=str(tmp_path / "spool"),
                       unattended=True)
    session = sessions(listen=[hub])
    driver = make_driver(acfg, session)
    driver.connect()
    actor = Actor(acfg, session, driver)
    try:
        with pytest.raises(PaceError, match="learner for policy 'default' is gone"):
            actor.run(threading.Event())
    finally:
        actor.close()
        driver.close()
    assert actor.stats.ticks == 0 and np.isfinite(actor.pacer.stats.wait_learner_s)


# ---------------------------------------------------------------------------------------------- unit parts
def test_trained_round_trips_and_a_hostile_one_is_refused() -> None:
    mark = Trained(robot="r0", t=1.5, seq=41, version=(3 << 24) + 9, updates=82)
    assert decode(encode(mark), Trained) == mark
    raw = msgpack.unpackb(encode(mark))
    hostile = [b"\x00" * 2048, msgpack.packb({**raw, "robot": "x" * 1000}), msgpack.packb({**raw, "seq": "41"}),
               msgpack.packb({**raw, "extra": 1}), msgpack.packb({k: v for k, v in raw.items() if k != "version"}),
               msgpack.packb({**raw, "k": "Takeover"}), msgpack.packb({**raw, "updates": 1.5})]
    for data in hostile:
        with pytest.raises(DecodeError):
            decode(data, Trained)


def _box_step(seq: int, episode: str, index: int, done: bool = False) -> Step:
    return Step(robot="r0", t=float(seq), seq=seq, episode=episode, index=index,
                a_n=np.array([0.1 * index, 0.0], np.float32), done=done, terminal_reason="lost" if done else "",
                box=np.array([0.5, 0.5, 0.1, 0.3, 1.0], np.float32))


@pytest.mark.slow
def test_the_trained_seq_counts_a_step_once_its_transition_and_its_updates_are_done(tmp_path: Path,
                                                                                    sessions: Any) -> None:
    """Hand-built Steps through the learner's own ingest and paced training (no threads): episode a, 0-2 and a
    terminal Step; episode b, 0-1, a gap (periods 2-4 stopped), 5-6 (no transition: the stack is cut)."""
    cfg = LearnerConfig(task=TASK, batch_size=4, utd=UTD, run_dir=str(tmp_path / "run"), paced=True,
                        device="cpu", checkpoint_every_steps=10_000)
    service = LearnerService(cfg, sessions(), tmp_path / "run")
    try:
        service.publisher.queue()  # as run() does: the first version
        plan = [("a", 0, False, 0), ("a", 1, False, 1), ("a", 2, False, 1), ("a", 3, True, 1),
                ("b", 0, False, 0), ("b", 1, False, 1), ("b", 5, False, 0), ("b", 6, False, 0)]
        marks = []
        for seq, (episode, index, done, builds) in enumerate(plan, start=1):
            fed = service.fed
            service.intake.take("r0", topics.step("r0"), encode(_box_step(seq, episode, index, done)), 0.0)
            assert service.made - fed == builds
            assert service.schedule.marks.snapshot().get("r0", 0) == seq - 1  # not before its updates are made
            for _ in range(3):  # feed one, make its updates, then (idle) publish
                service._train_once()
            assert service.updates == int(UTD * service.fed)
            mark = service.publisher.take_queued_marks()["r0"]
            assert mark.seq == seq and mark.updates == service.updates
            assert mark.version == service.publisher.queued_version
            marks.append(mark)
        assert [m.seq for m in marks] == list(range(1, len(plan) + 1))
        assert service.fed == sum(p[3] for p in plan) == 4
        versions = [m.version for m in marks]
        assert versions == sorted(versions) and versions[0] < versions[-1]  # new weights when updates were made
    finally:
        service.close()


def test_an_actor_keeps_only_marks_of_its_own_robot(sessions: Any) -> None:
    from pvp4real.actor.inbox import BadMessages

    cfg = ActorConfig(paced=True)
    pacer = Pacer(cfg, sessions(), lambda: True, BadMessages())
    try:
        pacer._take(encode(Trained(robot="robot9", seq=50, version=5)))
        pacer._take(b"\x81\xa1k\xa7Trained")
        assert pacer.mark is None and pacer.bad.counts["trained"] == 2
        pacer._take(encode(Trained(robot="robot0", seq=3, version=5, updates=6)))
        assert not pacer.learner_ready(4, 5) and pacer.learner_ready(3, 5) and not pacer.learner_ready(3, 4)
        pacer._take(encode(Trained(robot="robot0", seq=2, version=4, updates=4)))  # an older one, late
        assert pacer.mark.seq == 3
        pacer._take(encode(Trained(robot="robot0", seq=900, version=6, updates=9)))  # of an earlier boot
        assert not pacer.learner_ready(4, 6)  # never taken as "all of this boot's Steps trained" ...
        assert pacer.learner_ready(0, 6)  # ... but the first tick (no Step sent yet) need not wait for anything
    finally:
        pacer.close()


def test_the_simulated_human_answers_a_simstate_once_and_a_repeat_only_keeps_it_heard(sessions: Any) -> None:
    from pvp4real.common.protocol import SimState
    from pvp4real.common.transport import SIM_STATE, declare_publisher
    from pvp4real.teleop.simulated import SimulatedHumanDevice

    hub = endpoint(free_port())
    robot_session = sessions(listen=[hub])
    device = SimulatedHumanDevice(TeleopConfig(device="simulated", robot="robot0"), sessions(connect=[hub]))
    device.connect()
    publisher = declare_publisher(robot_session, topics.sim_state("robot0"), SIM_STATE)
    try:
        assert device.poll(0.0).sim_seq == 0  # a simulated human that has answered nothing yet
        far_off = np.array([-1.0, 1.0], np.float32)  # a_n far from the expert's action: it takes over

        def state(seq: int) -> bytes:
            return encode(SimState(robot="robot0", t=1.0, seq=seq, task=TASK, episode="e", index=seq,
                                   pose=np.zeros(3), twist=np.zeros(2), a_n=far_off,
                                   expert_action=np.array([0.8, 0.0], np.float32), obstacles=np.zeros((0, 3)),
                                   people=np.zeros((0, 4))))

        def heard(seq: int, decisions: int) -> Any:
            def answered() -> Any:
                publisher.put(state(seq))  # again until heard: the subscription may still be on its way
                s = device.poll(0.05)
                return s.sim_seq == seq and s
            s = wait_for(answered, 30, f"the answer to SimState {seq}")
            assert device.decisions == decisions  # the repeats were not decided on again
            return s

        first = heard(5, 1)
        assert first.engaged and first.connected
        before = device._last_at
        publisher.put(state(5))  # the paused robot repeats its last SimState
        wait_for(lambda: device.poll(0.05) and device._last_at > before, 30, "the repeat to be heard")
        assert device.decisions == 1 and device.poll(0.0).sim_seq == 5  # heard, not decided again
        assert heard(6, 2).engaged
    finally:
        publisher.undeclare()
        device.close()


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_a_paced_robot_with_a_learner_that_sends_no_marks_ends_with_a_clear_error(tmp_path: Path,
                                                                                  sessions: Any) -> None:
    hub = endpoint(free_port())
    run_dir = tmp_path / "run"
    lcfg = LearnerConfig(task=TASK, listen=[hub], batch_size=8, run_dir=str(run_dir), device="cpu")  # not paced
    service = LearnerService(lcfg, sessions(listen=[hub]), run_dir)
    learner_stop = threading.Event()
    learner = in_thread(service.run, learner_stop)
    acfg = ActorConfig(task=TASK, paced=True, max_steps=50, speedup=50, wait_learner_s=30, pace_timeout_s=1.0,
                       connect=[hub], spool_dir=str(tmp_path / "spool"), unattended=True)
    session = sessions(connect=[hub])
    driver = make_driver(acfg, session)
    driver.connect()
    actor = Actor(acfg, session, driver)
    try:
        with pytest.raises(PaceError, match=r"no Trained mark for Step \d+ .* started with --paced"):
            actor.run(threading.Event())
    finally:
        actor.close()
        driver.close()
        learner_stop.set()
        learner.join(60)
        service.close()
    lag = actor.report()["pace"]["lag"]
    assert actor.stats.ticks == len(lag) >= 2 and actor.periods.seq >= 1  # it ticked until a Step needed training
    assert all(sent == 0 and mark == 0 for sent, mark in lag)  # ... and never once one did
