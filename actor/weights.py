"""The policy on the robot: plain torch (`common.policy_net`), random-init until weights arrive.

Received `Weights` are verified off the control thread — the hash matches the spec, the spec is a valid
architecture for this task's observation, every array has the right name, shape and dtype and is finite
— and only then swapped in, under the lock the tick holds while it infers, so a tick always runs one
version from start to end. A rejected message leaves the previous weights in use.

Versions only go up: a message whose version is lower than the one in use (replayed, or from a learner
that restarted without its epoch) is refused and counted (`stats.refused`); the same version again is a
duplicate (a query reply racing the live stream), ignored. Every refusal or rejection is counted in
`weights_refused` and described by `warning()` for a while, for the Status a person sees. Valid weights
that do not fit this actor — a learner of the other `--task` (read from the spec's observation shape) or
another architecture than the one in use — are a *mismatch* (`spec_mismatch`), said in those words, logged
once per learner start, and held in `warning()` until weights are accepted.

A delta (`WeightsDelta`: int8 code differences against a base version, `common.weights_delta`) is applied only
to exactly its base, the version and keyframe in use as q8 codes; the Weights it rebuilds then goes through the
same checks. Without the base (a robot that joined late, or missed or refused the last version) it is ignored,
counted in `stats.without_base` (not a refusal: nothing was wrong with it) and logged at most every
NO_BASE_LOG_S; the weights thread then fetches the full form from the learner's queryable.

A saved policy (`--weights`: a run folder, a checkpoint set's folder or a `policy.weights` file) is read
through the same decoder and checks, and the robot starts with it; `--frozen` then refuses every Weights
message (counted in `stats.frozen_out`), so the file's policy drives whatever the network offers. `source`,
`policy_hash` (sha256 of the encoded Weights: for a file, of the file's bytes) and `frozen` go in Status.
"""

from __future__ import annotations

import collections
import hashlib
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pvp4real.actor.inbox import history
from pvp4real.common import policy_net
from pvp4real.common.config import UserError
from pvp4real.common.obs import TASKS, observation_shape
from pvp4real.common.protocol import WEIGHTS_COUNTER_BITS, DecodeError, Weights, WeightsDelta, decode, weights_label
from pvp4real.common.weights_delta import NoBase, apply_delta


def initial_spec(task: str) -> dict[str, Any]:
    """The architecture the learner uses by default for `task` (the robot starts from random weights of it)."""
    if task == "nav":
        return policy_net.cnn_spec(observation_shape("nav"))
    return policy_net.mlp_spec(int(np.prod(observation_shape("follow"))))


TASK_INPUT = {"nav": "RGB-D", "follow": "box floats"}  # a task's observation, in a person's words


class SpecMismatchError(ValueError):
    """Valid weights whose architecture does not fit this actor: the message says which side to change."""


def _input_words(task: str) -> str:
    shape = observation_shape(task)
    return f"{'x'.join(map(str, shape))} {TASK_INPUT[task]}"


def _first_difference(spec: dict[str, Any], locked: dict[str, Any]) -> str:
    for key in [*locked, *(k for k in spec if k not in locked)]:
        if spec.get(key) != locked.get(key):
            return f"{key} {str(spec.get(key))[:40]} (in use: {str(locked.get(key))[:40]})"
    return "the same fields, another hash"


def spec_mismatch(spec: dict[str, Any], task: str, policy: str, locked: dict[str, Any] | None = None) -> str | None:
    """Why a valid `spec` cannot drive a `task` actor (whose architecture in use is `locked`), or None.

    The learner's task is read from the spec's observation shape: each task has its own (common.obs)."""
    shape = list(spec["obs_shape"])
    if shape != list(observation_shape(task)):
        theirs = next((t for t in TASKS if list(observation_shape(t)) == shape), None)
        if theirs is not None:
            return (f"task mismatch: the learner's policy {policy!r} takes {theirs} observations "
                    f"({_input_words(theirs)}), this actor runs task {task} ({_input_words(task)}): "
                    f"start both with the same --task")
        return (f"architecture mismatch: the learner's policy {policy!r} takes observations of shape "
                f"{'x'.join(map(str, shape))}, this actor's task {task} gives {_input_words(task)}")
    if spec["act_dim"] != 2:
        return (f"architecture mismatch: the learner's policy {policy!r} outputs {spec['act_dim']} actions, "
                f"this actor drives 2 (throttle, steer)")
    if locked is not None and policy_net.spec_hash(spec) != policy_net.spec_hash(locked):
        return (f"architecture mismatch: the learner's policy {policy!r} differs from the one in use in "
                f"{_first_difference(spec, locked)}: restart the actor to take a new architecture")
    return None


