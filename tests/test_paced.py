"""The paced clock (issue 13): a paced fake robot ticks only as fast as a paced learner trains.

Real parts: the learner service, the actor (its guard a real process) and the simulated-human teleop, each on
its own Zenoh session in this process, on a free loopback port; the learner's MCAP record is what is compared.
"""

from __future__ import annotations

import subprocess
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import pvp4real.actor.drivers  # noqa: F401 - registers the fake driver
from pvp4real.actor.driver import make_driver
from pvp4real.actor.loop import Actor
from pvp4real.actor.pace import PaceError
from pvp4real.common.config import ActorConfig, ConfigError, LearnerConfig, TeleopConfig, parse
from pvp4real.learner.service import LearnerService
from pvp4real.teleop.client import load_devices, run_client
from pvp4real.teleop.device import make_device
from tests.conftest import endpoint, free_port
from tests.system_helpers import CLI, in_thread, recorded_steps, wait_for

TASK = "follow"
UTD = 2.0
TICKS_SAME = 120


def paced_run(tmp_path: Path, sessions: Any, ticks: int, seed: int = 0,
              speedup: float = 50.0) -> tuple[LearnerService, Actor, dict]:
    """Learner, simulated human and actor, all paced, for `ticks` ticks; returns them once all is closed."""
    hub = endpoint(free_port())
    run_dir = tmp_path / "run"
    lcfg = LearnerConfig(task=TASK, listen=[hub], batch_size=8, utd_max=UTD, run_dir=str(run_dir), paced=True,
                         checkpoint_every_steps=10_000, device="cpu", seed=seed)
    service = LearnerService(lcfg, sessions(listen=[hub]), run_dir)
    learner_stop = threading.Event()
    learner = in_thread(service.run, learner_stop)
    load_devices()
    tcfg = TeleopConfig(device="simulated", robot="robot0")
    teleop_session = sessions(connect=[hub])
    teleop_stop = threading.Event()
    teleop = in_thread(run_client, tcfg, teleop_session, make_device(tcfg, teleop_session), teleop_stop)
    acfg = ActorConfig(task=TASK, speedup=speedup, max_steps=ticks, wait_learner_s=30, paced=True, seed=seed,
                       spool_dir=str(tmp_path / "spool"), connect=[hub])
    actor_session = sessions(connect=[hub])
    driver = make_driver(acfg, actor_session)
    driver.connect()
    actor = Actor(acfg, actor_session, driver)
    try:
        actor.run(threading.Event())
        report = actor.report()
    finally:
        actor.close()
        driver.close()
    teleop_stop.set()
    teleop.join(10)
    wait_for(lambda: service.ingest.stats.steps >= actor.stats.steps, 60, "the learner to receive every Step")
    learner_stop.set()
    learner.join(60)
    service.close()
    return service, actor, report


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
    runs = []
    for i, speedup in enumerate((50.0, 20.0)):  # another clock, another timing: the same learning
        service, _, report = paced_run(tmp_path / f"run{i}", sessions, ticks=TICKS_SAME, speedup=speedup)
        steps = recorded_steps(tmp_path / f"run{i}" / "run")
        runs.append(([(s.episode.rsplit("-", 1)[-1], s.index, s.intervened, s.a_n.tobytes()) for s in steps],
                     report["pace"]["human_late"], service.updates))
    (first, late0, updates0), (second, late1, updates1) = runs
    assert late0 == late1 == 0 and updates0 == updates1
    diverged = next((i for i, (a, b) in enumerate(zip(first, second, strict=False)) if a != b), None)
    assert diverged is None, f"the runs differ from Step {diverged}: {first[diverged]} vs {second[diverged]}"
    assert len(first) == len(second) > TICKS_SAME // 2
    assert any(intervened for _, _, intervened, _ in first)  # the simulated human took part


def test_paced_needs_the_fake_robot() -> None:
    with pytest.raises(ConfigError, match="paced: only the fake robot can wait for the learner, not --driver ros2"):
        parse(ActorConfig, ["--paced", "--driver", "ros2"])
    done = subprocess.run([*CLI, "actor", "--paced", "--driver", "ros2"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "paced: only the fake robot" in lines[0], done.stderr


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
