"""`pvp4real eval --live`: the paper's evaluation on a robot, scored trial by trial (docs/real-robot.md).

The session is the robot's teleop: it holds the pad, sends the Takeovers (the deadman works as in
`pvp4real teleop`) and reads the robot's Status. For each sub-task and trial: the person sets the scene while
the session holds the robot stopped (an e-stop; holding the deadman drives it into place), presses *start*,
the robot runs its frozen policy, and the person presses *success* or *failure*. A takeover or an e-stop
during a trial ends it as a failure, recorded as such. After the last trial it prints the paper's table.

Trials are the paper's ("We place static obstacles at an interval of 5 m along the path, and the robot succeeds
each time it passes an obstacle without collision"): in nav's static and dynamic sub-tasks one *start* runs a
corridor and each hazard met is a trial of its own. The person presses *success* as the robot passes each
obstacle or person (the robot drives on to the next), *failure* at a collision or stall (which ends the
corridor: the hazards not reached are no trials), and *start* again at the corridor's end; the sub-task runs
corridors until its trials are scored. Every other sub-task scores one trial per corridor.

`--score world` (fake robot only) runs the same session with nobody at the pad: each trial asks the fake
robot for the sub-task's world with `pvp4real eval`'s seeds (a Scene) and is scored by how that world ended
the episode (its SceneEnd), so the table compares with `pvp4real eval` of the same policy. A person-scored
session sends the Scene too: a fake robot then sets the scene itself, a real one has nobody listening.

Every scored trial is in `results.json` at once (`teleop/eval_results.py`); each start of the session
records what it sent and received, and every trial, to a new `session-<n>.mcap` in the same folder.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import secrets
import signal
import sys
import threading
import time
from collections.abc import Callable, Hashable
from pathlib import Path

import zenoh

from pvp4real.common import topics, transport
from pvp4real.common.config import UserError, parse_or_exit
from pvp4real.common.protocol import DecodeError, M, Scene, SceneEnd, Status, decode, encode
from pvp4real.common.ratelog import RateLimitedLog
from pvp4real.common.recording import Recorder
from pvp4real.common.sim.evaluate import eval_seed, per_hazard
from pvp4real.common.sim.nav import hazard_verdicts
from pvp4real.teleop.client import ZenohSink, load_devices, run_client
from pvp4real.teleop.device import DeviceInput, DeviceUnavailableError, InputDevice, make_device
from pvp4real.teleop.eval_config import EvalLiveConfig
from pvp4real.teleop.eval_results import Results, Trial

log = logging.getLogger("pvp4real.teleop")
PAD_WAIT_S = 3.0  # a pad must report its state this soon after it is opened
SLOW_START_S = 5.0  # after *start*, say why the robot does not drive yet once this has passed
SCENE_TIMEOUT_S = 30.0  # world scoring: a robot that starts no new episode this long after a Scene is no fake one
TRIAL_SCHEMA = {"type": "object", "properties": {"subtask": {"type": "string"}, "trial": {"type": "integer"},
                                                 "outcome": {"type": "string"}, "reason": {"type": "string"},
                                                 "corridor": {"type": "integer"}, "hazard": {"type": "integer"}}}


class SessionError(UserError):
    """The session cannot run: no pad, no robot, a learning policy, a results folder of other settings."""


def results_folder(cfg: EvalLiveConfig) -> Path:
    return Path(cfg.results_dir or f"evals/{cfg.robot}-{cfg.task}")


def next_record(folder: Path) -> Path:
    """A new MCAP file per start: an interrupted session's record stays as it was left."""
    n = 1 + sum(1 for _ in folder.glob("session-*.mcap"))
    return folder / f"session-{n:03d}.mcap"


