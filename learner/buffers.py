"""The two replay buffers of PVP4Real, on stable-baselines3's `ReplayBuffer` (design §5).

`HumanNoviceBuffers` is what `PVP4Real.replay_buffer` holds: it routes each transition to the human
buffer `D_h` (intervened steps and the takeover-start step) or the novice buffer `D_n`, and samples
N/2 from each (all N from one while the other is empty). Each of `D_h`/`D_n` is an
`InterventionBuffer`, an SB3 `ReplayBuffer` that also keeps `a_n` and `I`; its `actions` are the
applied actions (`a_h` where intervened).

Images (the RGB-D task) are not stored as stacks: one `FrameStore`, shared by both buffers, keeps
every frame once as uint8, and the buffers' SB3 `observations` arrays hold the frame indices of
each stack. Consecutive steps of an episode share four of their five frames, and `obs` of a step is
`next_obs` of the one before, even when the two land in different buffers, so a step costs about
one frame (28 KB). Stacks are rebuilt by one fancy-indexing gather at sampling time.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import BaseBuffer, ReplayBuffer
from stable_baselines3.common.preprocessing import is_image_space

from pvp4real.learner.losses import TransitionBatch


class FrameStore:
    """Frames `[C, H, W]` uint8, each stored once, reference-counted by the transitions using them."""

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
    """Turns one env's (obs, next_obs) stacks into frame indices, storing only frames not seen before."""

    def __init__(self, store: FrameStore, stack: int) -> None:
        self.store, self.stack = store, stack
        self.last_next: np.ndarray | None = None
        self.last_next_idx: np.ndarray | None = None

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
        self.last_next, self.last_next_idx = next_f.copy(), next_idx
        return obs_idx, next_idx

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

    def store(self, obs: np.ndarray, next_obs: np.ndarray, applied_action: np.ndarray, novice_action: np.ndarray,
              intervened: bool, done: bool, timeout: bool) -> None:
        """Adds one transition (obs as frame indices when images are deduplicated)."""
        pos = self.pos
        if self.frames is not None:
            if self.full:  # the oldest transition goes: so do its references
                self.frames.release(np.concatenate([self.observations[pos], self.next_observations[pos]]))
            self.frames.retain(np.concatenate([obs, next_obs]))
        super().add(obs[None], next_obs[None], applied_action[None], np.zeros(1, dtype=np.float32),
                    np.array([done], dtype=np.float32), [{"TimeLimit.truncated": bool(timeout)}])
        self.novice_actions[pos, 0] = novice_action
        self.interventions[pos, 0] = float(intervened)

    def rows(self, inds: np.ndarray) -> dict[str, np.ndarray]:
        """The stored fields of rows `inds` as numpy arrays (observations still as indices, if any)."""
        return {
            "observations": self.observations[inds, 0],
            "actions": self.actions[inds, 0],
            "novice_actions": self.novice_actions[inds, 0],
            "next_observations": self.next_observations[inds, 0],
            # A time-limit end is not terminal: bootstrap through it (as SB3 does).
            "dones": (self.dones[inds] * (1.0 - self.timeouts[inds])).astype(np.float32),
            "interventions": self.interventions[inds],
        }


