"""The two replay buffers of PVP4Real, on stable-baselines3's `ReplayBuffer`.

`HumanNoviceBuffers` is what `PVP4Real.replay_buffer` holds: it routes each transition to the human
buffer `D_h` (intervened steps and the takeover-start step) or the novice buffer `D_n`, and samples
N/2 from each (all N from one while the other is empty). Each of `D_h`/`D_n` is an
`InterventionBuffer`, an SB3 `ReplayBuffer` (`DictReplayBuffer` for Dict observations) that also
keeps `a_n` and `I`; its `actions` are the applied actions (`a_h` where intervened). As in SB3's
buffers, observations are stored raw and normalised at sampling time when a `VecNormalize` is given.

Images (the RGB-D task) are not stored as stacks: one `FrameStore`, shared by both buffers, keeps
every frame once as uint8, and the buffers' SB3 `observations` arrays hold the frame indices of
each stack. Consecutive steps of an episode share all but one of their frames, and `obs` of a step
is `next_obs` of the one before, even when the two land in different buffers, so a step costs about
one frame (28 KB on RGB-D). That link is kept per source (robot, or env of a VecEnv): interleaved
robots do not break each other's chains. Stacks are rebuilt by one fancy-indexing gather at sampling.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import BaseBuffer, DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.preprocessing import is_image_space

from pvp4real.learner.losses import TransitionBatch

Obs = np.ndarray | dict[str, np.ndarray]
INFO_KEYS = {"takeover": "bool: the human drove this step",
             "raw_action": "the action applied to the env this step (a_h while the human drives), in the env's units"}
MAX_SOURCES = 64  # frame linkers kept (robots, or envs of a VecEnv); the one idle longest goes first


def default_frame_channels(channels: int) -> int:
    """Channels of one frame of a `channels`-deep stack: RGB-D (4) or RGB (3) frames, else 1-channel ones."""
    return next(c for c in (4, 3, 1) if channels % c == 0)


class FrameStore:
    """Frames `[C, H, W]` uint8, each stored once, reference-counted by the transitions using them.

    A slot goes back to the free list when its count drops to 0, so every holder retains its frames
    before the previous holder releases them (see `StackLinker.link` and `InterventionBuffer.store`).
    """

    def __init__(self, frame_shape: Sequence[int], initial_capacity: int = 256) -> None:
        self.frame_shape = tuple(int(s) for s in frame_shape)
        self.frames = np.zeros((initial_capacity, *self.frame_shape), dtype=np.uint8)
        self.refs = np.zeros(initial_capacity, dtype=np.int64)
        self.top = 0  # slots [0, top) have been used at least once
        self.free: list[int] = []

    def put(self, frame: np.ndarray) -> int:
        """Stores a frame (unreferenced until `retain`); reuses freed slots before growing."""
        if self.free:
            slot = self.free.pop()
        else:
            if self.top == len(self.frames):
                self._grow()
            slot, self.top = self.top, self.top + 1
        self.frames[slot] = frame
        return slot

    def _grow(self) -> None:
        # Doubling: amortised O(1) per frame, and only while the buffers are still filling up.
        size = len(self.frames)
        self.frames = np.concatenate([self.frames, np.zeros_like(self.frames)])
        self.refs = np.concatenate([self.refs, np.zeros(size, dtype=np.int64)])

    def retain(self, idx: np.ndarray) -> None:
        np.add.at(self.refs, idx.ravel(), 1)

    def release(self, idx: np.ndarray) -> None:
        flat = idx.ravel()
        np.subtract.at(self.refs, flat, 1)
        freed = np.unique(flat[self.refs[flat] == 0])
        self.free.extend(int(i) for i in freed)

    def gather(self, idx: np.ndarray) -> np.ndarray:
        """Stacks `[B, K*C, H, W]` from frame indices `[B, K]`."""
        batch, k = idx.shape
        return self.frames[idx].reshape(batch, k * self.frame_shape[0], *self.frame_shape[1:])

    @property
    def frames_in_use(self) -> int:
        return self.top - len(self.free)

    @property
    def frame_nbytes(self) -> int:
        return int(np.prod(self.frame_shape))

    def __getstate__(self) -> dict[str, Any]:
        # Only the used slots: an untouched tail of the array would otherwise go into every pickle.
        state = dict(self.__dict__)
        state["frames"], state["refs"] = self.frames[: self.top].copy(), self.refs[: self.top].copy()
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        if len(self.frames) == 0:
            self.frames = np.zeros((1, *self.frame_shape), dtype=np.uint8)
            self.refs = np.zeros(1, dtype=np.int64)


class StackLinker:
    """Turns one source's (obs, next_obs) stacks into frame indices, storing only frames not seen before.

    It pins (retains) the frames of the last transition it linked, so the next step's `obs` can reuse
    them even after that transition was overwritten in its ring buffer (by other sources, or at
    capacity 1): at most 2·K frames per source stay alive beyond what the buffers hold.
    """

    def __init__(self, store: FrameStore, stack: int) -> None:
        self.store, self.stack = store, stack
        self.last_next: np.ndarray | None = None
        self.last_next_idx: np.ndarray | None = None
        self.pinned = np.zeros(0, dtype=np.int32)

    def link(self, obs: np.ndarray, next_obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        obs_f, next_f = self._frames(obs), self._frames(next_obs)
        if self.last_next is not None and np.array_equal(obs_f, self.last_next):
            obs_idx = self.last_next_idx.copy()  # the previous step's s' is this step's s
        else:
            obs_idx = self._store_all(obs_f)
        if np.array_equal(next_f[:-1], obs_f[1:]):
            next_idx = np.append(obs_idx[1:], self.store.put(next_f[-1])).astype(np.int32)
        else:
            next_idx = self._store_all(next_f)
        self._pin(np.concatenate([obs_idx, next_idx]))
        self.last_next, self.last_next_idx = next_f.copy(), next_idx
        return obs_idx, next_idx

    def unpin(self) -> None:
        """Lets go of the pinned frames (the linker is dropped)."""
        self._pin(np.zeros(0, dtype=np.int32))
        self.last_next = self.last_next_idx = None

    def _pin(self, idx: np.ndarray) -> None:
        self.store.retain(idx)  # first: frames shared with the old pin never reach 0 references
        self.store.release(self.pinned)
        self.pinned = idx

    def _frames(self, stack: np.ndarray) -> np.ndarray:
        return stack.reshape(self.stack, *self.store.frame_shape)

    def _store_all(self, frames: np.ndarray) -> np.ndarray:
        # A reset stack repeats its first frame: store each run of equal frames once.
        idx = np.empty(self.stack, dtype=np.int32)
        for k in range(self.stack):
            same = k > 0 and np.array_equal(frames[k], frames[k - 1])
            idx[k] = idx[k - 1] if same else self.store.put(frames[k])
        return idx


class InterventionBuffer(ReplayBuffer):
    """One of D_h / D_n: SB3's ReplayBuffer plus the novice action a_n and the intervention flag I.

    `actions` holds the applied action. With a `FrameStore`, `observations`/`next_observations` hold
    int32 frame indices `[K]` (K frames per stack), and the frames they name are retained while stored.
    """

    def __init__(self, buffer_size: int, observation_space: spaces.Space, action_space: spaces.Box,
                 frames: FrameStore | None = None, stack: int = 1) -> None:
        storage_space = observation_space
        if frames is not None:
            storage_space = spaces.Box(0, np.iinfo(np.int32).max, shape=(stack,), dtype=np.int32)
        super().__init__(buffer_size, storage_space, action_space, device="cpu", n_envs=1,
                         optimize_memory_usage=False, handle_timeout_termination=True)
        self.frames = frames
        self.novice_actions = np.zeros_like(self.actions)
        self.interventions = np.zeros((self.buffer_size, 1), dtype=np.float32)

    def store(self, obs: Obs, next_obs: Obs, applied_action: np.ndarray, novice_action: np.ndarray,
              intervened: bool, done: bool, timeout: bool) -> None:
        """Adds one transition (obs as frame indices when images are deduplicated)."""
        pos = self.pos
        if self.frames is not None:
            old = np.concatenate([self.observations[pos, 0], self.next_observations[pos, 0]]) if self.full else None
            self.frames.retain(np.concatenate([obs, next_obs]))  # before the release: they may share frames
            if old is not None:  # the oldest transition goes: so do its references
                self.frames.release(old)
        super().add(_rows_of_one(obs), _rows_of_one(next_obs), applied_action[None], np.zeros(1, dtype=np.float32),
                    np.array([done], dtype=np.float32), [{"TimeLimit.truncated": bool(timeout)}])
        self.novice_actions[pos, 0] = novice_action
        self.interventions[pos, 0] = float(intervened)

    def rows(self, inds: np.ndarray) -> dict[str, Any]:
        """The stored fields of rows `inds` as numpy arrays (observations still as indices, if any)."""
        return {
            "observations": _take(self.observations, inds),
            "actions": self.actions[inds, 0],
            "novice_actions": self.novice_actions[inds, 0],
            "next_observations": _take(self.next_observations, inds),
            # A time-limit end is not terminal: bootstrap through it (as SB3 does).
            "dones": (self.dones[inds] * (1.0 - self.timeouts[inds])).astype(np.float32),
            "interventions": self.interventions[inds],
        }

    def arrays(self) -> list[np.ndarray]:
        """Every per-step array (for `storage_bytes`)."""
        obs = [*self.observations.values(), *self.next_observations.values()] if isinstance(
            self.observations, dict) else [self.observations, self.next_observations]
        return [*obs, self.actions, self.novice_actions, self.rewards, self.dones, self.timeouts, self.interventions]


class DictInterventionBuffer(InterventionBuffer, DictReplayBuffer):
    """`InterventionBuffer` on SB3's `DictReplayBuffer`: one array per key of a Dict observation space."""


