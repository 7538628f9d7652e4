"""The `fake` driver: the fake robot of `common.sim` behind the same interface as a real robot.

`read()` advances the simulated world by one control period under the velocity in the motor register
(`actor/motor.py`, shared memory written by the guard process: the driver's command side), so a takeover
applied between ticks is what the world executes. Like a real base it has a command timeout: a command
older than `[fake] command_timeout_s` (0.5 s) is not obeyed, the base stops by itself (a frozen actor
or guard cannot leave it moving). `commands` is the register's log: the instant (monotonic) each command
reached it; `applied` logs what each simulation step obeyed.
An evaluation session may ask for a sub-task's world for the next episode (`actor/drivers/scenes.py`).
Each tick it publishes `SimState` (privileged state, the policy's a_n and the expert's action) for the
simulated human. The world steps once per tick whatever the wall clock: `ActorConfig.speedup` only
shortens the loop's period, which is how the fake robot runs faster than real time.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from typing import Any

import numpy as np

from pvp4real.actor.commanders import CommandSpec
from pvp4real.actor.config import ActorConfig
from pvp4real.actor.driver import DriverUnavailableError, Frame, RobotDriver, VelocityLimits, register_driver
from pvp4real.actor.drivers.scenes import RESET, Scenes
from pvp4real.actor.motor import MotorRegister
from pvp4real.common import topics, transport
from pvp4real.common.protocol import SimState, encode

COMMAND_LOG = 100_000
log = logging.getLogger("pvp4real.actor")


def _rows(value: Any, width: int) -> np.ndarray:
    """A (N, width) float64 table from whatever the sim gives (extra columns cut; nothing usable: empty)."""
    a = np.asarray(value if value is not None else [], dtype=np.float64)
    if a.ndim == 2 and a.shape[1] >= width:
        return np.ascontiguousarray(a[:, :width])
    return np.zeros((0, width), np.float64)


@register_driver("fake")
class FakeDriver(RobotDriver):
    name = "fake"

    def __init__(self, cfg: ActorConfig, session: Any = None) -> None:
        self.cfg, self.session = cfg, session
        self.sim: Any = None
        self.limits = VelocityLimits(1.0, 1.0)
        self._lock = threading.Lock()
        self._fresh = True  # the next read() returns the episode's first frame without stepping
        self._publisher: Any = None
        self._seq = 0
        self._last_state: bytes | None = None  # the newest SimState sent (a paused world repeats it)
        self.register: MotorRegister | None = None
        self.timeouts = 0  # simulation steps the base stopped by its own command timeout
        self.applied: deque[tuple[float, float, float]] = deque(maxlen=COMMAND_LOG)  # (monotonic, lin, ang) obeyed
        self.train_sim: Any = None  # the training world; `sim` is it, or a requested scene's world
        self.scenes: Scenes | None = None
        self._episode = ""  # the actor's id of the episode running (for SceneEnd)

    def connect(self) -> None:
        try:
            from pvp4real.common.sim import make_sim
        except ImportError as exc:  # the simulator is part of the package; this only guards a broken install
            raise DriverUnavailableError(f"fake driver: the simulator cannot be imported ({exc})") from None
        self.sim = self.train_sim = make_sim(self.cfg.task, embodiment=self.cfg.embodiment, seed=self.cfg.seed)
        self.limits = VelocityLimits(self.sim.profile.v_max, self.sim.profile.w_max)
        self.register = MotorRegister.create()
        log.info("motor register at %s", self.register.path)  # benchmarks and tests watch it live
        if self.session is not None:
            key = topics.sim_state(self.cfg.robot)
            self._publisher = transport.declare_publisher(self.session, key, transport.SIM_STATE)
            self.scenes = Scenes(self.session, self.cfg.robot, self.cfg.task, self.cfg.embodiment)

    def velocity(self, action: np.ndarray) -> tuple[float, float]:
        return self.sim.profile.command(action)

    def command_spec(self) -> CommandSpec:
        profile = self.sim.profile
        return CommandSpec("fake", profile.v_max, profile.v_reverse, profile.w_max, register=self.register.path)

    def send_velocity(self, linear_mps: float, angular_rps: float) -> None:
        if self.register is not None:
            with self._lock:
                self.register.write(float(linear_mps), float(angular_rps))

    @property
    def commands(self) -> list[tuple[float, float, float]]:
        """Every command (monotonic instant it reached the register, linear, angular), oldest first."""
        return self.register.log() if self.register is not None else []

    def obeyed(self) -> tuple[float, float]:
        """The velocity the base executes now: the register's, or zero once it is older than the timeout."""
        stamp, linear, angular = self.register.read()
        now = time.monotonic()
        timeout = self.cfg.fake.command_timeout_s
        if stamp == -float("inf") or (timeout > 0 and now - stamp > timeout):
            self.timeouts += int(stamp != -float("inf"))
            linear, angular = 0.0, 0.0
        self.applied.append((now, linear, angular))
        return linear, angular

    def read(self) -> Frame:
        if self._fresh:
            self._fresh = False
            return dict(self.sim.frame)
        action = self.sim.profile.normalise(*self.obeyed()).astype(np.float32)
        return dict(self.sim.step(action))

    def episode_outcome(self) -> str | None:
        """The world's end reason; `reset` when a requested scene must start (the episode in progress is cut)."""
        if self.sim.outcome is None and self.scenes is not None and self.scenes.poll():
            return RESET
        return self.sim.outcome

    def start_episode(self) -> None:
        if self.scenes is not None:
            self.scenes.finish(self.sim, self._episode)
        if self.scenes is not None and self.scenes.pending is not None:
            self.sim = self.scenes.start()
        else:
            self.sim = self.train_sim
            self.sim.reset()
        self._fresh = True

    def on_policy_action(self, a_n: np.ndarray, episode: str, index: int) -> None:
        self._episode = episode
        if self._publisher is None:
            return
        self._last_state = encode(self.sim_state(a_n, episode, index))
        self._publisher.put(self._last_state)

    @property
    def sim_seq(self) -> int:
        """The seq of the newest SimState sent (0: none yet)."""
        return self._seq

    def repeat_sim_state(self) -> None:
        """The newest SimState again, same seq (a paced world waits): the simulated human still hears the robot."""
        if self._publisher is not None and self._last_state is not None:
            self._publisher.put(self._last_state)

    def sim_state(self, a_n: np.ndarray, episode: str, index: int) -> SimState:
        state = self.sim.sim_state()
        robot = state.get("robot", {})
        watch = self.sim.watch(a_n)
        self._seq += 1
        return SimState(
            robot=self.cfg.robot, t=time.monotonic(), seq=self._seq, task=self.cfg.task, episode=episode,
            index=index,
            pose=np.array([robot.get("x", 0.0), robot.get("y", 0.0), robot.get("theta", 0.0)], np.float64),
            twist=np.array([robot.get("v", 0.0), robot.get("w", 0.0)], np.float64),
            a_n=np.nan_to_num(np.clip(a_n, -1, 1), nan=0.0).astype(np.float32),
            expert_action=np.asarray(state["expert_action"], np.float32),
            obstacles=_rows(state.get("boxes", state.get("obstacles")), 3),
            people=_rows(state.get("people"), 4), moved_m=float(watch.moved_m), ttc_s=float(watch.ttc_s))

    def close(self) -> None:
        if self.sim is not None:
            self.stop()
        if self._publisher is not None:
            self._publisher.undeclare()
            self._publisher = None
        if self.scenes is not None:
            self.scenes.close()
            self.scenes = None
        if self.register is not None:
            self.register.close()
            self.register = None
