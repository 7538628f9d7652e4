"""`--device simulated`: the simulated human as an input device (docs/how-it-works.md, "The simulated human").

It listens to the fake robot's `SimState` (privileged state, the policy's a_n and the expert's action)
and applies `SimulatedHuman`'s rule from `common.sim`: take over when a_n is unlikely under the
expert, `π_E(a_n|s) < ε`, when the robot stalls or is about to touch something (the SimState's `moved_m` and
`ttc_s`), and drive with the expert's action while engaged. `poll` returns as soon as a
new SimState arrives, so the decision goes out at once; with no SimState for `SILENT_S` it lets go.
Each decision carries the seq of the SimState it answers (`DeviceInput.sim_seq`, then `Takeover.sim_seq`): a
paced fake robot waits for it. A SimState whose seq was already decided on (a paused robot repeats its last
one) only refreshes the "heard" time: no second decision, the answer stays the one given.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from typing import Any

import numpy as np
import zenoh

from pvp4real.common import topics
from pvp4real.common.protocol import DecodeError, SimState, decode
from pvp4real.teleop.config import TeleopConfig
from pvp4real.teleop.device import DeviceInput, DeviceUnavailableError, InputDevice, register_device

log = logging.getLogger("pvp4real.teleop")
SILENT_S = 1.0


@register_device("simulated")
class SimulatedHumanDevice(InputDevice):
    name = "simulated"

    def __init__(self, cfg: TeleopConfig, session: Any = None) -> None:
        self.cfg, self.session = cfg, session
        self.human: Any = None
        self._sub: Any = None
        self._lock = threading.Lock()
        self._event = threading.Event()
        self._data: bytes | None = None
        # sim_seq 0 before any answer: a paced robot learns at once that a simulated human is there (seqs start at 1)
        self._state = DeviceInput(connected=False, detail="waiting for SimState", sim_seq=0)
        self._last_at = -1e9
        self._decided_seq: int | None = None  # the seq of the SimState last decided on
        self._episode = ""
        self.bad = 0
        self.decisions = 0

    def connect(self) -> None:
        if self.session is None:
            raise DeviceUnavailableError("simulated: needs a Zenoh session to hear the fake robot's SimState")
        from pvp4real.common.sim import SimulatedHuman

        self.human = SimulatedHuman(sigma=(self.cfg.sigma_throttle, self.cfg.sigma_steer), epsilon=self.cfg.epsilon)
        self._sub = self.session.declare_subscriber(topics.sim_state(self.cfg.robot), self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:  # Zenoh callback: store and signal only
        data = sample.payload.to_bytes()
        with self._lock:
            self._data = data
        self._event.set()

    def poll(self, timeout: float) -> DeviceInput:
        if self._event.wait(timeout):
            with self._lock:
                data, self._data = self._data, None
                self._event.clear()
            if data is not None:
                self._decide(data)
        now = time.monotonic()
        if now - self._last_at > SILENT_S:
            self._state = DeviceInput(connected=False, detail="no SimState", sim_seq=self._decided_seq or 0)
        # read at this poll: the decision holds while SimStates keep coming, and silence was checked just above
        return dataclasses.replace(self._state, read_at=now)

    def _decide(self, data: bytes) -> None:
        try:
            state = decode(data, SimState)
        except DecodeError as exc:
            self.bad += 1
            log.warning("dropped a malformed SimState (%d so far): %s", self.bad, exc)
            return
        self._last_at = time.monotonic()
        if state.seq == self._decided_seq and self._state.connected:
            return  # a repeat (the robot is paused): heard, already answered
        if state.episode != self._episode:
            self.human.reset()  # a watched takeover's hold does not carry into the next episode
            self._episode = state.episode
        engaged, _, a_h = self.human.step(state.a_n, state.expert_action, state)  # it carries moved_m and ttc_s
        self.decisions += 1
        self._decided_seq = state.seq
        action = np.asarray(a_h, np.float32) if engaged else np.zeros(2, np.float32)
        self._state = DeviceInput(engaged=bool(engaged), action=action, connected=True,
                                  detail=f"episode {state.episode} step {state.index}", sim_seq=state.seq)

    def close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None
