"""Every failure a user can cause is one line naming the thing and the fix, exit code 2.

Each case runs the real `pvp4real` subcommand as a subprocess; a traceback, a second line or another exit
code fails it. The network cases use real sockets and a real Zenoh peer on 127.0.0.1.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from tests.conftest import endpoint, free_port
from tests.system_helpers import CLI, interrupt, start, wait_for

pytestmark = pytest.mark.slow
RUN_S = 120.0  # a subcommand that should fail at once; generous for a loaded 2-core box


def run_cli(argv: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run(CLI + argv, capture_output=True, text=True, timeout=RUN_S, stdin=subprocess.DEVNULL,
                          env={**os.environ, "PYTHONUNBUFFERED": "1"})


def assert_one_line_error(argv: list[str], *expected: str) -> str:
    proc = run_cli(argv)
    output = proc.stdout + proc.stderr
    lines = [line for line in output.splitlines() if line.strip()]
    assert "Traceback" not in output, output
    assert proc.returncode == 2, f"exit {proc.returncode}: {output}"
    assert len(lines) == 1, f"{len(lines)} lines instead of one:\n{output}"
    assert lines[0].startswith(f"pvp4real {argv[0]}") or lines[0].startswith("pvp4real:"), lines[0]
    for text in expected:
        assert text in lines[0], f"{text!r} not in: {lines[0]}"
    return lines[0]


@pytest.fixture
def busy_port() -> Iterator[int]:
    """A port some other program listens on (a plain TCP socket)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield s.getsockname()[1]


@pytest.fixture
def zenoh_tcp_peer(sessions: Callable[..., zenoh.Session]) -> int:
    """A real Zenoh peer listening on plain tcp/ (for the tcp/tls mismatch)."""
    port = free_port()
    sessions(listen=[endpoint(port)])
    return port


# (argv, expected fragments): `{tmp}` is the test's folder; the fixtures' ports are filled in below.
CASES: dict[str, tuple[list[str], tuple[str, ...]]] = {
    "nothing listening (client)": (["actor", "--mode", "client", "--connect", "tcp/127.0.0.1:{free}"],
                                   ("cannot connect to tcp/127.0.0.1:{free}", "start the router or learner")),
    "garbage endpoint": (["actor", "--connect", "laptop:7447"], ("--connect", "not a Zenoh endpoint", "tcp/")),
    "endpoint without a port": (["teleop", "--connect", "tcp/127.0.0.1"], ("--connect", "HOST:PORT")),
    "bad --zenoh-config": (["actor", "--zenoh-config", "{tmp}/bad.json5"], ("--zenoh-config", "not a valid Zenoh")),
    "missing --zenoh-config": (["learner", "--zenoh-config", "{tmp}/none.json5"], ("no such file", "none.json5")),
    "tls to a tcp listener": (["actor", "--mode", "client", "--connect", "tls/127.0.0.1:{zenoh}"],
                              ("cannot connect to tls/127.0.0.1:{zenoh}", "tcp/ or tls/")),
    "port in use": (["actor", "--listen", "tcp/127.0.0.1:{busy}"], ("cannot listen on", "in use", "--listen")),
    "file named inside a TOML": (["actor", "--config", "{tmp}/robot.toml"],
                                 ("robot.toml: zenoh_config", "no such file", "missing.json5", "--zenoh-config")),
    "missing --config": (["teleop", "--config", "{tmp}/nope.toml"], ("--config", "no such file")),
    "learner --device tpu": (["learner", "--device", "tpu"], ("--device", "'tpu'", "auto, cpu, cuda")),
    "learner --utd without --paced": (["learner", "--utd", "2"], ("--utd", "add --paced", "--utd-max")),
    "bench learning --utd 0": (["bench", "learning", "--utd", "0"], ("--utd", "'auto' or 'continuous'", "'0'")),
    "eval a zip that is no model": (["eval", "--policy", "{tmp}/policy.zip"], ("--policy", "not a stable-baselines3")),
    "eval a folder with no policy": (["eval", "--policy", "{tmp}/nav-run"], ("--policy", "neither policy.weights")),
    "eval a built-in without task": (["eval", "--policy", "straight"], ("--task",)),
    "sim-render --scenario bogus": (["sim-render", "--task", "nav", "--scenario", "bogus", "--out", "{tmp}/x.png"],
                                    ("--scenario bogus", "static")),
    "robot id with a space (actor)": (["actor", "--robot", "coco 1"], ("--robot", "'coco 1'", "spaces")),
    "robot id with a space (teleop)": (["teleop", "--robot", "coco 1"], ("--robot", "spaces")),
    "resume without a run folder": (["learner", "--resume"], ("--resume", "--run-dir")),
    "resume a run of another task": (["learner", "--resume", "--run-dir", "{tmp}/nav-run", "--task", "follow"],
                                     ("task 'nav'", "--task nav")),
    "negative --max-steps": (["actor", "--max-steps", "-3"], ("--max-steps", ">= 0", "-3")),
    "unknown flag": (["actor", "--robto", "r0"], ("--robto", "did you mean --robot?", "--help")),
    "unknown device": (["teleop", "--device", "wand"], ("--device", "keyboard")),
    "unknown command": (["actr"], ("unknown command 'actr'", "actor")),
    "unknown benchmark": (["bench", "nosuch"], ("unknown command 'nosuch'",)),
    "demo: negative steps": (["demo", "--steps", "-5"], ("--steps", "at least 10")),
    "demo --device tpu": (["demo", "--device", "tpu"], ("--device", "'tpu'")),
    "router: port in use": (["router", "--listen", "tcp/127.0.0.1:{busy}"], ("cannot listen on", "in use")),
    "router: garbage endpoint": (["router", "--listen", "laptop:7447"], ("'laptop:7447' is not a Zenoh endpoint",)),
    "router: missing config": (["router", "--config", "{tmp}/none.json5"], ("no such config file",)),
    "actor: missing --weights": (["actor", "--weights", "{tmp}/none.weights"], ("--weights", "no such file")),
    "actor: corrupt --weights": (["actor", "--weights", "{tmp}/bad.weights"], ("--weights", "not a policy.weights")),
    "actor: --weights of another task": (["actor", "--task", "nav", "--weights", "{tmp}/follow.weights"],
                                         ("--weights", "task follow", "--task follow")),
    "actor: --weights of another shape": (["actor", "--weights", "{tmp}/wide.weights"], ("--weights", "refused")),
    "actor: --weights an SB3 zip": (["actor", "--weights", "{tmp}/policy.zip"], ("--weights", "policy.weights")),
    "actor: --frozen without --weights": (["actor", "--frozen"], ("--frozen", "--weights")),
    "eval --live without a pad": (["eval", "--live", "--robot", "r0", "--device", "joystick", "--joystick.path",
                                   "{tmp}/js9"], ("no teleop pad", "js9")),
    "eval --live, a sub-task of another task": (["eval", "--live", "--task", "nav", "--subtasks", "left_curve"],
                                                ("--subtasks", "'left_curve'", "nav")),
}