class RobotLink:
    """The robot's newest Status and the fake world's SceneEnd answers, from Zenoh callbacks; Scenes out."""

    def __init__(self, session: zenoh.Session, robot: str, recorder: Recorder) -> None:
        self.robot, self.recorder = robot, recorder
        self.bad = 0  # malformed Status and SceneEnd messages dropped
        self._bad_log = RateLimitedLog(log)
        self.status: Status | None = None
        self.status_at = -1e18  # monotonic receipt time of `status`
        self.ends: dict[str, SceneEnd] = {}
        self._subs = [session.declare_subscriber(topics.status(robot), self._on_status),
                      session.declare_subscriber(topics.sim_scene_end(robot), self._on_end)]
        self._scene_pub = transport.declare_publisher(session, topics.sim_scene(robot), transport.STATUS)

    def _recorded(self, sample: zenoh.Sample, cls: type[M]) -> M | None:
        """The sample decoded and recorded; a malformed one is dropped, counted in `bad` and logged (rate-limited)."""
        data = sample.payload.to_bytes()
        try:
            msg = decode(data, cls)
        except DecodeError as exc:
            self.bad += 1
            self._bad_log.warning(cls.__name__, "dropped a malformed %s (%d so far): %s", cls.__name__, self.bad, exc)
            return None
        self.recorder.write(str(sample.key_expr), cls.__name__, data)
        return msg

    def _on_status(self, sample: zenoh.Sample) -> None:
        status = self._recorded(sample, Status)
        if status is not None:
            self.status, self.status_at = status, time.monotonic()

    def _on_end(self, sample: zenoh.Sample) -> None:
        end = self._recorded(sample, SceneEnd)
        if end is not None:
            self.ends[end.request] = end

    def send_scene(self, scene: Scene) -> None:
        data = encode(scene)
        self._scene_pub.put(data)
        self.recorder.write(topics.sim_scene(self.robot), "Scene", data)

    def wait_status(self, timeout: float, stop: threading.Event) -> Status:
        deadline = time.monotonic() + timeout
        while self.status is None and time.monotonic() < deadline and not stop.is_set():
            time.sleep(0.05)
        if self.status is None:
            raise SessionError(f"no Status from robot {self.robot} within {timeout:.0f} s: start its actor (pvp4real "
                               f"actor --robot {self.robot} --weights RUN --frozen) on the same network")
        return self.status

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._scene_pub.undeclare()


@dataclasses.dataclass
class Running:
    """The trial in progress."""

    subtask: str
    trial: int
    request: str
    seed: int
    started: float = 0.0  # monotonic, when the robot began to drive it
    steps0: int = 0
    episode0: str = ""  # the robot's episode when the trial began (a fake robot starts a new one for its Scene)
    corridor: int = 0  # the sub-task's run it is (its seed's index): one per trial, or several trials in one
    hazard: int = 0  # the corridor's hazard in progress, in the order met (verdicts so far in this corridor)
    by_hazard: bool = False  # a trial per hazard met (nav static, dynamic), else one per corridor


