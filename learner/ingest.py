"""Steps → transitions (design §3): per (robot, episode), consecutive Steps pair into `(s, a_n, a_h, I, s')`.

The actor sends the newest frame only; the stacked observation of Step i is rebuilt from frames
i-4..i (at an episode's start the first frame fills the missing slots, exactly as the actor's
`FrameStack.reset` does). A transition exists only when both Steps arrived and both stacks can be
rebuilt: after a sequence gap the next four Steps cannot be stacked, and no transition ever spans
the gap (gaps are counted, never bridged). A Step whose (episode, index) is not after the last one
seen of its episode — a duplicate from a re-sent spool or a replayed record — is dropped and counted.
"""

from __future__ import annotations

from collections import OrderedDict, deque
from dataclasses import dataclass, field

import numpy as np

from pvp4real.common.obs import N_FRAMES, encode_frame
from pvp4real.common.protocol import Step

MAX_OPEN_EPISODES = 1024
MAX_FINISHED_EPISODES = 100_000


@dataclass
class Transition:
    obs: np.ndarray
    next_obs: np.ndarray
    a_n: np.ndarray
    a_h: np.ndarray | None
    intervened: bool
    takeover_start: bool
    done: bool  # a true terminal (collision, success, ...): no bootstrapping
    timeout: bool  # the episode was cut by its time limit: bootstrap through it
    episode: str
    index: int  # index of the first Step
    reason: str = ""  # end reason when the second Step is terminal


@dataclass
class IngestStats:
    steps: int = 0
    transitions: int = 0
    duplicates: int = 0
    gaps: int = 0
    missing_steps: int = 0  # Steps never seen inside gaps
    episodes: int = 0
    finished: dict[str, int] = field(default_factory=dict)  # end reason -> episodes


@dataclass
class _Episode:
    last: Step
    frames: deque  # encoded frames of the current contiguous run, newest last
    run_start: int  # index of the first Step of the run (0: the episode's start)


def _stack(task: str, ep: _Episode) -> np.ndarray | None:
    """The observation of the run's newest Step, or None if its history is cut by a gap."""
    frames = list(ep.frames)
    if len(frames) < N_FRAMES:
        if ep.run_start != 0:
            return None
        frames = [frames[0]] * (N_FRAMES - len(frames)) + frames
    return np.concatenate(frames[-N_FRAMES:], axis=-1)


def frame_of(task: str, step: Step) -> dict[str, np.ndarray]:
    if task == "nav":
        if step.rgb is None or step.depth is None:
            raise ValueError("nav Step without rgb/depth")
        return {"rgb": step.rgb, "depth": step.depth}
    if step.box is None:
        raise ValueError("follow Step without a box")
    return {"box": step.box}


class Ingest:
    """Pairs Steps into Transitions; one instance per learner; not thread-safe (the drain thread owns it)."""

    def __init__(self, task: str) -> None:
        self.task = task
        self.stats = IngestStats()
        self._open: OrderedDict[tuple[str, str], _Episode] = OrderedDict()
        self._finished: OrderedDict[tuple[str, str], None] = OrderedDict()

    def add(self, step: Step) -> Transition | None:
        """Takes one Step; returns the transition it completes, if any. Raises ValueError for a frameless Step."""
        key = (step.robot, step.episode)
        ep = self._open.get(key)
        if key in self._finished or (ep is not None and step.index <= ep.last.index):
            self.stats.duplicates += 1
            return None
        frame = encode_frame(self.task, frame_of(self.task, step))
        self.stats.steps += 1
        if ep is None:
            return self._begin(key, step, frame)
        transition = self._extend(ep, step, frame)
        if step.done:
            self._finish(key, step)
        return transition

    def _begin(self, key: tuple[str, str], step: Step, frame: np.ndarray) -> None:
        self.stats.episodes += 1
        if step.index > 0:  # the episode's first Steps never arrived (e.g. a learner joining late)
            self.stats.gaps += 1
            self.stats.missing_steps += step.index
        self._open[key] = _Episode(step, deque([frame], maxlen=N_FRAMES), step.index)
        while len(self._open) > MAX_OPEN_EPISODES:  # an actor that vanished mid-episode
            self._open.popitem(last=False)
        if step.done:
            self._finish(key, step)
        return None

    def _extend(self, ep: _Episode, step: Step, frame: np.ndarray) -> Transition | None:
        prev = ep.last
        if step.index != prev.index + 1:
            self.stats.gaps += 1
            self.stats.missing_steps += step.index - prev.index - 1
            ep.frames.clear()
            ep.frames.append(frame)
            ep.run_start, ep.last = step.index, step
            return None
        obs = _stack(self.task, ep)
        ep.frames.append(frame)
        ep.last = step
        next_obs = _stack(self.task, ep)
        if obs is None or next_obs is None:
            return None
        self.stats.transitions += 1
        timeout = step.done and step.terminal_reason == "timeout"
        return Transition(obs, next_obs, prev.a_n, prev.a_h, prev.intervened, prev.takeover_start,
                          done=step.done and not timeout, timeout=timeout, episode=prev.episode,
                          index=prev.index, reason=step.terminal_reason if step.done else "")

    def _finish(self, key: tuple[str, str], step: Step) -> None:
        self._open.pop(key, None)
        self._finished[key] = None
        while len(self._finished) > MAX_FINISHED_EPISODES:
            self._finished.popitem(last=False)
        reason = step.terminal_reason or "done"
        self.stats.finished[reason] = self.stats.finished.get(reason, 0) + 1
