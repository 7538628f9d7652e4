"""The SDL gamepad and the Linux joystick devices driven by injected input, seen by a real subscriber.

The Linux device reads kernel `js_event` records from a FIFO; the SDL device reads a virtual game
controller attached inside pygame's SDL (SDL_JoystickAttachVirtual), under SDL_VIDEODRIVER=dummy, so
the input crosses SDL's event pump and controller mapping like a USB pad's.
"""

from __future__ import annotations

import dataclasses
import os
import time

import numpy as np
import pytest

from pvp4real.teleop.config import GamepadConfig, JoystickConfig, TeleopConfig
from pvp4real.teleop.joystick import JS_EVENT_AXIS, JS_EVENT_BUTTON, LinuxJoystick, js_event
from tests.system_helpers import wait_for
from tests.teleop_helpers import ClientThread, TakeoverInbox

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
pygame = pytest.importorskip("pygame")

# shaped value of a 0.55 stick with deadzone 0.1 and expo 0.3, by hand:
# m = (0.55 - 0.1) / 0.9 = 0.5;  0.7 * 0.5 + 0.3 * 0.5**3 = 0.3875
EXPO_055 = 0.3875


class FifoPad:
    """A 'pad' writing js_event records into the FIFO the Linux device reads."""

    def __init__(self, tmp_path, gamepad: GamepadConfig) -> None:
        self.path = str(tmp_path / "js0")
        os.mkfifo(self.path)
        # O_RDWR never blocks on a FIFO, so the writer exists before the device opens it
        self.fd: int | None = os.open(self.path, os.O_RDWR)
        js = JoystickConfig(path=self.path)
        self.numbers = {"deadman": js.deadman, "estop": js.estop, "clear": js.clear,
                        "linear": js.linear_axis, "angular": js.angular_axis}
        self.cfg = TeleopConfig(robot="r0", device="joystick", gamepad=gamepad, joystick=js)
        self.device = LinuxJoystick(self.cfg)

    def button(self, role: str, pressed: bool) -> None:
        os.write(self.fd, js_event(JS_EVENT_BUTTON, self.numbers[role], int(pressed)))

    def axis(self, role: str, value: float) -> None:
        os.write(self.fd, js_event(JS_EVENT_AXIS, self.numbers[role], round(value * 32767)))

    def unplug(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


class SdlPad:
    """A virtual SDL game controller read by the gamepad device."""

    def __init__(self, tmp_path, gamepad: GamepadConfig) -> None:
        from pvp4real.teleop.gamepad import SdlGamepad, VirtualPad

        self.virtual = VirtualPad()
        self.numbers = {"deadman": pygame.CONTROLLER_BUTTON_RIGHTSHOULDER, "estop": pygame.CONTROLLER_BUTTON_B,
                        "clear": pygame.CONTROLLER_BUTTON_START, "linear": pygame.CONTROLLER_AXIS_LEFTY,
                        "angular": pygame.CONTROLLER_AXIS_RIGHTX}
        self.cfg = TeleopConfig(robot="r0", device="gamepad", gamepad=gamepad)
        self.device = SdlGamepad(self.cfg)

    def button(self, role: str, pressed: bool) -> None:
        self.virtual.button(self.numbers[role], pressed)
        # a virtual pad holds values, not events: SDL samples it when the device polls, so a press
        # and release set back to back would never be seen (a USB pad queues its events): wait
        # until the device has taken this one
        name = {"deadman": "rightshoulder", "estop": "b", "clear": "start"}[role]
        wait_for(lambda: self.device.mapper.buttons.get(name, False) == pressed, 10, f"the pad to read {role}",
                 poll=0.005)

    def axis(self, role: str, value: float) -> None:
        self.virtual.axis(self.numbers[role], value)

    def unplug(self) -> None:
        self.virtual.unplug()


PADS = {"joystick": FifoPad, "gamepad": SdlPad}


def read_sticks(pad: FifoPad | SdlPad, linear: float, angular: float) -> None:
    """Waits until the device holds both stick values (the events have been read)."""
    axes = pad.device.mapper.axes
    wait_for(lambda: all(any(abs(v - want) < 1e-3 for v in list(axes.values())) for want in (linear, angular)), 10,
             "the device to read the sticks", poll=0.005)


@pytest.fixture(params=sorted(PADS))
def rig(request, sessions, hub, tmp_path):
    """`start(**gamepad_options)` → (pad, inbox): a device feeding a running client, and a subscriber."""
    started = []

    def start(**options):
        pad = PADS[request.param](tmp_path, dataclasses.replace(GamepadConfig(), **options))
        inbox = TakeoverInbox(sessions(listen=[hub]))
        client = ClientThread(pad.cfg, sessions(connect=[hub]), pad.device)
        started.append((pad, client))
        inbox.wait_for(lambda m: not m.engaged)  # link up, device opened
        return pad, inbox

    yield start
    for pad, client in started:
        client.stop()
        pad.unplug()


def test_holding_the_deadman_takes_over_and_letting_go_hands_back(rig) -> None:
    pad, inbox = rig()
    pad.axis("linear", -1.0)  # stick fully up: forward
    pad.button("deadman", True)
    msg = inbox.wait_for(lambda m: m.engaged)
    np.testing.assert_allclose(msg.a_h, [1.0, 0.0], atol=1e-3)
    pad.button("deadman", False)
    msg = inbox.wait_for(lambda m: not m.engaged)
    assert not msg.estop


def test_the_sticks_move_nothing_without_the_deadman(rig) -> None:
    pad, inbox = rig()
    pad.axis("linear", -1.0)
    pad.axis("angular", 1.0)
    read_sticks(pad, -1.0, 1.0)
    assert not inbox.next().engaged and not inbox.next().engaged
    pad.button("deadman", True)
    msg = inbox.wait_for(lambda m: m.engaged)
    np.testing.assert_allclose(msg.a_h, [1.0, -1.0], atol=1e-3)  # right stick right: turn clockwise


def test_inside_the_deadzone_the_action_is_zero(rig) -> None:
    pad, inbox = rig(deadzone=0.1)
    pad.button("deadman", True)
    pad.axis("linear", -0.08)
    pad.axis("angular", 0.09)
    read_sticks(pad, -0.08, 0.09)  # the stick events have been read: drop what was sent before them
    while not inbox.messages.empty():
        inbox.messages.get()
    msg = inbox.wait_for(lambda m: m.engaged)
    np.testing.assert_allclose(msg.a_h, [0.0, 0.0], atol=1e-6)
    pad.axis("linear", -0.2)  # just past the deadzone: moves
    assert inbox.wait_for(lambda m: m.a_h[0] > 0).a_h[0] == pytest.approx((0.2 - 0.1) / 0.9 * 0.7 + 0.3 * (1 / 9) ** 3,
                                                                           abs=2e-3)


def test_the_expo_curve_and_scale_shape_the_stick(rig) -> None:
    pad, inbox = rig(deadzone=0.1, expo=0.3, angular_scale=0.5)
    pad.button("deadman", True)
    pad.axis("linear", -0.55)
    pad.axis("angular", 0.55)
    msg = inbox.wait_for(lambda m: m.engaged and abs(m.a_h[1]) > 0.01 and abs(m.a_h[0]) > 0.01)
    np.testing.assert_allclose(msg.a_h, [EXPO_055, -0.5 * EXPO_055], atol=2e-3)


def test_the_estop_latches_until_cleared(rig) -> None:
    pad, inbox = rig()
    pad.button("deadman", True)
    pad.axis("linear", -1.0)
    inbox.wait_for(lambda m: m.engaged)
    pad.button("estop", True)
    pad.button("estop", False)
    msg = inbox.wait_for(lambda m: m.estop)
    assert not msg.engaged
    pad.button("deadman", False)
    pad.button("deadman", True)  # the deadman does not lift the latch
    time.sleep(0.15)
    for _ in range(3):
        msg = inbox.next()
        assert msg.estop and not msg.engaged
    pad.button("clear", True)
    msg = inbox.wait_for(lambda m: not m.estop)
    assert msg.engaged  # deadman still held: the person drives again
    np.testing.assert_allclose(msg.a_h, [1.0, 0.0], atol=1e-3)


def test_unplugging_while_engaged_releases_at_once_and_keeps_releasing(rig) -> None:
    pad, inbox = rig()
    pad.button("deadman", True)
    pad.axis("linear", -0.5)
    inbox.wait_for(lambda m: m.engaged)
    pad.unplug()
    inbox.wait_for(lambda m: not m.engaged)
    for _ in range(5):
        assert not inbox.next().engaged


def test_a_latched_estop_survives_unplugging(rig) -> None:
    pad, inbox = rig()
    pad.button("estop", True)
    inbox.wait_for(lambda m: m.estop)
    pad.unplug()
    wait_for(lambda: not pad.device.mapper.connected, 10, "the device to see the pad gone")
    for _ in range(3):
        msg = inbox.next()
        assert msg.estop and not msg.engaged


def test_a_silent_device_counts_as_released_when_asked(rig) -> None:
    pad, inbox = rig(silent_s=0.3)
    pad.button("deadman", True)
    inbox.wait_for(lambda m: m.engaged)
    inbox.wait_for(lambda m: not m.engaged)  # nothing more arrives from the pad: released
    pad.axis("linear", -0.2)  # it speaks again with the deadman still down
    inbox.wait_for(lambda m: m.engaged)


def test_a_gamepad_plugged_in_after_the_start_is_picked_up(sessions, hub) -> None:
    from pvp4real.teleop.gamepad import SdlGamepad, VirtualPad

    cfg = TeleopConfig(robot="r0", device="gamepad")
    device = SdlGamepad(cfg)
    inbox = TakeoverInbox(sessions(listen=[hub]))
    client = ClientThread(cfg, sessions(connect=[hub]), device)
    try:
        inbox.wait_for(lambda m: not m.engaged)
        assert not device.mapper.connected and "no gamepad" in device.mapper.why
        pad = VirtualPad()
        pad.button(pygame.CONTROLLER_BUTTON_RIGHTSHOULDER, True)
        msg = inbox.wait_for(lambda m: m.engaged)
        assert not msg.estop
        pad.unplug()
        inbox.wait_for(lambda m: not m.engaged)
    finally:
        client.stop()


def test_without_pygame_the_gamepad_falls_back_to_the_linux_joystick(monkeypatch, tmp_path) -> None:
    from pvp4real.teleop import gamepad
    from pvp4real.teleop.device import DeviceUnavailableError, make_device

    monkeypatch.setattr(gamepad, "pygame_available", lambda: False)
    cfg = TeleopConfig(device="gamepad", joystick=JoystickConfig(path=str(tmp_path / "js0")))
    with pytest.raises(DeviceUnavailableError, match="pygame is not installed"):
        make_device(cfg)
    os.mkfifo(cfg.joystick.path)
    assert isinstance(make_device(cfg), LinuxJoystick)
    monkeypatch.setattr(gamepad, "pygame_available", lambda: True)
    assert isinstance(make_device(cfg), gamepad.SdlGamepad)


@pytest.mark.slow
def test_the_linux_joystick_comes_back_when_the_pad_does(sessions, hub, tmp_path) -> None:
    pad = FifoPad(tmp_path, GamepadConfig())
    inbox = TakeoverInbox(sessions(listen=[hub]))
    client = ClientThread(pad.cfg, sessions(connect=[hub]), pad.device)
    try:
        pad.button("deadman", True)
        inbox.wait_for(lambda m: m.engaged)
        pad.unplug()
        inbox.wait_for(lambda m: not m.engaged)
        pad.fd = os.open(pad.path, os.O_RDWR)  # plugged in again: the device reopens its file by itself
        pad.button("deadman", True)  # waits in the FIFO until then, as a kernel driver reports state on open
        inbox.wait_for(lambda m: m.engaged)
        assert pad.device.mapper.connected
    finally:
        client.stop()
        pad.unplug()


@pytest.mark.parametrize("kind", ["joystick", "gamepad", "keyboard"])
def test_each_device_stamps_the_moment_it_was_read(kind: str, tmp_path) -> None:
    """`DeviceInput.read_at` (then `Takeover.t`) is taken when the device is read, inside `poll`."""
    from pvp4real.teleop.keyboard import TerminalKeyboard

    if kind == "keyboard":
        r, w = os.pipe()
        device, press = TerminalKeyboard(TeleopConfig(robot="r0"), fd=r), lambda: os.write(w, b"w")
    else:
        pad = PADS[kind](tmp_path, GamepadConfig())
        device, press = pad.device, lambda: (pad.button("deadman", True) if kind == "joystick" else None)
    device.connect()
    try:
        for _ in range(3):
            press()
            before = time.monotonic()
            state = device.poll(0.05)
            after = time.monotonic()
            assert before <= state.read_at <= after
            time.sleep(0.1)  # a reading kept by the device is never handed out again with its old stamp
    finally:
        device.close()


def test_the_simulated_human_stamps_each_poll(sessions, hub) -> None:
    from pvp4real.teleop.simulated import SimulatedHumanDevice

    device = SimulatedHumanDevice(TeleopConfig(robot="r0", device="simulated"), sessions(listen=[hub]))
    device.connect()
    try:
        for _ in range(3):
            before = time.monotonic()
            state = device.poll(0.02)
            assert before <= state.read_at <= time.monotonic() and not state.connected
    finally:
        device.close()
