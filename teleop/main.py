"""`pvp4real teleop`: the takeover client for the person at the laptop (or the simulated human)."""

from __future__ import annotations

from pvp4real.common.config import parse_or_exit
from pvp4real.teleop.config import TeleopConfig


def cli(argv: list[str]) -> int:
    """Parses the teleop config (`--config teleop.toml`, `--device gamepad`, `--dry-run`, ...) and runs."""
    from pvp4real.teleop.client import main

    cfg = parse_or_exit(TeleopConfig, argv, prog="pvp4real teleop")
    return main(cfg)
