"""Frames → stacked observations, exactly as docs/contracts.md pins them (the actor and the envs share this)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from pvp4real.common import obs


def nav_frame(value: int, depth_m: float) -> dict[str, np.ndarray]:
    return {"rgb": np.full((84, 84, 3), value, np.uint8), "depth": np.full((84, 84), depth_m, np.float32)}


def test_nav_stack_is_oldest_first_rgb_then_scaled_depth() -> None:
    stack = obs.FrameStack("nav")
    first = stack.reset(nav_frame(10, 1.0))
    assert first.shape == (84, 84, 20) and first.dtype == np.uint8
    assert (first[..., 0::4] == 10).all()  # every slot holds the first frame
    latest = stack.push(nav_frame(200, obs.DEPTH_MAX_M))
    assert (latest[..., :16] == first[..., 4:]).all()  # shifted by one frame
    assert (latest[..., 16:19] == 200).all()
    assert (latest[..., 19] == 255).all()
    assert (latest[..., 3] == round(255 / obs.DEPTH_MAX_M)).all()  # 1 m → 25.5 → 26
    assert obs.observation_space("nav").contains(latest)


def test_depth_beyond_range_saturates_and_negative_clips() -> None:
    encoded = obs.depth_to_uint8(np.array([-1.0, 0.0, obs.DEPTH_MAX_M / 2, 3 * obs.DEPTH_MAX_M]))
    assert encoded.tolist() == [0, 0, 128, 255]


def test_follow_stack_zeroes_invalid_boxes() -> None:
    stack = obs.FrameStack("follow")
    stack.reset({"box": np.array([0.5, 0.5, 0.1, 0.4, 1.0], np.float32)})
    out = stack.push({"box": np.array([0.9, 0.9, 0.9, 0.9, 0.0], np.float32)})
    assert out.shape == (25,) and out.dtype == np.float32
    assert out[-5:].tolist() == [0.0] * 5
    assert out[:5].tolist() == pytest.approx([0.5, 0.5, 0.1, 0.4, 1.0])
    assert obs.observation_space("follow").contains(out)


def test_observations_are_fresh_arrays() -> None:
    stack = obs.FrameStack("follow")
    a = stack.reset({"box": np.array([0.5, 0.5, 0.1, 0.4, 1.0], np.float32)})
    a[:] = 7.0
    assert stack.observation()[0] == pytest.approx(0.5)


def test_wrong_shapes_and_tasks_are_refused() -> None:
    with pytest.raises(ValueError, match="nav frame"):
        obs.FrameStack("nav").reset({"rgb": np.zeros((64, 64, 3), np.uint8), "depth": np.zeros((84, 84))})
    with pytest.raises(ValueError, match="box shape"):
        obs.FrameStack("follow").reset({"box": np.zeros(4)})
    with pytest.raises(ValueError, match="task"):
        obs.FrameStack("fly")


@pytest.mark.slow
def test_module_is_light_for_the_robot() -> None:
    code = "import sys, pvp4real.common.obs; sys.exit(1 if 'gymnasium' in sys.modules or 'torch' in sys.modules else 0)"
    assert subprocess.run([sys.executable, "-c", code], timeout=60).returncode == 0