def _write_weights_files(tmp: Path) -> None:
    """A corrupt policy file, a valid follow policy, and one whose input has a shape no task gives."""
    from pvp4real.common import policy_net
    from pvp4real.common.protocol import Weights, encode

    (tmp / "bad.weights").write_bytes(b"\x93 not msgpack of a policy")
    for name, spec in (("follow", policy_net.mlp_spec(25)), ("wide", policy_net.mlp_spec(30))):
        params = {k: v.numpy().copy() for k, v in policy_net.build_policy(spec).state_dict().items()}
        msg = Weights(policy="default", version=1, spec=spec, spec_hash=policy_net.spec_hash(spec), params=params)
        (tmp / f"{name}.weights").write_bytes(encode(msg))


def _fill(text: str, values: dict[str, object]) -> str:
    for key, value in values.items():
        text = text.replace("{" + key + "}", str(value))
    return text


@pytest.mark.parametrize("case", list(CASES))
def test_user_error_is_one_line_exit_2(case: str, tmp_path: Path, request: pytest.FixtureRequest) -> None:
    argv, expected = CASES[case]
    values: dict[str, object] = {"tmp": tmp_path, "free": free_port()}
    if any("{busy}" in a for a in argv):
        values["busy"] = request.getfixturevalue("busy_port")
    if any("{zenoh}" in a for a in argv):
        values["zenoh"] = request.getfixturevalue("zenoh_tcp_peer")
    (tmp_path / "bad.json5").write_text("{ mode: 'peer', listen: \n")
    (tmp_path / "robot.toml").write_text(f'driver = "fake"\nzenoh_config = "{tmp_path}/missing.json5"\n')
    (tmp_path / "policy.zip").write_bytes(b"PK\x03\x04 this is not a model")
    (tmp_path / "nav-run").mkdir()
    (tmp_path / "nav-run" / "checkpoint.json").write_text(json.dumps({"task": "nav", "transitions": 10}))
    if any(".weights" in a for a in argv):
        _write_weights_files(tmp_path)
    assert_one_line_error([_fill(a, values) for a in argv], *(_fill(e, values) for e in expected))


def test_cuda_on_a_machine_without_one_is_refused() -> None:
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    assert_one_line_error(["learner", "--device", "cuda"], "--device", "'cuda'", "--device cpu")


def test_peer_actor_warns_while_nothing_listens_and_goes_on(tmp_path: Path,
                                                            sessions: Callable[..., zenoh.Session]) -> None:
    """A robot may boot before the laptop: the actor drives on, says nobody is there, and links up later."""
    port = free_port()
    log = tmp_path / "actor.log"
    proc = start(["actor", "--connect", endpoint(port), "--speedup", "4"], log)
    try:
        wait_for(lambda: "nothing reachable at " + endpoint(port) in log.read_text(), RUN_S, "the warning")
        assert proc.poll() is None, log.read_text()
        sessions(listen=[endpoint(port)])  # the laptop comes up
        wait_for(lambda: "connected: 1 Zenoh peer" in log.read_text(), RUN_S, "the link to come up")
    finally:
        code = interrupt(proc)
    assert code == 0 and "Traceback" not in log.read_text(), log.read_text()
