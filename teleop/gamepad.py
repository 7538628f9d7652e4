"""`--device gamepad`: pads through SDL's GameController API (pygame, the `gamepad` extra).

SDL's controller database maps Xbox, PlayStation, 8BitDo and most other pads onto one layout
(a/b/x/y, shoulders, sticks, triggers), so one `[gamepad]` mapping by SDL name fits them all.
No window is opened: SDL runs with the dummy video driver and reads the pad in the background.
A pad unplugged while held counts as released at once; a pad plugged in later is picked up.
"""

from __future__ import annotations

import importlib.util
import os
import sys
import time
from typing import Any

from pvp4real.teleop.config import TeleopConfig
from pvp4real.teleop.device import DeviceInput, DeviceUnavailableError, InputDevice, register_device
from pvp4real.teleop.mapping import Bindings, PadMapper

AXIS_MAX = 32767.0
# SDL's own wait (pygame.event.wait) sleeps in 1 ms steps; pumping every 0.5 ms halves the input
# latency's floor (p50 1.0 -> 0.75 ms) for about 3 % more of one core while idle (8 % instead of 5 %).
PUMP_PERIOD_S = 0.0005


def _import_pygame() -> Any:
    # a terminal program: no window, and pad events even though no window has the focus
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    os.environ.setdefault("SDL_JOYSTICK_ALLOW_BACKGROUND_EVENTS", "1")
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    os.environ.setdefault("SDL_NO_SIGNAL_HANDLERS", "1")  # Ctrl-C stays ours: it sends the final release
    try:
        import pygame
        import pygame._sdl2.controller as controller
    except ImportError as exc:
        raise DeviceUnavailableError(
            f"gamepad: pygame is not installed ({exc}); pip install -e '.[gamepad]' in the pvp4real clone, "
            "or use --device joystick (reads /dev/input/js0 directly)") from None
    return pygame, controller


def sdl_names(pygame: Any) -> tuple[dict[int, str], dict[int, str]]:
    """SDL's button and axis numbers → the names of `[gamepad]` (SDL's own mapping-string names)."""
    buttons = {getattr(pygame, f"CONTROLLER_BUTTON_{n.upper()}"): n for n in (
        "a", "b", "x", "y", "back", "guide", "start", "leftstick", "rightstick", "leftshoulder", "rightshoulder")}
    buttons.update({pygame.CONTROLLER_BUTTON_DPAD_UP: "dpup", pygame.CONTROLLER_BUTTON_DPAD_DOWN: "dpdown",
                    pygame.CONTROLLER_BUTTON_DPAD_LEFT: "dpleft", pygame.CONTROLLER_BUTTON_DPAD_RIGHT: "dpright"})
    axes = {pygame.CONTROLLER_AXIS_LEFTX: "leftx", pygame.CONTROLLER_AXIS_LEFTY: "lefty",
            pygame.CONTROLLER_AXIS_RIGHTX: "rightx", pygame.CONTROLLER_AXIS_RIGHTY: "righty",
            pygame.CONTROLLER_AXIS_TRIGGERLEFT: "lefttrigger", pygame.CONTROLLER_AXIS_TRIGGERRIGHT: "righttrigger"}
    return buttons, axes


class SdlGamepad(InputDevice):
    """One SDL game controller (the `index`-th), mapped by `[gamepad]`."""

    name = "gamepad"

    def __init__(self, cfg: TeleopConfig, session: object = None) -> None:
        gp = cfg.gamepad
        self.cfg = gp
        self.mapper = PadMapper(gp, Bindings(gp.deadman, gp.estop, gp.clear, gp.linear_axis, gp.angular_axis))
        self.pygame: Any = None
        self.controller: Any = None
        self.pad: Any = None
        self.instance_id: int | None = None
        self.pad_name = ""

    def connect(self) -> None:
        self.pygame, self.controller = _import_pygame()
        self.pygame.display.init()  # the event queue lives in the video subsystem
        self.pygame.joystick.init()
        self.controller.init()
        # the raw joystick events stay enabled (and are skipped): SDL2 derives the controller events
        # from them, so blocking them would silence the pad
        self.buttons, self.axes = sdl_names(self.pygame)
        self.mapper.unplugged("no gamepad found: plug one in")
        self._open_first()

    def _open_first(self) -> None:
        pads = [i for i in range(self.controller.get_count()) if self.controller.is_controller(i)]
        if len(pads) > self.cfg.index:
            self._open(pads[self.cfg.index])

    def _open(self, device_index: int) -> None:
        try:
            pad = self.controller.Controller(device_index)
        except self.pygame.error as exc:
            self.mapper.unplugged(f"cannot open gamepad {device_index}: {exc}")
            return
        self.pad, self.pad_name = pad, pad.name
        self.instance_id = pad.as_joystick().get_instance_id()
        self.mapper.plugged(self.pad_name)
        self._read_current()

    def _read_current(self) -> None:
        """A pad opened with the deadman already down starts from what it reports, not from rest."""
        for number, name in self.buttons.items():
            if self.pad.get_button(number):
                self.mapper.button(name, True)
        for number, name in self.axes.items():
            self.mapper.axis(name, self.pad.get_axis(number) / AXIS_MAX)

    def poll(self, timeout: float) -> DeviceInput:
        pg = self.pygame
        deadline = time.monotonic() + timeout
        event = pg.event.poll()
        while event.type == pg.NOEVENT and time.monotonic() < deadline:
            time.sleep(PUMP_PERIOD_S)
            event = pg.event.poll()
        while event.type != pg.NOEVENT:
            self._handle(event)
            event = pg.event.poll()
        return self.mapper.state()

    def _handle(self, event: Any) -> None:
        pg = self.pygame
        if event.type == pg.CONTROLLERDEVICEADDED:
            if self.pad is None:
                self._open_first()
            return
        if getattr(event, "instance_id", None) != self.instance_id or self.pad is None:
            return
        if event.type == pg.CONTROLLERDEVICEREMOVED:
            self._removed()
        elif event.type in (pg.CONTROLLERBUTTONDOWN, pg.CONTROLLERBUTTONUP) and event.button in self.buttons:
            self.mapper.button(self.buttons[event.button], event.type == pg.CONTROLLERBUTTONDOWN)
        elif event.type == pg.CONTROLLERAXISMOTION and event.axis in self.axes:
            self.mapper.axis(self.axes[event.axis], event.value / AXIS_MAX)

    def _removed(self) -> None:
        self.pad.quit()
        self.pad, self.instance_id = None, None
        self.mapper.unplugged(f"gamepad unplugged ({self.pad_name})")

    def close(self) -> None:
        if self.pad is not None:
            self.pad.quit()
            self.pad = None
        if self.controller is not None:
            self.controller.quit()