class HumanNoviceBuffers(ReplayBuffer):
    """D_h and D_n behind SB3's replay-buffer interface, so `learn()`, `save_replay_buffer()` and
    `load_replay_buffer()` work unchanged. It holds no arrays itself (hence `BaseBuffer.__init__`).

    `buffer_size` is the capacity of each of the two buffers. SB3 calls `add()` with the novice
    action and the env's `infos` (`takeover`, `raw_action`, `takeover_start`); the feed API calls
    `add_transition()`. Images are expected channel-first, as the SB3 policy sees them; channel-last
    stacks (as the actor builds them) are transposed on the way in.
    """

    def __init__(self, buffer_size: int, observation_space: spaces.Space, action_space: spaces.Box,
                 device: th.device | str = "auto", n_envs: int = 1, optimize_memory_usage: bool = False,
                 handle_timeout_termination: bool = True, frame_channels: int = 4) -> None:
        BaseBuffer.__init__(self, buffer_size, observation_space, action_space, device, n_envs=n_envs)
        self.optimize_memory_usage = False  # not applicable: images are deduplicated by frame instead
        self.handle_timeout_termination = handle_timeout_termination
        self.frames: FrameStore | None = None
        self.stack = 1
        if is_image_space(observation_space):
            channels, height, width = observation_space.shape
            if channels % frame_channels:
                raise ValueError(f"{channels} image channels are not a whole number of {frame_channels}-channel frames")
            self.stack = channels // frame_channels
            self.frames = FrameStore((frame_channels, height, width))
        self.human = InterventionBuffer(buffer_size, observation_space, action_space, self.frames, self.stack)
        self.novice = InterventionBuffer(buffer_size, observation_space, action_space, self.frames, self.stack)
        self.linkers = [StackLinker(self.frames, self.stack) for _ in range(n_envs)] if self.frames else []
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ adding
    def add(self, obs: np.ndarray, next_obs: np.ndarray, action: np.ndarray, reward: np.ndarray,
            done: np.ndarray, infos: list[dict[str, Any]]) -> None:
        """SB3's call from `collect_rollouts`: `action` is the (scaled) novice action per env."""
        for i, info in enumerate(infos):
            takeover = bool(info.get("takeover", False))
            applied = action[i]  # a = a_n while the novice drives (paper, Algorithm 1)
            if takeover:
                if "raw_action" not in info:
                    raise ValueError("env info has takeover=True but no raw_action (the applied action)")
                applied = self._scale(np.asarray(info["raw_action"], dtype=np.float32))
            timeout = self.handle_timeout_termination and bool(info.get("TimeLimit.truncated", False))
            self._store(i, obs[i], next_obs[i], applied, action[i], takeover,
                        bool(info.get("takeover_start", False)), bool(done[i]), timeout)

    def add_transition(self, obs: np.ndarray, next_obs: np.ndarray, a_n: np.ndarray, a_h: np.ndarray | None,
                       intervened: bool, takeover_start: bool = False, done: bool = False, timeout: bool = False,
                       env_index: int = 0) -> None:
        """The feed API's call: one transition `(s, a_n, a_h, I, s')` with actions in [-1, 1]."""
        novice = np.asarray(a_n, dtype=np.float32).reshape(self.action_dim)
        if intervened and a_h is None:
            raise ValueError("an intervened transition needs a_h (the applied human action)")
        applied = np.asarray(a_h, dtype=np.float32).reshape(self.action_dim) if intervened else novice
        self._store(env_index, self._model_layout(obs), self._model_layout(next_obs), applied, novice,
                    bool(intervened), bool(takeover_start), bool(done), bool(timeout))

    def _store(self, env_index: int, obs: np.ndarray, next_obs: np.ndarray, applied: np.ndarray, novice: np.ndarray,
               intervened: bool, takeover_start: bool, done: bool, timeout: bool) -> None:
        target = self.human if intervened or takeover_start else self.novice
        with self._lock:
            if self.frames is not None:
                obs, next_obs = self.linkers[env_index].link(obs, next_obs)
            target.store(obs, next_obs, applied, novice, intervened, done, timeout)

    def _scale(self, action: np.ndarray) -> np.ndarray:
        # The env reports the applied action in its own units; the buffers hold [-1, 1] like SB3's.
        low, high = self.action_space.low, self.action_space.high
        if np.all(low == -1.0) and np.all(high == 1.0):
            return action.reshape(self.action_dim)
        return (2.0 * (action - low) / (high - low) - 1.0).astype(np.float32)

    def _model_layout(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs)
        shape = self.observation_space.shape
        if self.frames is not None and obs.shape != shape and obs.shape == (*shape[1:], shape[0]):
            obs = np.moveaxis(obs, -1, 0)  # channel-last (as the actor builds it) -> channel-first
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
        """A balanced batch as torch tensors on `self.device` (human rows first)."""
        n_h, n_n = self.split(batch_size)
        if n_h + n_n == 0:
            raise ValueError("cannot sample: both buffers are empty")
        with self._lock:
            parts = [buf.rows(np.random.randint(0, buf.size(), size=n))
                     for buf, n in ((self.human, n_h), (self.novice, n_n)) if n]
            data = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
            if self.frames is not None:
                data["observations"] = self.frames.gather(data["observations"])
                data["next_observations"] = self.frames.gather(data["next_observations"])
        rows = np.flatnonzero(data["interventions"][:, 0] > 0.5)
        return TransitionBatch(
            observations=self._tensor(data["observations"]), actions=self._tensor(data["actions"]),
            novice_actions=self._tensor(data["novice_actions"]),
            next_observations=self._tensor(data["next_observations"]), dones=self._tensor(data["dones"]),
            interventions=self._tensor(data["interventions"]), intervened_rows=self._tensor(rows))

    def _tensor(self, array: np.ndarray) -> th.Tensor:
        return th.as_tensor(array).to(self.device, non_blocking=True)

    def _get_samples(self, batch_inds: np.ndarray, env: Any = None) -> Any:
        raise NotImplementedError("HumanNoviceBuffers samples through sample(), balanced over D_h and D_n")

    # ------------------------------------------------------------------- state
    def size(self) -> int:
        return self.human.size() + self.novice.size()

    def reset(self) -> None:
        self.__init__(self.human.buffer_size, self.observation_space, self.action_space, self.device,  # type: ignore[misc]
                      self.n_envs, handle_timeout_termination=self.handle_timeout_termination,
                      frame_channels=self.frames.frame_shape[0] if self.frames else 4)

    def storage_bytes(self) -> int:
        """Bytes holding the stored transitions: live frames plus both buffers' per-step arrays."""
        per_step = sum(a.nbytes // a.shape[0] for a in self._arrays(self.human))
        total = per_step * self.size()
        if self.frames is not None:
            total += self.frames.frames_in_use * self.frames.frame_nbytes
        return total

    @staticmethod
    def _arrays(buf: InterventionBuffer) -> list[np.ndarray]:
        return [buf.observations, buf.next_observations, buf.actions, buf.novice_actions, buf.rewards, buf.dones,
                buf.timeouts, buf.interventions]

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        del state["_lock"]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()
