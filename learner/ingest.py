"""Steps → transitions: per (robot, episode), consecutive Steps pair into `(s, a_n, a_h, I, s')`.

The actor sends the newest frame only; the stacked observation of Step i is rebuilt from frames
i-4..i (at an episode's start the first frame fills the missing slots, exactly as the actor's
`FrameStack.reset` does). A transition exists only when both Steps arrived and both stacks can be
rebuilt: after a sequence gap the next four Steps cannot be stacked, and no transition ever spans
the gap (gaps are counted, never bridged). A Step whose (episode, index) is not after the last one
seen of its episode — a duplicate from a re-sent spool or a replayed record — is dropped and counted
(`known` tells the service so before anything is recorded).

Sanity bounds: a Step whose index jumps more than `MAX_INDEX_JUMP` past its episode's last one (a forged
or corrupt index) is held, not taken as a gap: if the episode's next Step continues it (index + 1), the
jump was real (a long stop) and both are taken; otherwise it is refused and counted (`refused_jumps`).
So one forged Step costs an episode nothing, and a forger within the bound can cost it at most
`MAX_INDEX_JUMP` Steps. Open episodes (`MAX_OPEN_PER_ROBOT`) and remembered finished ones
(`MAX_FINISHED_PER_ROBOT`) are capped per robot: one robot's churn never evicts another robot's episode.

Where a Step's intervention claim is decided: `Ingest.claimed` (one place; the ledger check goes there).
"""

from __future__ import annotations

from collections import OrderedDict, deque
from dataclasses import dataclass, field

import numpy as np

from pvp4real.common.obs import N_FRAMES, encode_frame
from pvp4real.common.protocol import Step

MAX_OPEN_PER_ROBOT = 64
MAX_FINISHED_PER_ROBOT = 10_000
# end reasons that cut an episode rather than end it: the time limit, and a fake robot's switch to a requested
# evaluation scene; the TD target bootstraps through them
TRUNCATIONS = ("timeout", "reset")
MAX_INDEX_JUMP = 3000  # ticks: 10 min stopped at 5 Hz; a longer real jump is still taken once confirmed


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
    robot: str = ""  # the robot that sent it (per-robot frame dedup in the buffers)


@dataclass
class IngestStats:
    steps: int = 0
    transitions: int = 0
    duplicates: int = 0
    gaps: int = 0
    missing_steps: int = 0  # Steps never seen inside gaps
    refused_jumps: int = 0  # Steps whose index jumped past MAX_INDEX_JUMP and that nothing continued
    evicted_open: int = 0  # open episodes forgotten because their robot opened more than MAX_OPEN_PER_ROBOT
    episodes: int = 0
    finished: dict[str, int] = field(default_factory=dict)  # end reason -> episodes


@dataclass
class _Episode:
    last: Step
    frames: deque  # encoded frames of the current contiguous run, newest last
    run_start: int  # index of the first Step of the run (0: the episode's start)
    held: Step | None = None  # a Step past MAX_INDEX_JUMP, waiting for the next Step to confirm it
    held_frame: np.ndarray | None = None


def _stack(task: str, ep: _Episode) -> np.ndarray | None:
    """The observation of the run's newest Step, or None if its history is cut by a gap."""
    frames = list(ep.frames)
    if len(frames) < N_FRAMES:
        if ep.run_start != 0:
            return None
        frames = [frames[0]] * (N_FRAMES - len(frames)) + frames
    return np.concatenate(frames[-N_FRAMES:], axis=-1)


STEP_CONTENT = {"nav": "RGB-D", "follow": "a box"}  # what a Step of each task carries, in a person's words


def sent_task(step: Step) -> str | None:
    """The task a Step's content is for: "nav" (rgb/depth, no box), "follow" (a box, no image), else None."""
    has_image, has_box = step.rgb is not None or step.depth is not None, step.box is not None
    if has_image != has_box:
        return "nav" if has_image else "follow"
    return None


def task_mismatch(task: str, step: Step) -> str | None:
    """Why a Step cannot train a `task` learner because it carries the other task's content, or None."""
    theirs = sent_task(step)
    if theirs is None or theirs == task:
        return None
    return (f"task mismatch: robot {step.robot} sends {theirs} Steps ({STEP_CONTENT[theirs]}), this learner "
            f"trains {task} ({STEP_CONTENT[task]}): start both with the same --task")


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
        self._open: dict[str, OrderedDict[str, _Episode]] = {}  # robot -> episode -> state
        self._finished: dict[str, OrderedDict[str, None]] = {}  # robot -> finished episodes

    def known(self, step: Step) -> bool:
        """True if this Step (by robot, episode, index) was already taken: a duplicate, to drop unrecorded."""
        if step.episode in self._finished.get(step.robot, ()):
            return True
        ep = self._open.get(step.robot, {}).get(step.episode)
        return ep is not None and (step.index <= ep.last.index or (ep.held is not None and step.index == ep.held.index))

    def claimed(self, step: Step) -> Step:
        """The Step with its intervention decided: the one place where a claim is accepted (or not)."""
        return step

    def add(self, step: Step) -> Transition | None:
        """Takes one Step; returns the transition it completes, if any. Raises ValueError for a frameless Step."""
        if self.known(step):
            self.stats.duplicates += 1
            return None
        frame = encode_frame(self.task, frame_of(self.task, step))
        step = self.claimed(step)
        self.stats.steps += 1
        ep = self._open.get(step.robot, {}).get(step.episode)
        if ep is None:
            return self._begin(step, frame)
        if ep.held is not None:
            held, ep.held = ep.held, None
            if step.index == held.index + 1:  # the jump was real: take it as a gap
                self._extend(ep, held, ep.held_frame)
            else:
                self.stats.refused_jumps += 1
        if step.index > ep.last.index + MAX_INDEX_JUMP:
            ep.held, ep.held_frame = step, frame
            return None
        transition = self._extend(ep, step, frame)
        if step.done:
            self._finish(step)
        return transition

    def _begin(self, step: Step, frame: np.ndarray) -> None:
        self.stats.episodes += 1
        if step.index > 0:  # the episode's first Steps never arrived (e.g. a learner joining late)
            self.stats.gaps += 1
            self.stats.missing_steps += step.index
        episodes = self._open.setdefault(step.robot, OrderedDict())
        episodes[step.episode] = _Episode(step, deque([frame], maxlen=N_FRAMES), step.index)
        while len(episodes) > MAX_OPEN_PER_ROBOT:  # an actor that vanished mid-episode, many times
            episodes.popitem(last=False)
            self.stats.evicted_open += 1
        if step.done:
            self._finish(step)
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
        timeout = step.done and step.terminal_reason in TRUNCATIONS
        return Transition(obs, next_obs, prev.a_n, prev.a_h, prev.intervened, prev.takeover_start,
                          done=step.done and not timeout, timeout=timeout, episode=prev.episode,
                          index=prev.index, reason=step.terminal_reason if step.done else "", robot=step.robot)

    def _finish(self, step: Step) -> None:
        ep = self._open.get(step.robot, {}).pop(step.episode, None)
        if ep is not None and ep.held is not None:
            self.stats.refused_jumps += 1
        finished = self._finished.setdefault(step.robot, OrderedDict())
        finished[step.episode] = None
        while len(finished) > MAX_FINISHED_PER_ROBOT:
            finished.popitem(last=False)
        reason = step.terminal_reason or "done"
        self.stats.finished[reason] = self.stats.finished.get(reason, 0) + 1