class Scorer:
    """The trial protocol, stepped at every poll of the pad: what to send, when a trial starts and ends."""

    def __init__(self, cfg: EvalLiveConfig, results: Results, link: RobotLink, recorder: Recorder,
                 say: Callable[[str], None], done: threading.Event) -> None:
        self.cfg, self.results, self.link, self.recorder, self.say = cfg, results, link, recorder, say
        self.world = cfg.score == "world"
        self.phase = "arming" if self.world else "setup"
        self.presses: collections.deque[str] = collections.deque()
        self.running: Running | None = None
        self.released_at = time.monotonic()
        self.prompted: tuple[str, int] | None = None
        self.slow_said = False
        self.done = done  # set once every trial is scored (the session's stop)
        self._session_id = secrets.token_hex(3)

    def press(self, what: str) -> None:
        self.presses.append(what)

    def step(self, state: DeviceInput, now: float) -> DeviceInput:
        """Advances the protocol on the pad's state; returns the state to send (held stopped between trials)."""
        presses = [self.presses.popleft() for _ in range(len(self.presses))]
        if self.phase == "setup":
            self._setup(state, presses, now)
        elif self.phase == "arming":
            self._arming(state, now)
        elif self.phase == "running":
            self._running(state, presses, now)
        between = self.phase in ("setup", "done") and not state.engaged
        if between or not (self.world or state.connected):  # the scene is being set, or the pad is gone
            return dataclasses.replace(state, estop=True)
        return state

    # ------------------------------------------------------------------ phases
    def _setup(self, state: DeviceInput, presses: list[str], now: float) -> None:
        upcoming = self._upcoming()
        if upcoming is None:
            return
        if self.prompted != upcoming:
            self.prompted = upcoming
            corridor = " (a new corridor: a trial per hazard met)" if per_hazard(self.cfg.task, upcoming[0]) else ""
            self.say(f"{upcoming[0]} trial {upcoming[1] + 1}/{self.cfg.trials}{corridor}: set the scene, then press "
                     f"start ({self._names()})")
        if "start" not in presses:
            return
        why = self._not_ready(state)
        if why:
            self.say(f"start ignored: {why}")
        else:
            self.phase, self.released_at, self.slow_said = "arming", now, False

    def _not_ready(self, state: DeviceInput) -> str:
        """Why a trial cannot start now ("" when it can)."""
        status = self.link.status
        if state.engaged or state.estop or status is None or status.mode != "stopped":
            return "let go of the deadman, clear the e-stop and wait for the robot to stop"
        if not status.frozen or status.policy_hash != self.results.policy.get("hash"):
            return (f"the robot no longer runs the frozen policy {self.results.policy.get('hash')} (now "
                    f"{status.policy_hash or 'random'}, {'frozen' if status.frozen else 'learning'})")
        return ""

    def _arming(self, state: DeviceInput, now: float) -> None:
        upcoming = self._upcoming()
        if upcoming is None:
            return
        status = self.link.status
        if state.engaged and not self.world:
            self.phase = "setup"  # the person drives again: the scene is not set yet
            return
        if status is not None and status.mode == "agent" and self.link.status_at > self.released_at:
            self._begin(*upcoming, now, status)
        elif now - self.released_at > SLOW_START_S and not self.slow_said:
            self.slow_said = True
            why = f"{status.mode}: {status.reason}" if status is not None else "no Status"
            self.say(f"the robot does not drive its policy yet ({why})")

    def _begin(self, subtask: str, trial: int, now: float, status: Status) -> None:
        by_hazard = per_hazard(self.cfg.task, subtask)
        corridor = self.results.next_corridor(subtask) if by_hazard else trial
        seed = eval_seed(self.cfg.task, subtask, corridor)
        request = f"{self._session_id}-{subtask}-{corridor}"
        self.running = Running(subtask, trial, request, seed, now, status.steps, status.episode, corridor,
                               by_hazard=by_hazard)
        self.link.send_scene(Scene(robot=self.cfg.robot, t=time.monotonic(), seq=len(self.results.trials) + 1,
                                   request=request, subtask=subtask, trial=corridor,
                                   world_seed=eval_seed(self.cfg.task, subtask, 0), episode_seed=seed))
        self.phase = "running"
        if not self.world:
            how = (f" (corridor {corridor + 1}): press success as it passes each obstacle or person, failure at a "
                   f"collision or stall, start at the corridor's end ({self._names()})" if by_hazard else
                   f"; press success or failure ({self._names()})")
            self.say(f"{subtask} trial {trial + 1}: running{how}")

    def _running(self, state: DeviceInput, presses: list[str], now: float) -> None:
        if self._taken_over(state):
            self._score("failure", "takeover", 0.0, now, takeovers=1)
        elif self.world:
            self._world_end(now)
        elif not state.connected:
            self._score("failure", "pad lost", 0.0, now)
        elif state.estop:
            self._score("failure", "e-stop", 0.0, now)
        else:
            pressed = [p for p in presses if p in ("success", "failure", "start")]
            if pressed and pressed[0] == "start":
                self._corridor_end()
            elif pressed:
                self._score(pressed[0], pressed[0], float(pressed[0] == "success"), now)

    def _corridor_end(self) -> None:
        """*start* while a corridor of several trials runs: the robot passed its last hazard."""
        run = self.running
        assert run is not None
        if not run.by_hazard:
            return
        if run.hazard == 0:
            self.say("start ignored: score the hazard in progress first (success or failure)")
            return
        self.say(f"{run.subtask} corridor {run.corridor + 1} ended: {run.hazard} trials scored")
        self._close_run()

    def _taken_over(self, state: DeviceInput) -> bool:
        """The person holds the deadman, or the robot says a person drives it (another teleop, too)."""
        run, status = self.running, self.link.status
        human = status is not None and status.mode == "human" and run is not None and self.link.status_at > run.started
        return (state.engaged and not self.world) or human

    def _world_end(self, now: float) -> None:
        run, status = self.running, self.link.status
        assert run is not None
        end = self.link.ends.get(run.request)
        if end is not None:
            if run.by_hazard:  # the corridor's verdicts, as `pvp4real eval` counts them, up to the trials still due
                verdicts = [(v, float(v == "success")) for v in hazard_verdicts(end.hazards, end.passed, end.outcome)]
            else:
                verdicts = [(end.outcome, end.score)]
            due = self.cfg.trials - sum(t.subtask == run.subtask for t in self.results.trials)
            trials = [self._trial("success" if v == "success" else "failure", v, score, now, i, steps=end.steps,
                                  episode_end=end.outcome) for i, (v, score) in enumerate(verdicts[:max(due, 1)])]
            self._record(trials)
            self._close_run()
        elif now - run.started > SCENE_TIMEOUT_S and status is not None and status.episode == run.episode0:
            raise SessionError(f"robot {self.cfg.robot} started no scene in {SCENE_TIMEOUT_S:.0f} s: --score world "
                               "needs a fake robot (--driver fake); a real one is scored by a person")

    def _score(self, outcome: str, reason: str, score: float, now: float, takeovers: int = 0) -> None:
        """The person's verdict (or a takeover, an e-stop, a lost pad) on the trial in progress. In a corridor of
        several trials a success lets the robot drive on to the next hazard; anything else ends the corridor."""
        run = self.running
        assert run is not None
        self._record([self._trial(outcome, reason, score, now, 0, takeovers)])
        upcoming = self.results.next_trial()
        if run.by_hazard and outcome == "success" and upcoming is not None and upcoming[0] == run.subtask:
            run.trial, run.hazard = upcoming[1], run.hazard + 1
            self.say(f"{run.subtask} trial {run.trial + 1}: running (hazard {run.hazard + 1} of corridor "
                     f"{run.corridor + 1}; start at the corridor's end)")
        else:
            self._close_run()

    def _trial(self, outcome: str, reason: str, score: float, now: float, offset: int, takeovers: int = 0,
               steps: int | None = None, episode_end: str = "") -> Trial:
        """A Trial of the run in progress: its `offset`-th verdict from the hazard in progress."""
        run, status = self.running, self.link.status
        assert run is not None
        if steps is None:
            steps = max(0, (status.steps if status is not None else run.steps0) - run.steps0)
        return Trial(run.subtask, run.trial + offset, outcome, reason, score, takeovers, round(now - run.started, 3),
                     steps, run.seed, self.results.policy.get("hash", ""), corridor=run.corridor,
                     hazard=run.hazard + offset, episode_end=episode_end)

    def _record(self, trials: list[Trial]) -> None:
        self.results.add(*trials)
        for trial in trials:
            self.recorder.write_json("pvp4real/eval/trial", "pvp4real.Trial", TRIAL_SCHEMA, dataclasses.asdict(trial))
            self.say(f"{trial.subtask} trial {trial.trial + 1}: {trial.outcome} ({trial.reason}, "
                     f"{trial.duration_s:.1f} s, {trial.steps} steps)")

    def _close_run(self) -> None:
        """The corridor is over: the robot is held for the next scene."""
        self.running = None
        self.phase = "arming" if self.world else "setup"
        if self._upcoming() is None:
            self.phase = "done"
            self.done.set()

    def _upcoming(self) -> tuple[str, int] | None:
        upcoming = self.results.next_trial()
        if upcoming is None:
            self.phase = "done"
            self.done.set()
        return upcoming

    def _names(self) -> str:
        c = self.cfg.controls
        if self.cfg.device == "keyboard":
            return f"keys {c.key_start} / {c.key_success} / {c.key_failure}"
        if self.cfg.device == "joystick":
            return f"buttons {c.joystick_start} / {c.joystick_success} / {c.joystick_failure}"
        return f"{c.gamepad_start} / {c.gamepad_success} / {c.gamepad_failure}"


