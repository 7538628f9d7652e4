"""Config dataclasses: TOML, flag overrides, clear errors naming the field."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from pvp4real.actor.config import ActorConfig
from pvp4real.common import config as c
from pvp4real.learner.config import LearnerConfig
from pvp4real.teleop.config import TeleopConfig


def test_defaults_are_documented_and_valid() -> None:
    for cls in (ActorConfig, LearnerConfig, TeleopConfig):
        c.validate(cls())
        for f in dataclasses.fields(cls):
            assert f.metadata.get("doc"), f"{cls.__name__}.{f.name} has no doc"


def test_toml_then_flags_override(tmp_path: Path) -> None:
    toml = tmp_path / "actor.toml"
    toml.write_text('robot = "coco1"\nrate_hz = 10\nmode = "client"\nconnect = ["tcp/10.0.0.2:7447"]\n'
                    'multicast_scouting = true\n')
    cfg = c.parse(ActorConfig, ["--config", str(toml), "--rate-hz", "2.5", "--no-multicast-scouting"])
    assert cfg.robot == "coco1" and cfg.rate_hz == 2.5 and cfg.connect == ["tcp/10.0.0.2:7447"]
    assert cfg.multicast_scouting is False


@pytest.mark.parametrize("cls", [ActorConfig, TeleopConfig])
def test_a_peer_dialling_another_machine_from_loopback_is_refused_naming_client_mode(cls: type) -> None:
    with pytest.raises(c.ConfigError, match="add --mode client") as err:
        c.parse(cls, ["--connect", "tcp/10.0.0.2:7447"])
    assert "\n" not in str(err.value)
    for ok in (["--mode", "client", "--connect", "tcp/10.0.0.2:7447"], ["--connect", "tcp/127.0.0.1:7447"],
               ["--connect", "tcp/10.0.0.2:7447", "--listen", "tcp/0.0.0.0:7448"]):
        assert c.parse(cls, ok).connect


def test_list_flags_take_commas() -> None:
    cfg = c.parse(LearnerConfig, ["--listen", "tcp/0.0.0.0:7447,tcp/[::]:7447"])
    assert cfg.listen == ["tcp/0.0.0.0:7447", "tcp/[::]:7447"]


@pytest.mark.parametrize(
    ("toml", "message"),
    [
        ('rate_hz = "fast"', "rate_hz: expected float"),
        ('multicast_scouting = "True"', "multicast_scouting: expected true or false"),
        ("rate_hz = 1000", r"rate_hz: must be in \[0.5, 100\]"),
        ('task = "dance"', "task: must be one of 'nav', 'follow'"),
        ("robto = 1", "robto: unknown option"),
        ('mode = "client"', "connect: a client needs"),
        ("seed = 1.5", "seed: expected int"),
        ("rate_hz = true", "rate_hz: expected float, got True"),
        ("[camera]\nbogus = 1", r"camera\.bogus: unknown option \(known: detect_width, "),
        ("[ros2]\nmax_linear_mps = 0", r"ros2\.max_linear_mps: must be > 0, got 0"),
        ('connect = "tcp/10.0.0.2:7447"', "connect: expected a list"),
    ],
)
def test_bad_values_name_the_field(tmp_path: Path, toml: str, message: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(toml + "\n")
    with pytest.raises(c.ConfigError, match=message):
        c.parse(ActorConfig, ["--config", str(path)])


def test_a_config_built_in_code_is_checked_as_a_parsed_one() -> None:
    with pytest.raises(c.ConfigError, match=r"^rate_hz: must be in \[0.5, 100\], got 1000$"):
        c.validate(ActorConfig(rate_hz=1000))
    with pytest.raises(c.ConfigError, match="frozen: needs the policy"):
        ActorConfig(frozen=True).validate()


def test_config_written_as_toml_loads_back(tmp_path: Path) -> None:
    cfg = c.parse(TeleopConfig, ["--device", "gamepad", "--connect", "tcp/127.0.0.1:7447", "--dry-run"])
    path = tmp_path / "teleop.toml"
    path.write_text(c.to_toml(cfg))
    assert c.parse(TeleopConfig, ["--config", str(path)]) == cfg


def test_parse_or_exit_prints_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        c.parse_or_exit(ActorConfig, ["--rate-hz", "nope"], prog="pvp4real actor")
    assert exit_info.value.code == 2
    assert "pvp4real actor: config error: --rate-hz: expected float" in capsys.readouterr().err  # the flag typed