def verified_module(msg: Weights, task: str, locked: dict[str, Any] | None,
                    spare: torch.nn.Module | None = None) -> torch.nn.Module:
    """The policy module of `msg`, or ValueError saying why the message is refused (torch errors included);
    SpecMismatchError when the spec is valid but does not fit this actor's task or the architecture in use.

    `spare`: a module of the locked architecture not in use, filled instead of building (and randomly
    initialising) a new one, which keeps the weights thread's hold on the GIL short."""
    if policy_net.spec_hash(msg.spec) != msg.spec_hash:
        raise ValueError(f"spec_hash {msg.spec_hash!r} does not match the spec it came with")
    spec = policy_net.validate_spec(msg.spec)
    mismatch = spec_mismatch(spec, task, msg.policy, locked)
    if mismatch is not None:
        raise SpecMismatchError(mismatch)
    module = spare if spare is not None and locked is not None else policy_net.build_policy(spec)  # same spec
    policy_net.load_params(module, msg.params)
    return module


POLICY_FILE = "policy.weights"  # what a run folder and each checkpoint set hold (learner/checkpoint.py)


class WeightsFileError(UserError):
    """--weights names no saved policy, a corrupt one, or one of another task or architecture."""


def payload_hash(data: bytes) -> str:
    """The policy's identity in Status: sha256 of its encoded Weights (a policy.weights file's bytes), 16 hex."""
    return hashlib.sha256(data).hexdigest()[:16]


def weights_path(path: str | Path) -> Path:
    """The policy.weights file of a run folder or a checkpoint set's folder, or the file named."""
    path = Path(path)
    if path.is_dir():
        path = path / POLICY_FILE
        if not path.is_file():
            raise WeightsFileError(f"--weights {path.parent}: the folder holds no {POLICY_FILE} (give a run folder, "
                                   f"a checkpoint set under checkpoints/, or a {POLICY_FILE} file)")
        return path
    if path.suffix == ".zip":
        raise WeightsFileError(f"--weights {path}: the robot runs {POLICY_FILE}, not the SB3 model (no "
                               f"stable-baselines3 here): give the run folder or its {POLICY_FILE}")
    if not path.is_file():
        raise WeightsFileError(f"--weights {path}: no such file (give a run folder, a checkpoint set or a "
                               f"{POLICY_FILE} file)")
    return path


@dataclass
class SavedPolicy:
    """A policy read from disk and verified like received weights, ready to drive."""

    path: Path
    msg: Weights
    module: torch.nn.Module
    digest: str


def read_weights_file(path: str | Path, task: str) -> SavedPolicy:
    """The saved policy at `path` for a `task` actor; WeightsFileError (one line) if it cannot drive it."""
    file = weights_path(path)
    try:
        data = file.read_bytes()
        msg = decode(data, Weights)
    except (OSError, DecodeError) as exc:
        raise WeightsFileError(f"--weights {file}: not a {POLICY_FILE} file of pvp4real ({exc})") from None
    shape = list(msg.spec.get("obs_shape", [])) if isinstance(msg.spec, dict) else []
    theirs = next((t for t in TASKS if list(observation_shape(t)) == shape), None)
    if theirs is not None and theirs != task:
        raise WeightsFileError(f"--weights {file}: a policy of task {theirs} ({_input_words(theirs)}), this actor "
                               f"runs task {task}: add --task {theirs}")
    try:
        module = verified_module(msg, task, None)
    except Exception as exc:  # every refusal of the network path, in the file's words
        raise WeightsFileError(f"--weights {file}: refused ({str(exc)[:200]})") from None
    return SavedPolicy(file, msg, module, payload_hash(data))