class ScoringDevice(InputDevice):
    """The pad as the teleop client sees it, with the protocol in between: the trial buttons go to the Scorer,
    and between trials the robot is held stopped. With world scoring there is no pad: nobody takes over."""

    name = "eval"

    def __init__(self, pad: InputDevice | None, scorer: Scorer, controls: dict[Hashable, str]) -> None:
        self.pad, self.scorer, self.controls = pad, scorer, controls

    def hook(self) -> None:
        target = getattr(self.pad, "mapper", self.pad)
        if target is not None:
            target.on_press = self._pressed

    def _pressed(self, control: Hashable) -> None:
        if control in self.controls:
            self.scorer.press(self.controls[control])

    def connect(self) -> None:
        """The pad was opened by `open_pad`."""

    def poll(self, timeout: float) -> DeviceInput:
        if self.pad is None:
            time.sleep(max(0.0, timeout))
            state = DeviceInput(connected=True, detail="world scoring: no pad")
        else:
            state = self.pad.poll(timeout)
        return self.scorer.step(state, time.monotonic())

    def close(self) -> None:
        if self.pad is not None:
            self.pad.close()


def controls_of(cfg: EvalLiveConfig) -> dict[Hashable, str]:
    c = cfg.controls
    names = {"gamepad": (c.gamepad_start, c.gamepad_success, c.gamepad_failure),
             "joystick": (c.joystick_start, c.joystick_success, c.joystick_failure),
             "keyboard": (c.key_start, c.key_success, c.key_failure)}.get(cfg.device, ())
    return dict(zip(names, ("start", "success", "failure"), strict=False))


