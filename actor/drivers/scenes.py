"""Evaluation scenes on the fake robot: an evaluation session's Scene request becomes the next episode's world.

The session (`pvp4real eval --live --score world`) asks for one trial at a time: a sub-task's scenario and the
seeds `pvp4real eval` uses for it. At the next tick the driver ends the episode in progress (reason `reset`,
which the learner treats as a cut, not a terminal state) and starts the requested one; when that episode ends
by the world's own rules, a SceneEnd says how (outcome, score, steps; for nav the hazards of the corridor and how
many it passed, from which the session scores one trial per hazard met). The world of each sub-task is made
once with its first trial's seed and reset per trial, exactly as `common.sim.evaluate` does, so the same
policy meets the same episodes. After a scene the robot goes back to the training world.
"""

from __future__ import annotations

import logging
import time
from typing import Any

from pvp4real.actor.inbox import BadMessages, Latest
from pvp4real.common import topics, transport
from pvp4real.common.protocol import DecodeError, Scene, SceneEnd, decode, encode

log = logging.getLogger("pvp4real.actor")
RESET = "reset"  # the end reason of an episode cut short to start a requested scene


class Scenes:
    """The Scene requests of one fake robot, and the worlds they name."""

    def __init__(self, session: Any, robot: str, task: str, embodiment: str) -> None:
        self.robot, self.task, self.embodiment = robot, task, embodiment
        self.box = Latest()
        self.bad = BadMessages(log)
        self._sub = session.declare_subscriber(topics.sim_scene(robot), self.box)
        self._pub = transport.declare_publisher(session, topics.sim_scene_end(robot), transport.STATUS)
        self._worlds: dict[tuple[str, int], Any] = {}
        self.pending: Scene | None = None  # requested, not started yet
        self.active: Scene | None = None  # the scene whose episode runs now
        self._seq = 0

    def poll(self) -> bool:
        """True when a valid request waits (the episode in progress must end)."""
        data = self.box.take(0)
        if data is not None:
            self._take(data)
        return self.pending is not None

    def _take(self, data: bytes) -> None:
        from pvp4real.common.sim.evaluate import SUBTASKS

        try:
            scene = decode(data, Scene)
        except DecodeError as exc:
            self.bad.add("scene", exc)
            return
        if scene.subtask not in SUBTASKS[self.task]:
            self.bad.add("scene", f"sub-task {scene.subtask!r} is not one of task {self.task}'s")
            return
        self.pending = scene

    def start(self) -> Any:
        """The world of the pending scene, reset to its trial's seed; it becomes the active one."""
        from pvp4real.common.sim import make_sim

        scene, self.pending = self.pending, None
        assert scene is not None
        key = (scene.subtask, scene.world_seed)
        if key not in self._worlds:
            self._worlds[key] = make_sim(self.task, self.embodiment, seed=scene.world_seed, scenario=scene.subtask)
        world = self._worlds[key]
        world.reset(seed=scene.episode_seed)
        self.active = scene
        log.info("scene %s: %s trial %d (seed %d)", scene.request, scene.subtask, scene.trial, scene.episode_seed)
        return world

    def finish(self, world: Any, episode: str) -> None:
        """The active scene's episode ended (by the world's rules, or cut by another request): say how."""
        scene, self.active = self.active, None
        if scene is None:
            return
        self._seq += 1
        outcome = world.outcome or RESET
        passed = getattr(world, "passed", [])  # nav's hazards, in the order met
        msg = SceneEnd(robot=self.robot, t=time.monotonic(), seq=self._seq, request=scene.request,
                       subtask=scene.subtask, outcome=outcome, score=float(world.score) if world.outcome else 0.0,
                       steps=int(world.steps), episode=episode[:200], hazards=len(passed), passed=sum(passed))
        self._pub.put(encode(msg))

    def close(self) -> None:
        self._sub.undeclare()
        self._pub.undeclare()