def pygame_available() -> bool:
    return importlib.util.find_spec("pygame") is not None


@register_device("gamepad")
def make_gamepad(cfg: TeleopConfig, session: object = None) -> InputDevice:
    """The SDL gamepad; without pygame, the Linux joystick device on `[joystick] path` if it exists."""
    if pygame_available():
        return SdlGamepad(cfg, session)
    if os.path.exists(cfg.joystick.path):
        from pvp4real.teleop.joystick import LinuxJoystick

        print(f"gamepad: pygame is not installed: reading {cfg.joystick.path} directly (mapping from [joystick])",
              file=sys.stderr)
        return LinuxJoystick(cfg, session)
    raise DeviceUnavailableError(
        f"gamepad: pygame is not installed (pip install -e '.[gamepad]' in the clone) and {cfg.joystick.path} does not "
        "exist for the Linux joystick fallback")


class VirtualPad:
    """A virtual game controller inside pygame's own SDL (SDL_JoystickAttachVirtual, SDL >= 2.0.14).

    For tests and the benchmark on machines without a pad: what it sets goes through SDL's event
    pump and GameController mapping exactly like a USB pad. Buttons and axes use SDL's numbers
    (`pygame.CONTROLLER_BUTTON_*`, `pygame.CONTROLLER_AXIS_*`)."""

    SDL_JOYSTICK_TYPE_GAMECONTROLLER = 1

    def __init__(self) -> None:
        import ctypes

        pygame, _ = _import_pygame()
        pygame.joystick.init()  # SDL's joystick subsystem must run before a virtual device is attached
        self.sdl = ctypes.CDLL(_loaded_sdl_path())
        self.sdl.SDL_JoystickOpen.restype = ctypes.c_void_p
        self.sdl.SDL_JoystickSetVirtualAxis.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_int16]
        self.sdl.SDL_JoystickSetVirtualButton.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_uint8]
        self.sdl.SDL_JoystickClose.argtypes = [ctypes.c_void_p]
        self.index = self.sdl.SDL_JoystickAttachVirtual(self.SDL_JOYSTICK_TYPE_GAMECONTROLLER,
                                                        pygame.CONTROLLER_AXIS_MAX, pygame.CONTROLLER_BUTTON_MAX, 0)
        if self.index < 0:
            raise RuntimeError("SDL could not attach a virtual joystick")
        self.handle = self.sdl.SDL_JoystickOpen(self.index)

    def button(self, number: int, pressed: bool) -> None:
        self.sdl.SDL_JoystickSetVirtualButton(self.handle, number, int(pressed))

    def axis(self, number: int, value: float) -> None:
        """`value` in [-1, 1]."""
        self.sdl.SDL_JoystickSetVirtualAxis(self.handle, number, int(max(-1.0, min(1.0, value)) * AXIS_MAX))

    def unplug(self) -> None:
        if self.handle:
            self.sdl.SDL_JoystickClose(self.handle)
            self.handle = None
            self.sdl.SDL_JoystickDetachVirtual(self.index)


def _loaded_sdl_path() -> str:
    """The libSDL2 this process's pygame loaded (a second copy of SDL would not share its devices)."""
    with open("/proc/self/maps") as maps:
        for line in maps:
            path = line.split()[-1]
            if "libSDL2-2" in path or path.endswith(("libSDL2.so", "libSDL2-2.0.so.0")):
                return path
    raise RuntimeError("pygame's libSDL2 is not loaded in this process")