def _rows_of_one(obs: Obs) -> Obs:
    return {k: v[None] for k, v in obs.items()} if isinstance(obs, dict) else obs[None]


def _take(stored: Obs, inds: np.ndarray) -> Obs:
    return {k: v[inds, 0] for k, v in stored.items()} if isinstance(stored, dict) else stored[inds, 0]


def _index(obs: Obs, i: int) -> Obs:
    return {k: v[i] for k, v in obs.items()} if isinstance(obs, dict) else obs[i]


def _concat(parts: list[Obs]) -> Obs:
    if isinstance(parts[0], dict):
        return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return np.concatenate(parts)


def check_info(info: dict[str, Any]) -> None:
    """A clear error when an env's `info` lacks what PVP4Real reads (the reference raises KeyError)."""
    for key, meaning in INFO_KEYS.items():
        if key not in info:
            raise ValueError(f"env info has no {key!r}: PVP4Real needs info[{key!r}] on every step ({meaning}); "
                             f"got keys {sorted(info)}")


class HumanNoviceBuffers(ReplayBuffer):
    """D_h and D_n behind SB3's replay-buffer interface, so `learn()`, `save_replay_buffer()` and
    `load_replay_buffer()` work unchanged. It holds no arrays itself (hence `BaseBuffer.__init__`).

    `buffer_size` is the capacity of each of the two buffers (whatever `n_envs`). SB3 calls `add()` with
    the novice action and the env's `infos` (`takeover`, `raw_action`, `takeover_start`); the feed API
    calls `add_transition()`. Images are expected channel-first, as the SB3 policy sees them;
    channel-last stacks (as the actor builds them) are transposed on the way in. An image stack of C
    channels is split into frames of `frame_channels` channels (default: 4 for RGB-D, 3 for RGB, else 1);
    Dict observations are stored per key, without frame deduplication.
    """

    def __init__(self, buffer_size: int, observation_space: spaces.Space, action_space: spaces.Box,
                 device: th.device | str = "auto", n_envs: int = 1, optimize_memory_usage: bool = False,
                 handle_timeout_termination: bool = True, frame_channels: int | None = None,
                 max_sources: int = MAX_SOURCES) -> None:
        BaseBuffer.__init__(self, buffer_size, observation_space, action_space, device, n_envs=n_envs)
        self.optimize_memory_usage = False  # not applicable: images are deduplicated by frame instead
        self.handle_timeout_termination = handle_timeout_termination
        self.max_sources = int(max_sources)
        self.frames: FrameStore | None = None
        self.stack = 1
        if is_image_space(observation_space):
            channels, height, width = observation_space.shape
            frame_channels = frame_channels or default_frame_channels(channels)
            if channels % frame_channels:
                raise ValueError(f"{channels} image channels are not a whole number of {frame_channels}-channel frames")
            self.stack = channels // frame_channels
            self.frames = FrameStore((frame_channels, height, width))
        kind = DictInterventionBuffer if isinstance(observation_space, spaces.Dict) else InterventionBuffer
        self.human = kind(buffer_size, observation_space, action_space, self.frames, self.stack)
        self.novice = kind(buffer_size, observation_space, action_space, self.frames, self.stack)
        self.linkers: OrderedDict[str, StackLinker] = OrderedDict()  # by source, least recently used first
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ adding
    def add(self, obs: Obs, next_obs: Obs, action: np.ndarray, reward: np.ndarray,
            done: np.ndarray, infos: list[dict[str, Any]]) -> None:
        """SB3's call from `collect_rollouts`: `action` is the (scaled) novice action per env.

        Env i of a VecEnv is source `env<i>`: its own frame links, its own takeovers routed to D_h.
        """
        for info in infos:  # all before any is stored: a bad env of a VecEnv leaves no half-added step
            check_info(info)
        for i, info in enumerate(infos):
            takeover = bool(info["takeover"])
            # a = a_n while the novice drives (paper, Algorithm 1); the env's applied action while the human does
            applied = self._scale(np.asarray(info["raw_action"], dtype=np.float32)) if takeover else action[i]
            timeout = self.handle_timeout_termination and bool(info.get("TimeLimit.truncated", False))
            self._store(f"env{i}", _index(obs, i), _index(next_obs, i), applied, action[i], takeover,
                        bool(info.get("takeover_start", False)), bool(done[i]), timeout)

    def add_transition(self, obs: Obs, next_obs: Obs, a_n: np.ndarray, a_h: np.ndarray | None,
                       intervened: bool, takeover_start: bool = False, done: bool = False, timeout: bool = False,
                       source: str = "") -> None:
        """The feed API's call: one transition `(s, a_n, a_h, I, s')` with actions in [-1, 1].

        `source` names the robot that sent it: frames are linked per source (one chain per robot).
        """
        novice = np.asarray(a_n, dtype=np.float32).reshape(self.action_dim)
        if intervened and a_h is None:
            raise ValueError("an intervened transition needs a_h (the applied human action)")
        applied = np.clip(np.asarray(a_h, dtype=np.float32).reshape(self.action_dim), -1.0, 1.0) if intervened \
            else novice
        self._store(source, self._model_layout(obs), self._model_layout(next_obs), applied, novice,
                    bool(intervened), bool(takeover_start), bool(done), bool(timeout))

    def _store(self, source: str, obs: Obs, next_obs: Obs, applied: np.ndarray, novice: np.ndarray,
               intervened: bool, takeover_start: bool, done: bool, timeout: bool) -> None:
        target = self.human if intervened or takeover_start else self.novice
        with self._lock:
            if self.frames is not None:
                obs, next_obs = self._linker(source).link(obs, next_obs)
            target.store(obs, next_obs, applied, novice, intervened, done, timeout)

    def _linker(self, source: str) -> StackLinker:
        linker = self.linkers.get(source)
        if linker is None:
            linker = self.linkers[source] = StackLinker(self.frames, self.stack)
            if len(self.linkers) > self.max_sources:
                self.linkers.popitem(last=False)[1].unpin()  # the source idle longest
        self.linkers.move_to_end(source)
        return linker

    def _scale(self, action: np.ndarray) -> np.ndarray:
        # The env reports the applied action in its own units; the buffers hold [-1, 1] like SB3's.
        low, high = self.action_space.low, self.action_space.high
        action = np.clip(action.reshape(self.action_dim), low, high)  # like SB3 clips the actions it applies
        return (2.0 * (action - low) / (high - low) - 1.0).astype(np.float32)

    def _model_layout(self, obs: Obs) -> Obs:
        if isinstance(self.observation_space, spaces.Dict):
            if not isinstance(obs, dict) or set(obs) != set(self.observation_space.spaces):
                got = sorted(obs) if isinstance(obs, dict) else type(obs).__name__
                raise ValueError(f"observation keys {got} do not match {sorted(self.observation_space.spaces)}")
            return {k: self._check_shape(np.asarray(v), self.observation_space[k].shape) for k, v in obs.items()}
        obs = np.asarray(obs)
        shape = self.observation_space.shape
        if self.frames is not None and obs.shape != shape and obs.shape == (*shape[1:], shape[0]):
            obs = np.moveaxis(obs, -1, 0)  # channel-last (as the actor builds it) -> channel-first
        return self._check_shape(obs, shape)

    @staticmethod
    def _check_shape(obs: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
        if obs.shape != shape:
            raise ValueError(f"observation shape {obs.shape} does not match {shape}")
        return obs

    # ---------------------------------------------------------------- sampling
    def split(self, batch_size: int) -> tuple[int, int]:
        """(from D_h, from D_n): half each, or all from the one that has data."""
        n_h, n_n = self.human.size(), self.novice.size()
        if n_h == 0 or n_n == 0:
            return (batch_size, 0) if n_h else (0, batch_size if n_n else 0)
        return batch_size // 2, batch_size - batch_size // 2

    def sample(self, batch_size: int, env: Any = None) -> TransitionBatch:
        """A balanced batch as torch tensors on `self.device` (human rows first).

        With `env` a `VecNormalize`, observations are normalised with its statistics (as SB3's buffers
        do); what is stored stays raw.
        """
        n_h, n_n = self.split(batch_size)
        if n_h + n_n == 0:
            raise ValueError("cannot sample: both buffers are empty")
        with self._lock:
            parts = [buf.rows(np.random.randint(0, buf.size(), size=n))
                     for buf, n in ((self.human, n_h), (self.novice, n_n)) if n]
            data = {key: _concat([p[key] for p in parts]) for key in parts[0]}
            if self.frames is not None:
                data["observations"] = self.frames.gather(data["observations"])
                data["next_observations"] = self.frames.gather(data["next_observations"])
        if env is not None:
            data["observations"] = self._normalize_obs(data["observations"], env)
            data["next_observations"] = self._normalize_obs(data["next_observations"], env)
        rows = np.flatnonzero(data["interventions"][:, 0] > 0.5)
        return TransitionBatch(
            observations=self._tensor(data["observations"]), actions=self._tensor(data["actions"]),
            novice_actions=self._tensor(data["novice_actions"]),
            next_observations=self._tensor(data["next_observations"]), dones=self._tensor(data["dones"]),
            interventions=self._tensor(data["interventions"]), intervened_rows=self._tensor(rows))

    def _tensor(self, array: Obs) -> Any:
        if isinstance(array, dict):
            return {k: self._tensor(v) for k, v in array.items()}
        return th.as_tensor(array).to(self.device, non_blocking=True)

    def _get_samples(self, batch_inds: np.ndarray, env: Any = None) -> Any:
        raise NotImplementedError("HumanNoviceBuffers samples through sample(), balanced over D_h and D_n")

    # ------------------------------------------------------------------- state
    def size(self) -> int:
        return self.human.size() + self.novice.size()

    def reset(self) -> None:
        self.__init__(self.human.buffer_size, self.observation_space, self.action_space, self.device,  # type: ignore[misc]
                      self.n_envs, handle_timeout_termination=self.handle_timeout_termination,
                      frame_channels=self.frames.frame_shape[0] if self.frames else None,
                      max_sources=self.max_sources)

    def storage_bytes(self) -> int:
        """Bytes holding the stored transitions: live frames plus both buffers' per-step arrays."""
        per_step = sum(a.nbytes // a.shape[0] for a in self.human.arrays())
        total = per_step * self.size()
        if self.frames is not None:
            total += self.frames.frames_in_use * self.frames.frame_nbytes
        return total

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        del state["_lock"]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        if isinstance(self.linkers, list):  # a pickle from before per-source linkers: they pinned nothing
            self.linkers = OrderedDict()
        self.__dict__.setdefault("max_sources", MAX_SOURCES)
        self._lock = threading.Lock()
