"""The robot side never loads SB3 or the learner (docs/contracts.md): checked in a fresh interpreter."""

from __future__ import annotations

import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow  # starts processes (the fast tier refuses that)

CHECK = """
import sys
import pvp4real.actor.main, pvp4real.actor.loop, pvp4real.actor.drivers
from pvp4real.actor.config import ActorConfig
import pvp4real.actor.drivers.fake as fake
driver = fake.FakeDriver(ActorConfig(task="nav"))
driver.connect()
driver.read()
bad = sorted(m for m in sys.modules if m.startswith(("stable_baselines3", "pvp4real.learner")))
print("LOADED", bad)
sys.exit(1 if bad else 0)
"""


def test_actor_modules_and_the_fake_driver_import_neither_sb3_nor_the_learner() -> None:
    proc = subprocess.run([sys.executable, "-c", CHECK], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "LOADED []" in proc.stdout


GUARD_CHECK = """
import sys
import pvp4real.actor.guard, pvp4real.actor.commanders, pvp4real.actor.motor
heavy = sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "cv2", "stable_baselines3", "numpy")
               or m.startswith(("pvp4real.learner", "pvp4real.common.protocol", "pvp4real.actor.loop")))
print("HEAVY", heavy)
sys.exit(1 if heavy else 0)
"""


def test_the_guard_process_imports_nothing_heavy() -> None:
    """The safety path's process: zenoh, msgpack and the standard library only (no torch, OpenCV, numpy, SB3)."""
    proc = subprocess.run([sys.executable, "-c", GUARD_CHECK], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
