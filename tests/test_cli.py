"""The `pvp4real` dispatcher: subcommands come from entry points, and it imports no part itself."""

from __future__ import annotations

import subprocess
import sys

import pytest

from pvp4real.common import cli


def test_lists_every_subcommand(capsys) -> None:
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in ("actor", "learner", "teleop", "demo", "eval", "bench", "sim-render"):
        assert name in out


def test_unknown_subcommand_is_an_error(capsys) -> None:
    assert cli.main(["fly"]) == 2
    assert "unknown command 'fly'" in capsys.readouterr().err


@pytest.mark.slow
def test_dispatcher_imports_no_part() -> None:
    code = ("import sys; from pvp4real.common import cli; cli._registered(cli.COMMANDS); "
            "bad = [m for m in sys.modules if m.split('.')[:2] in (['pvp4real','actor'], ['pvp4real','learner'], "
            "['pvp4real','teleop'])] + [m for m in ('torch', 'stable_baselines3') if m in sys.modules]; "
            "print(bad); sys.exit(1 if bad else 0)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr
