"""The CLI of the ecosystem (grouped typed --help, --version, endpoints, --print-config)."""

from __future__ import annotations

import subprocess
from importlib.metadata import entry_points, version
from pathlib import Path

import pytest

from pvp4real.actor.config import ActorConfig
from pvp4real.common import cli
from pvp4real.common import config as c
from pvp4real.learner.config import LearnerConfig
from pvp4real.teleop.config import TeleopConfig
from tests.system_helpers import CLI


def run(argv: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run(CLI + argv, capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)


@pytest.mark.slow
def test_top_level_help_lists_each_subcommand_with_one_line() -> None:
    proc = run(["--help"])
    assert proc.returncode == 0
    lines = proc.stdout.splitlines()
    for ep in entry_points(group=cli.COMMANDS):
        row = next((line for line in lines if line.split()[:1] == [ep.name]), None)
        assert row is not None and len(row.split()) > 3, f"{ep.name} has no one-line summary:\n{proc.stdout}"
    assert "--version" in proc.stdout


@pytest.mark.slow
def test_version() -> None:
    proc = run(["--version"])
    assert proc.returncode == 0 and proc.stdout.strip() == f"pvp4real {version('pvp4real')}"


def test_no_command_is_usage_on_stderr_and_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main([]) == 2
    assert "commands:" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.parametrize(
    ("command", "expected"),
    [
        ("actor", ["actor options:", "network (Zenoh):", "[camera]", "[ros2]", "[go2]", "--driver {fake,ros2,go2}",
                   "--task {nav,follow}", "--rate-hz FLOAT", "--connect ENDPOINT[,ENDPOINT]", "repeatable",
                   "(default: robot0)", "--print-config"]),
        ("learner", ["learner options:", "network (Zenoh):", "--variant {pvp4real,pvp,bc}",
                     "auto, cpu, cuda", "--batch-size INT", "(default: 0)", "--cnn {auto,separate,shared}",
                     "--utd FLOAT --paced: exactly this many updates per transition", "--utd-max FLOAT free-running: "
                     "train continuously"]),
        ("teleop", ["teleop options:", "[gamepad]", "[joystick]", "[keyboard]",
                    "--device {gamepad,joystick,keyboard,simulated}", "(default: keyboard)"]),
        ("eval", ["--embodiment {coco,go2}", "(default: coco)", "(default: 20)", "policy.weights"]),
        ("sim-render", ["--task {nav,follow}", "(default: coco)", "sudden_stop"]),
        ("demo", ["--steps INT", "(default: 2000)", "--utd FLOAT learner updates per transition: exactly this "
                  "many when paced"]),
        ("bench learning", ["--utd TEXT updates per env step, as the paced learner's --utd", "(default: auto)"]),
    ],
)
def test_subcommand_help_is_grouped_with_types_choices_and_defaults(command: str, expected: list[str]) -> None:
    proc = run([*command.split(), "--help"])
    assert proc.returncode == 0, proc.stderr
    text = " ".join(proc.stdout.split())  # argparse wraps lines: compare the words
    for fragment in expected:
        assert " ".join(fragment.split()) in text, f"{fragment!r} missing from `{command} --help`"


def test_endpoints_repeat_and_take_commas_in_every_process() -> None:
    argv = ["--connect", "tcp/127.0.0.1:7447", "--connect", "tls/127.0.0.1:7448,tcp/[::1]:7447"]
    for cls in (ActorConfig, LearnerConfig, TeleopConfig):
        cfg = c.parse(cls, argv)
        assert cfg.connect == ["tcp/127.0.0.1:7447", "tls/127.0.0.1:7448", "tcp/[::1]:7447"]
    assert c.parse(ActorConfig, ["--ros2.connect", "tcp/127.0.0.1:7447", "--ros2.connect", "tcp/127.0.0.1:7448"]
                   ).ros2.connect == ["tcp/127.0.0.1:7447", "tcp/127.0.0.1:7448"]


@pytest.mark.slow
def test_print_config_is_the_resolved_toml_and_loads_back(tmp_path: Path) -> None:
    toml = tmp_path / "robot.toml"
    toml.write_text('robot = "coco1"\ndriver = "ros2"\n[ros2]\nnamespace = "r1"\n')
    proc = run(["actor", "--config", str(toml), "--rate-hz", "2.5", "--connect", "tcp/127.0.0.1:7447",
                "--print-config"])
    assert proc.returncode == 0, proc.stderr
    printed = tmp_path / "printed.toml"
    printed.write_text(proc.stdout)
    cfg = c.parse(ActorConfig, ["--config", str(printed)])
    assert (cfg.robot, cfg.driver, cfg.ros2.namespace, cfg.rate_hz, cfg.connect) == (
        "coco1", "ros2", "r1", 2.5, ["tcp/127.0.0.1:7447"])
    assert cfg == c.parse(ActorConfig, ["--config", str(toml), "--rate-hz", "2.5", "--connect", "tcp/127.0.0.1:7447"])


def test_errors_name_the_flag_typed_or_the_toml_key_and_file(tmp_path: Path) -> None:
    with pytest.raises(c.ConfigError, match=r"^--camera\.detect-width: must be >= 64, got 10$"):
        c.parse(ActorConfig, ["--camera.detect-width", "10"])
    toml = tmp_path / "robot.toml"
    toml.write_text("[camera]\ndetect_width = 10\n")
    with pytest.raises(c.ConfigError, match=r"robot\.toml: camera\.detect_width: must be >= 64"):
        c.parse(ActorConfig, ["--config", str(toml)])
    with pytest.raises(c.ConfigError, match=r"^--connect\[1\]: 'bogus' is not a Zenoh endpoint"):
        c.parse(TeleopConfig, ["--connect", "tcp/127.0.0.1:7447,bogus"])


def test_settings_are_not_dropped_silently(tmp_path: Path) -> None:
    with pytest.raises(c.ConfigError, match="--run-dir"):
        c.parse(LearnerConfig, ["--resume"])
    assert c.parse(LearnerConfig, ["--resume", "--run-dir", str(tmp_path)]).resume  # a fresh folder: allowed
    with pytest.raises(c.ConfigError, match="--max-steps: must be >= 0"):
        c.parse(ActorConfig, ["--max-steps", "-3"])
    assert c.resolve_device("cpu") == "cpu" and c.resolve_device("auto") in ("cpu", "cuda")


@pytest.mark.slow
def test_a_bad_flag_is_one_line_not_the_whole_usage() -> None:
    proc = run(["learner", "--bach-size", "8"])
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.strip().count("\n") == 0 and "did you mean --batch-size?" in proc.stderr



def _saved_follow_policy(folder: Path, meta: bool) -> Path:
    """A run folder as the learner leaves it: policy.weights (and checkpoint.json naming the task)."""
    import json

    from pvp4real.actor.weights import initial_spec
    from pvp4real.common import policy_net
    from pvp4real.common.protocol import Weights, encode
    from pvp4real.learner import checkpoint

    spec = initial_spec("follow")
    params = {k: v.numpy().copy() for k, v in policy_net.build_policy(spec).state_dict().items()}
    folder.mkdir()
    msg = Weights(policy="default", version=3, spec=spec, spec_hash=policy_net.spec_hash(spec), params=params)
    checkpoint.write_bytes_atomic(folder / checkpoint.POLICY, encode(msg))
    if meta:
        (folder / checkpoint.META).write_text(json.dumps({"task": "follow", "transitions": 12}))
    return folder


def test_eval_takes_the_run_folder_or_policy_weights_and_its_task(tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    from pvp4real.learner import evaluate as eval_cli

    run = _saved_follow_policy(tmp_path / "run", meta=True)
    bare = _saved_follow_policy(tmp_path / "bare", meta=False)  # no checkpoint.json: the input shape tells
    for policy in (run, run / "policy.weights", bare / "policy.weights"):
        capsys.readouterr()
        assert eval_cli.cli(["--policy", str(policy), "--trials", "1", "--subtasks", "straight,left_curve"]) == 0
        out = capsys.readouterr().out
        assert out.splitlines()[0].startswith("follow / coco / policy ")
        header, straight, left = out.splitlines()[1:4]
        assert header.split()[:3] == ["sub-task", "success", "paper"]
        assert straight.split()[0] == "straight" and straight.split()[2] == "1.00"  # the paper's PVP4Real figure
        assert left.split()[0] == "left_curve" and left.split()[2] == "0.80"
    assert eval_cli.cli(["--policy", str(run), "--task", "nav", "--trials", "1"]) == 2
    assert "trained for task 'follow'" in capsys.readouterr().err


@pytest.mark.slow
def test_bench_help_lists_each_benchmark_and_each_shows_defaults() -> None:
    proc = run(["bench", "--help"])
    assert proc.returncode == 0
    for ep in entry_points(group=cli.BENCHMARKS):
        row = next(line for line in proc.stdout.splitlines() if line.split()[:1] == [ep.name])
        assert "`" not in row.split(None, 1)[1][:2] and len(row.split()) > 3, row
    sim = run(["bench", "sim", "--help"])
    assert sim.returncode == 0 and "(default: 500)" in sim.stdout
