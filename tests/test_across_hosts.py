"""Every documented topology with each robot on a host of its own: a network namespace with a private
/dev/shm, joined to the laptop (this namespace) by a veth pair the test makes and removes (bench/netns.py).

(a) the README's quick trial: the learner listens on the laptop's address, actor and teleop connect to it as
clients, --insecure; (b) deploy/fleet.py's router with TLS, mTLS, passwords and access control, every device a
client; (c) a fleet of two robots, each in its own namespace, behind that router. Each asserts on what the
processes report: the actor's stats (takeovers from the teleop applied, weights taken, spool empty), the
learner's per-robot counts, and the teleop's record of the actor's Status.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from pvp4real.bench.netns import LaptopAndRobots, RobotHost, why_unavailable
from pvp4real.common.recording import read_records
from tests.system_helpers import CLI, interrupt, read_json, start, wait_for

STEPS = 120  # per robot, at speedup 2: 12 s of driving
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def hosts() -> Iterator[LaptopAndRobots]:
    why = why_unavailable()
    if why:
        pytest.skip(f"cannot make network namespaces: {why}")
    made = LaptopAndRobots()
    try:
        yield made
    finally:
        made.close()


def start_in(host: RobotHost, argv: list[str], log: Path) -> subprocess.Popen:
    with open(log, "wb") as out:
        return subprocess.Popen(host.command([*CLI, *argv]), stdout=out, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, env={**os.environ, "PYTHONUNBUFFERED": "1"})


def actor_argv(robot: str, net: list[str], tmp: Path) -> list[str]:
    return ["actor", "--task", "follow", "--robot", robot, "--driver", "fake", *net, "--speedup", "2",
            "--max-steps", str(STEPS), "--wait-learner-s", "90", "--stats-file", str(tmp / f"{robot}.json"),
            "--spool-dir", str(tmp / f"spool-{robot}")]


def run_topology(tmp: Path, robots: list[RobotHost], laptop_net: dict[str, list[str]],
                 robot_net: dict[str, list[str]], router: list[str] | None = None) -> None:
    """Router (if any), learner and one teleop per robot on the laptop, each actor in its namespace; waits for
    every actor's STEPS, then stops the rest and checks what each reported."""
    procs: dict[str, subprocess.Popen] = {}
    ids = [f"r{i}" for i in range(len(robots))]
    try:
        if router:
            procs["router"] = start(["router", *router], tmp / "router.log")
            wait_for(lambda: "listening on" in (tmp / "router.log").read_text(), 60, "the router")
        procs["learner"] = start(["learner", "--task", "follow", *laptop_net["learner"], "--run-dir",
                                  str(tmp / "run"), "--batch-size", "16", "--device", "cpu", "--publish-every-s",
                                  "0.5"], tmp / "learner.log")
        # a client teleop exits if nothing answers yet: without a router, the learner is what it connects to
        wait_for(lambda: "learner: task" in (tmp / "learner.log").read_text(), 120, "the learner")
        for rid, host in zip(ids, robots, strict=True):
            procs[f"teleop-{rid}"] = start(["teleop", "--robot", rid, "--device", "simulated",
                                            *laptop_net["teleop"], "--record", str(tmp / f"teleop-{rid}.mcap")],
                                           tmp / f"teleop-{rid}.log")
            procs[rid] = start_in(host, actor_argv(rid, robot_net[rid], tmp), tmp / f"{rid}.log")
        for rid in ids:
            code = procs[rid].wait(150)
            assert code == 0, (tmp / f"{rid}.log").read_text()[-3000:]
    finally:
        for name in reversed(list(procs)):
            interrupt(procs[name], timeout=60)
    check_reports(tmp, ids)


def check_reports(tmp: Path, ids: list[str]) -> None:
    learner = read_json(tmp / "run" / "stats.json")
    for rid in ids:
        actor = read_json(tmp / f"{rid}.json")
        log = (tmp / f"{rid}.log").read_text()[-3000:]
        assert actor["ticks"] == STEPS and actor["steps"] >= STEPS, log
        assert actor["takeovers_per_teleop"] and actor["engages"] > 0, log  # the teleop's Takeovers drove it
        assert any(c[1] or c[2] for c in actor["driver_commands"]), log  # velocities reached the fake base
        assert actor["weights_accepted"] >= 1 and actor["weights_version"] >= 1, log  # weights crossed the link
        assert actor["spool_pending"] == 0, log  # every Step delivered
        transitions = learner["robots"][rid]["transitions"]
        assert transitions >= STEPS - 10, learner["robots"]  # Steps crossed the link
        statuses = list(read_records([tmp / f"teleop-{rid}.mcap"], schema="Status"))
        assert statuses, (tmp / f"teleop-{rid}.log").read_text()[-2000:]  # the teleop saw its actor


@pytest.mark.slow
@pytest.mark.timeout(280)
def test_the_quick_trial_works_with_the_robot_on_another_host(hosts: LaptopAndRobots, tmp_path: Path) -> None:
    robot = hosts.add_robot()
    hub = f"tcp/{robot.laptop}:7447"
    client = ["--mode", "client", "--connect", hub, "--insecure"]
    run_topology(tmp_path, [robot], {"learner": ["--listen", hub, "--insecure"], "teleop": client},
                 {"r0": client})


def make_fleet(tmp: Path, router_host: str, robots: list[str]) -> Path:
    fleet = tmp / "fleet"
    cmd = [sys.executable, str(REPO / "deploy" / "fleet.py"), "--out", str(fleet), "--in-place", "--router-host",
           router_host, "--port", "7447", *(a for r in robots for a in ("--robot", r))]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    return fleet


def secure_run(tmp: Path, robots: list[RobotHost]) -> None:
    # the laptop's end of the first pair is the router's address; the other robots reach it through their own
    # pair and this namespace (the laptop forwards nothing else: each pair is its own /30)
    hub = f"tls/{robots[0].laptop}:7447"
    ids = [f"r{i}" for i in range(len(robots))]
    fleet = make_fleet(tmp, robots[0].laptop, ids)

    def client(name: str) -> list[str]:
        return ["--zenoh-config", str(fleet / name / "zenoh.json5"), "--mode", "client", "--connect", hub]

    run_topology(tmp, robots, {"learner": client("learner"), "teleop": client("teleop")},
                 {rid: client(rid) for rid in ids},
                 router=["--config", str(fleet / "router" / "zenoh.json5"), "--listen", hub])


@pytest.mark.slow
@pytest.mark.timeout(280)
def test_the_router_with_tls_and_acl_works_with_the_robot_on_another_host(hosts: LaptopAndRobots,
                                                                          tmp_path: Path) -> None:
    secure_run(tmp_path, [hosts.add_robot()])


@pytest.mark.slow
@pytest.mark.timeout(280)
def test_a_fleet_of_two_robots_on_two_hosts_behind_the_router(hosts: LaptopAndRobots, tmp_path: Path) -> None:
    secure_run(tmp_path, [hosts.add_robot(), hosts.add_robot()])