WARNING_HOLD_S = 60.0  # a refusal stays in `warning()` this long after the last one
NO_BASE_LOG_S = 30.0  # a delta without its base is logged at most this often


@dataclass
class WeightsStats:
    accepted: int = 0
    rejected: int = 0  # invalid: hash, architecture, arrays, undecodable (see `note_bad`)
    refused: int = 0  # valid but not newer than the version in use
    duplicates: int = 0  # the version in use again (ignored, not counted as refused)
    last_reason: str = ""  # the last refusal or rejection not yet logged (the weights thread clears it)
    last_refusal: str = ""  # the last refusal or rejection, for Status.warning
    last_refusal_t: float = -1e9  # its time.monotonic()
    latencies_ms: collections.deque = field(default_factory=history)  # publisher's stamp → swapped in (same host only)
    versions: collections.deque = field(default_factory=history)  # every version swapped in, in order
    mismatch: str = ""  # the last task/architecture mismatch, in `warning()` until weights are accepted
    mismatches: int = 0  # Weights refused for a mismatch (also in `rejected`)
    frozen_out: int = 0  # Weights payloads ignored because the saved policy in use is frozen
    deltas: int = 0  # deltas applied (each also counted in `accepted` once its Weights is swapped in)
    without_base: int = 0  # deltas ignored: their base is not the version (and keyframe) in use
    without_base_logged_t: float = -1e9  # when the last of them was logged


