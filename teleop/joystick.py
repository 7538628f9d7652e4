"""`--device joystick`: the Linux joystick interface read directly, no pygame needed.

`/dev/input/js*` delivers 8-byte `struct js_event` records: u32 time (ms), s16 value, u8 type,
u8 number. Type 0x01 is a button (value 0/1), 0x02 an axis (-32767..32767); 0x80 marks the
synthetic events the kernel sends on open with the current state. Buttons and axes are numbered by
the driver (the defaults are the Xbox layout of xpad, which PlayStation pads share for the sticks
and the shoulders). Any readable file of such records works, e.g. a FIFO in tests.

A read error (ENODEV: unplugged) or end of file counts as unplugged: released at once. The device
file is then reopened every `REOPEN_S` until the pad is back.
"""

from __future__ import annotations

import errno
import os
import select
import struct
import time

from pvp4real.teleop.config import TeleopConfig
from pvp4real.teleop.device import DeviceInput, DeviceUnavailableError, InputDevice, register_device
from pvp4real.teleop.mapping import Bindings, PadMapper

JS_EVENT = struct.Struct("<IhBB")
JS_EVENT_BUTTON = 0x01
JS_EVENT_AXIS = 0x02
JS_EVENT_INIT = 0x80
AXIS_MAX = 32767.0
REOPEN_S = 0.5
READ_BYTES = JS_EVENT.size * 64


def js_event(kind: int, number: int, value: int, time_ms: int = 0, init: bool = False) -> bytes:
    """One kernel record (for tests, the benchmark and anyone simulating a pad)."""
    return JS_EVENT.pack(time_ms & 0xFFFFFFFF, value, kind | (JS_EVENT_INIT if init else 0), number)


@register_device("joystick")
class LinuxJoystick(InputDevice):
    """A pad through the kernel's joystick interface; mapping by number from `[joystick]`."""

    name = "joystick"

    def __init__(self, cfg: TeleopConfig, session: object = None) -> None:
        js = cfg.joystick
        self.path = js.path
        self.mapper = PadMapper(cfg.gamepad, Bindings(js.deadman, js.estop, js.clear, js.linear_axis, js.angular_axis))
        self.fd: int | None = None
        self.pending = b""
        self.next_reopen = 0.0

    def connect(self) -> None:
        if not self._open():
            raise DeviceUnavailableError(f"joystick: cannot open {self.path} ({self.mapper.why}); "
                                         "is a pad plugged in, and may this user read it (group input)?")

    def _open(self) -> bool:
        try:
            self.fd = os.open(self.path, os.O_RDONLY | os.O_NONBLOCK)
        except OSError as exc:
            self.mapper.unplugged(f"{self.path}: {exc.strerror}")
            self.next_reopen = time.monotonic() + REOPEN_S
            return False
        self.pending = b""
        # connected once the first record arrives: the kernel sends the pad's state right after open,
        # while a reopened FIFO without a writer only gives end of file (no flicker to "connected")
        self.mapper.unplugged(f"{self.path}: opened, no events yet")
        return True

    def _lost(self, why: str) -> None:
        if self.fd is not None:
            os.close(self.fd)
        self.fd = None
        self.mapper.unplugged(why)
        self.next_reopen = time.monotonic() + REOPEN_S

    def poll(self, timeout: float) -> DeviceInput:
        if self.fd is None:
            self._wait_reopen(timeout)
            return self.mapper.state()
        ready, _, _ = select.select([self.fd], [], [], max(0.0, timeout))
        if ready:
            self._read()
        return self.mapper.state()

    def _wait_reopen(self, timeout: float) -> None:
        wait = self.next_reopen - time.monotonic()
        if wait > timeout:
            time.sleep(max(0.0, timeout))
            return
        time.sleep(max(0.0, wait))
        self._open()

    def _read(self) -> None:
        assert self.fd is not None
        try:
            data = os.read(self.fd, READ_BYTES)
        except BlockingIOError:
            return
        except OSError as exc:
            self._lost("unplugged" if exc.errno == errno.ENODEV else f"read error: {exc.strerror}")
            return
        if not data:
            self._lost("unplugged (end of input)")
            return
        self._apply(self.pending + data)

    def _apply(self, data: bytes) -> None:
        if not self.mapper.connected:
            self.mapper.plugged(self.path)
        whole = len(data) - len(data) % JS_EVENT.size
        for _, value, kind, number in JS_EVENT.iter_unpack(data[:whole]):
            kind &= ~JS_EVENT_INIT
            if kind == JS_EVENT_BUTTON:
                self.mapper.button(number, value != 0)
            elif kind == JS_EVENT_AXIS:
                self.mapper.axis(number, value / AXIS_MAX)
        self.pending = data[whole:]

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None