def open_pad(cfg: EvalLiveConfig, stop: threading.Event) -> InputDevice | None:
    """The person's pad, opened and reporting; SessionError (one line) when there is none."""
    if cfg.score == "world":
        return None
    try:
        pad = make_device(cfg)
        pad.connect()
    except DeviceUnavailableError as exc:
        raise SessionError(f"no teleop pad for a live session: {exc}") from None
    deadline = time.monotonic() + PAD_WAIT_S
    state = pad.poll(0.05)
    while not state.connected and time.monotonic() < deadline and not stop.is_set():
        state = pad.poll(0.05)
    if not state.connected:
        pad.close()
        raise SessionError(f"no teleop pad for a live session: {cfg.device}: {state.detail or 'not connected'} "
                           f"(plug one in, or --device joystick|keyboard)")
    return pad


def run(cfg: EvalLiveConfig, session: zenoh.Session, stop: threading.Event,
        say: Callable[[str], None] = print) -> Results:
    """One session until every trial is scored or `stop`; the results so far in any case."""
    folder = results_folder(cfg)
    folder.mkdir(parents=True, exist_ok=True)
    results = Results(cfg, folder)
    pad = open_pad(cfg, stop)
    with Recorder(next_record(folder)) as recorder:
        link = RobotLink(session, cfg.robot, recorder)
        try:
            _check_robot(results, link.wait_status(cfg.wait_actor_s, stop), cfg)
            if results.resumed:
                say(f"resuming {results.path}: {results.resumed} trials scored")
            scorer = Scorer(cfg, results, link, recorder, say, stop)
            device = ScoringDevice(pad, scorer, controls_of(cfg))
            device.hook()
            _serve(cfg, session, device, stop, recorder)
        finally:
            link.close()
    results.save()
    return results


def _check_robot(results: Results, status: Status, cfg: EvalLiveConfig) -> None:
    if not status.frozen:
        raise SessionError(f"robot {cfg.robot} drives a learning policy: restart its actor with --weights RUN "
                           "--frozen, so every trial scores one policy")
    results.check_policy(status.policy_source, status.policy_hash)


def _serve(cfg: EvalLiveConfig, session: zenoh.Session, device: ScoringDevice, stop: threading.Event,
           recorder: Recorder) -> None:
    """The teleop client with the scoring device, until the last trial is scored or `stop` (Ctrl-C)."""
    client_cfg = dataclasses.replace(cfg, record="", dry_run=False)
    run_client(client_cfg, session, device, stop, sink=ZenohSink(session, cfg.robot, recorder))


def main(cfg: EvalLiveConfig) -> int:
    load_devices()
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        with transport.open_session(cfg) as session:
            results = run(cfg, session, stop, say=lambda line: print(line, flush=True))
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
    print(results.table())
    print(f"wrote {results.path}")
    if results.next_trial() is not None:
        print(f"interrupted: {len(results.trials)} trials scored; the same command resumes", file=sys.stderr)
    return 0


def cli(argv: list[str]) -> int:
    cfg = parse_or_exit(EvalLiveConfig, argv, prog="pvp4real eval")
    return main(cfg)