class PolicyHolder:
    """The policy in use and its version; `act` for the loop, `offer` for the weights thread."""

    def __init__(self, task: str, seed: int = 0) -> None:
        self.task = task
        torch.manual_seed(seed)
        self._module = policy_net.build_policy(initial_spec(task))
        self.version = -1
        self.locked_spec: dict[str, Any] | None = None  # the architecture in use once weights arrived
        self._mismatch_logged: tuple[int, str] | None = None  # (learner epoch, reason) last logged
        self._spare: torch.nn.Module | None = None
        self.held: Weights | None = None  # the Weights in use as received or rebuilt (a delta's base if q8 codes)
        self.lock = threading.Lock()
        self.stats = WeightsStats()
        self.source = ""  # what drives: "" (random initial weights), "learner", or the saved policy's file
        self.policy_hash = ""  # payload_hash of the weights in use ("" for the random initial ones)
        self.frozen = False  # the saved policy stays whatever the network offers

    def install_saved(self, saved: SavedPolicy, frozen: bool) -> None:
        """Starts with a saved policy (before the loop runs); `frozen`: no Weights message replaces it."""
        with self.lock:
            self._module, self.version = saved.module, saved.msg.version
        self.locked_spec = policy_net.validate_spec(saved.msg.spec)
        self.source, self.policy_hash, self.frozen = str(saved.path), saved.digest, frozen
        self.held = saved.msg
        self.stats.versions.append(saved.msg.version)

    def describe(self) -> str:
        """Which policy drives, in a person's words (the start-up log and the progress line)."""
        if not self.source:
            return "random initial policy (until a learner's weights arrive)"
        what = "frozen" if self.frozen else "learning"
        return f"{self.source} ({self.policy_hash}, {what})"

    def act(self, obs: np.ndarray) -> tuple[np.ndarray, int]:
        """(a_n = π(obs), the version that computed it); a_n may be NaN if the weights are bad: the arbiter guards."""
        with self.lock, torch.inference_mode():
            out = self._module(torch.from_numpy(np.ascontiguousarray(obs)[None]))
            version = self.version
        return out[0].numpy().astype(np.float32), version

    @property
    def weights_refused(self) -> int:
        """Weights refused so far, for Status.weights_refused: older versions, invalid ones, undecodable ones."""
        return self.stats.refused + self.stats.rejected

    def warning(self, now: float | None = None) -> str:
        """A mismatch until weights are accepted, else the last refusal if it is under WARNING_HOLD_S old, else ""
        (for Status.warning)."""
        if self.stats.mismatch:
            return self.stats.mismatch
        now = time.monotonic() if now is None else now
        return self.stats.last_refusal if now - self.stats.last_refusal_t < WARNING_HOLD_S else ""

    def note_bad(self, reason: str) -> None:
        """Counts a Weights payload refused before it became a message (DecodeError) as a rejection."""
        self._refuse("rejected", f"undecodable weights: {reason}")

    def offer(self, msg: Weights, live: bool = True) -> bool:
        """Verifies and swaps in `msg`; False (previous weights kept) with `stats.last_reason` if refused.

        `live`: it came on the weights stream just now (its stamp then dates the publication), not from a query."""
        if self.frozen:
            self.stats.frozen_out += 1
            return False
        if msg.version == self.version:
            self.stats.duplicates += 1  # the same version again (a late-joiner query racing the live stream)
            return False
        if msg.version < self.version:
            label = weights_label(msg.version)
            self._refuse("refused", f"weights {label} refused: {label} is not newer than "
                                    f"{weights_label(self.version)} in use")
            return False
        try:
            module = verified_module(msg, self.task, self.locked_spec, self._spare)
        except SpecMismatchError as exc:
            self._mismatched(msg, str(exc))
            return False
        except Exception as exc:  # ValueError from the checks, anything torch raises: a refusal, never a crash
            self._refuse("rejected", f"weights {weights_label(msg.version)} rejected: {exc}")
            return False
        with self.lock:
            previous = self._module
            self._module, self.version = module, msg.version
        self.locked_spec, self.stats.mismatch, self.held = policy_net.validate_spec(msg.spec), "", msg
        self.source, self.policy_hash = "learner", ""  # the caller, who holds the payload, sets the hash
        # double buffer: the module just retired (no tick uses it once the lock is released) takes the next weights
        self._spare = previous if self.stats.accepted > 0 else None
        self.stats.accepted += 1
        self.stats.versions.append(msg.version)
        if live:
            self.stats.latencies_ms.append((time.monotonic() - msg.t) * 1000.0)
        return True

    def offer_delta(self, delta: WeightsDelta, live: bool = True) -> Weights | None:
        """Applies `delta` to the weights in use and offers the result (`offer`): the Weights swapped in, or None
        (previous weights kept) if frozen, a duplicate, without its base, malformed for it, or refused."""
        if self.frozen:
            self.stats.frozen_out += 1
            return None
        if delta.version == self.version:
            self.stats.duplicates += 1
            return None
        try:
            msg = apply_delta(self.held, delta)
        except NoBase as exc:
            self._without_base(str(exc))
            return None
        except ValueError as exc:  # the delta does not fit its base: a refusal, never a crash
            self._refuse("rejected", f"weights delta {weights_label(delta.version)} rejected: {exc}")
            return None
        if not self.offer(msg, live):
            return None
        self.stats.deltas += 1
        return msg

    def _without_base(self, reason: str) -> None:
        stats, now = self.stats, time.monotonic()
        stats.without_base += 1
        if now - stats.without_base_logged_t >= NO_BASE_LOG_S:
            stats.without_base_logged_t = now
            stats.last_reason = (f"{reason}: ignored (deltas without their base: {stats.without_base}); "
                                 f"fetching the full weights from the learner")

    def _mismatched(self, msg: Weights, reason: str) -> None:
        """Counted as rejected and held in `warning()`; logged (`last_reason`) once per learner start and reason:
        a learner publishes every few tenths of a second, a log line each time would bury everything else."""
        self._refuse("rejected", reason)
        self.stats.mismatch, self.stats.mismatches = reason[:200], self.stats.mismatches + 1
        key = (msg.version >> WEIGHTS_COUNTER_BITS, reason)  # the version's epoch: one per learner start
        if key == self._mismatch_logged:
            self.stats.last_reason = ""
        else:
            self._mismatch_logged = key
            self.stats.last_reason = f"weights {weights_label(msg.version)} refused: {reason}"

    def _refuse(self, counter: str, reason: str) -> None:
        setattr(self.stats, counter, getattr(self.stats, counter) + 1)
        self.stats.last_reason = self.stats.last_refusal = reason[:200]
        self.stats.last_refusal_t = time.monotonic()
