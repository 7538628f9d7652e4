"""The terminal keyboard device fed through a pipe, seen by a real subscriber session."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from pvp4real.teleop.config import KeyboardConfig, TeleopConfig
from pvp4real.teleop.keyboard import TerminalKeyboard, split_keys
from tests.teleop_helpers import ClientThread, TakeoverInbox

FIRST_S, REPEAT_S = 0.5, 0.25  # generous: a loaded CI box may stretch a 50 ms sleep a lot


@pytest.fixture
def keys(sessions, hub):
    """(write, inbox): write bytes to the keyboard's input; the Takeovers its client publishes."""
    read_fd, write_fd = os.pipe()
    cfg = TeleopConfig(robot="r0", device="keyboard",
                       keyboard=KeyboardConfig(linear=0.5, angular=0.4, first_repeat_s=FIRST_S, release_s=REPEAT_S))
    inbox = TakeoverInbox(sessions(listen=[hub]))
    client = ClientThread(cfg, sessions(connect=[hub]), TerminalKeyboard(cfg, fd=read_fd))
    inbox.wait_for(lambda m: not m.engaged)
    fds = [write_fd]

    def write(text: str) -> None:
        os.write(write_fd, text.encode())

    def close_input() -> None:
        os.close(fds.pop())

    write.close_input = close_input
    yield write, inbox
    client.stop()
    for fd in fds:
        os.close(fd)
    os.close(read_fd)


def test_arrow_sequences_stay_whole() -> None:
    assert split_keys("wA\x1b[A\x1b[Dc ") == ["w", "a", "\x1b[A", "\x1b[D", "c", " "]


def test_a_key_press_takes_over_and_no_repeat_releases(keys) -> None:
    write, inbox = keys
    write("w")
    msg = inbox.wait_for(lambda m: m.engaged)
    np.testing.assert_allclose(msg.a_h, [0.5, 0.0])
    released = inbox.wait_for(lambda m: not m.engaged)
    # held through the terminal's repeat delay, by the client's reading times (not when this test got to read)
    assert released.t - msg.t >= FIRST_S * 0.9


@pytest.mark.slow
def test_key_repeats_keep_it_engaged_until_they_stop(keys) -> None:
    write, inbox = keys
    write("\x1b[D")  # left arrow: turn left
    inbox.wait_for(lambda m: m.engaged)
    for _ in range(16):  # 0.8 s of auto-repeat at 20 Hz: longer than the first-repeat window
        time.sleep(0.05)
        write("\x1b[D")
    while not inbox.messages.empty():
        msg = inbox.messages.get()[1]
        assert msg.engaged, "released while the key was still repeating"
        np.testing.assert_allclose(msg.a_h, [0.0, 0.4])
    inbox.wait_for(lambda m: not m.engaged)


def test_space_latches_the_estop_and_c_clears_it(keys) -> None:
    write, inbox = keys
    write("w ")
    msg = inbox.wait_for(lambda m: m.estop)
    assert not msg.engaged
    written = time.monotonic()
    write("w")
    assert inbox.wait_for(lambda m: m.t > written).estop  # a reading after the key: still latched
    write("c")
    inbox.wait_for(lambda m: not m.estop)


def test_closed_input_counts_as_a_device_gone(keys) -> None:
    write, inbox = keys
    write("w")
    inbox.wait_for(lambda m: m.engaged)
    write.close_input()
    inbox.wait_for(lambda m: not m.engaged)
    for _ in range(3):
        assert not inbox.next().engaged


def test_an_arrow_split_across_two_reads_still_drives(keys) -> None:
    write, inbox = keys
    written = time.monotonic()
    write("\x1b[")
    inbox.wait_for(lambda m: m.t > written)  # a reading after it: read on its own
    write("C")  # right arrow: turn clockwise
    msg = inbox.wait_for(lambda m: m.engaged)
    np.testing.assert_allclose(msg.a_h, [0.0, -0.4])
