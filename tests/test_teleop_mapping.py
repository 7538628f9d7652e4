"""Stick shaping and the pad mapper on their own (no device, no network)."""

from __future__ import annotations

import itertools
import math

import pytest

from pvp4real.teleop.config import GamepadConfig
from pvp4real.teleop.mapping import Bindings, PadMapper, shape_axis


@pytest.mark.parametrize(("x", "expected"), [
    (0.0, 0.0), (0.1, 0.0), (-0.1, 0.0),  # inside the deadzone
    (0.55, 0.3875), (-0.55, -0.3875),  # m = 0.5: 0.7 * 0.5 + 0.3 * 0.125
    (1.0, 1.0), (-1.0, -1.0), (1.5, 1.0),  # full travel keeps the full range
])
def test_deadzone_and_expo(x: float, expected: float) -> None:
    assert shape_axis(x, deadzone=0.1, expo=0.3, scale=1.0) == pytest.approx(expected)


def test_shaping_starts_from_zero_at_the_deadzone_edge_and_rises() -> None:
    values = [shape_axis(0.1 + i / 100, 0.1, 0.3, 1.0) for i in range(91)]
    assert values[0] == 0.0 and values[1] < 0.01
    assert all(b > a for a, b in itertools.pairwise(values))


def test_invert_scale_and_non_finite() -> None:
    assert shape_axis(-1.0, 0.0, 0.0, 0.5, invert=True) == pytest.approx(0.5)
    assert shape_axis(math.nan, 0.1, 0.3, 1.0) == 0.0


def test_the_mapper_engages_only_with_the_deadman_and_latches_the_estop() -> None:
    mapper = PadMapper(GamepadConfig(), Bindings(5, 1, 7, 1, 3))
    mapper.plugged()
    mapper.axis(1, -1.0)
    assert not mapper.state().engaged
    mapper.button(5, True)
    state = mapper.state()
    assert state.engaged and state.action[0] == pytest.approx(1.0)
    mapper.button(1, True)
    mapper.button(1, False)
    assert mapper.state().estop
    mapper.unplugged("gone")
    state = mapper.state()
    assert state.estop and not state.engaged and not state.connected and "gone" in state.detail
    mapper.plugged()
    mapper.button(7, True)
    assert not mapper.state().estop
