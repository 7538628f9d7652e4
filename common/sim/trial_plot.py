"""Nav trials seen from above: where a policy drove, where the expert drives from the same start, and how the
policy's steering compares with the expert's along each failed trial (`pvp4real eval --plot`, `bench learning
--plot`).

A trial is replayed from its evaluation seed (the same world, the same start, the same noise), so the picture is
of exactly the episodes the table scored. Along the policy's own path the expert's action is what the expert
would command in that state (its memory follows the policy's path): the steering panel shows where the policy
steers late, too little or the wrong way.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from .envs import make_sim, observer
from .evaluate import EXPERT, eval_seed
from .nav import NavSim
from .nav_world import WIDTH_M, X_MAX, X_MIN, ZONES_X

PolicyFn = Callable[[np.ndarray], np.ndarray]
SCENARIOS = ("static", "dynamic")  # the sub-tasks whose failures are worth drawing


@dataclasses.dataclass
class Trial:
    """One replayed episode: the policy's path and actions, the expert's action in each of its states, and the
    expert's own path from the same start."""

    subtask: str
    trial: int
    outcome: str
    passed: list[bool]
    xy: np.ndarray  # (T+1, 2) the policy's path
    actions: np.ndarray  # (T, 2) the policy's (throttle, steer)
    expert_actions: np.ndarray  # (T, 2) the expert's action in the same states
    expert_xy: np.ndarray  # (T', 2) the expert's own path
    boxes: np.ndarray
    bins: np.ndarray
    people: list[np.ndarray]  # per person, (T+1, 2): where they were while the policy drove
    walls: np.ndarray

    @property
    def failed(self) -> bool:
        return self.outcome != "success"


def drive(sim: NavSim, policy_fn: PolicyFn | str, obs_kind: str, seed: int) -> tuple[np.ndarray, ...]:
    """(path, actions, expert actions, people paths) of one episode of `policy_fn` from `seed`."""
    stack = observer("nav", obs_kind, sim)
    obs = stack.reset(sim.reset(seed=seed))
    if hasattr(policy_fn, "reset"):
        policy_fn.reset()
    xy, acts, expert, people = [(sim.robot.x, sim.robot.y)], [], [], [[(p.x, p.y)] for p in sim.world.walkers]
    while not sim.done:
        a_e = sim.expert_action()
        a = a_e if policy_fn == EXPERT else np.asarray(policy_fn(obs), np.float32).reshape(2)
        acts.append(np.clip(a, -1.0, 1.0))
        expert.append(a_e)
        obs = stack.push(sim.step(a))
        xy.append((sim.robot.x, sim.robot.y))
        for track, p in zip(people, sim.world.walkers, strict=True):
            track.append((p.x, p.y))
    return np.array(xy), np.array(acts).reshape(-1, 2), np.array(expert).reshape(-1, 2), [np.array(t) for t in people]


def replay(policy_fn: PolicyFn | str, subtask: str, trial: int, obs_kind: str = "state",
           embodiment: str = "coco") -> Trial:
    """One evaluation trial of `policy_fn` (as `evaluate` ran it) and the expert's own from the same seed."""
    seed = eval_seed("nav", subtask, trial)
    sim = make_sim("nav", embodiment, seed=seed, scenario=subtask)
    sim.camera = obs_kind == "image"
    xy, acts, expert, people = drive(sim, policy_fn, obs_kind, seed)
    w = sim.world
    outcome, passed = str(sim.outcome), list(sim.passed)
    sim.camera = False
    expert_xy = drive(sim, EXPERT, "state", seed)[0]
    return Trial(subtask, trial, outcome, passed, xy, acts, expert, expert_xy, w.boxes.copy(), w.bins.copy(),
                 people, w.walls.copy())


def replay_all(policy_fn: PolicyFn | str, trials: int, obs_kind: str = "state", embodiment: str = "coco",
               subtasks: Sequence[str] = SCENARIOS) -> list[Trial]:
    return [replay(policy_fn, s, t, obs_kind, embodiment) for s in subtasks for t in range(trials)]


def pick(trials: list[Trial], failed: int = 6, succeeded: int = 2) -> list[Trial]:
    """The trials to draw: up to `failed` failures, then up to `succeeded` successes, static first."""
    bad = [t for t in trials if t.failed][:failed]
    good = [t for t in trials if not t.failed][:succeeded]
    return bad + good


def _draw_world(ax, t: Trial) -> None:
    from matplotlib.patches import Circle, Rectangle

    for x0, y0, x1, y1 in t.walls:
        ax.plot([x0, x1], [y0, y1], color="black", lw=1.2)
    for x0, y0, x1, y1 in t.boxes:
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color="tab:brown", alpha=0.8))
    for bx, by, br, _ in t.bins:
        ax.add_patch(Circle((bx, by), br, color="tab:brown", alpha=0.8))
    for track in t.people:
        ax.plot(track[:, 0], track[:, 1], color="tab:purple", lw=1, ls=":")
        ax.add_patch(Circle(tuple(track[-1]), 0.28, color="tab:purple", alpha=0.5))
    for zx in ZONES_X:
        ax.axvline(zx, color="grey", lw=0.5, ls="--")


def _draw_paths(ax, t: Trial) -> None:
    ax.plot(t.expert_xy[:, 0], t.expert_xy[:, 1], color="tab:green", lw=1.5, label="expert from the same start")
    colour = "tab:red" if t.failed else "tab:blue"
    ax.plot(t.xy[:, 0], t.xy[:, 1], color=colour, lw=1.8, label=f"policy ({t.outcome})")
    if t.failed:
        ax.plot(*t.xy[-1], marker="x", color=colour, ms=10, mew=2)
    ax.set(xlim=(X_MIN, X_MAX), ylim=(-0.8, WIDTH_M + 0.8), aspect="equal")
    ax.set_title(f"{t.subtask} trial {t.trial}: {t.outcome}, hazards passed {sum(t.passed)}/{len(t.passed)}",
                 fontsize=9)
    ax.legend(fontsize=7, loc="upper left", ncol=2)


def _draw_steering(ax, t: Trial) -> None:
    x = t.xy[:-1, 0]
    ax.plot(x, t.expert_actions[:, 1], color="tab:green", label="expert (in the policy's state)")
    ax.plot(x, t.actions[:, 1], color="tab:red" if t.failed else "tab:blue", label="policy")
    ax.axhline(0.0, color="grey", lw=0.5)
    for zx in ZONES_X:
        ax.axvline(zx, color="grey", lw=0.5, ls="--")
    ax.set(xlim=(X_MIN, X_MAX), ylim=(-1.05, 1.05), ylabel="steer (+: left, to high y)")
    ax.legend(fontsize=7, loc="lower left")


def draw(trials: list[Trial], path: str | Path, title: str = "") -> Path:
    """One PNG: per trial, the corridor from above with both paths, and the steering of both along it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    chosen = trials or []
    rows = max(1, len(chosen))
    fig, axes = plt.subplots(rows, 2, figsize=(16, 2.3 * rows), squeeze=False,
                             gridspec_kw={"width_ratios": [1.6, 1.0]})
    for (ax_top, ax_steer), t in zip(axes, chosen, strict=False):
        _draw_world(ax_top, t)
        _draw_paths(ax_top, t)
        _draw_steering(ax_steer, t)
    for ax in axes[len(chosen):].ravel():
        ax.set_axis_off()
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=72)
    plt.close(fig)
    return out


def plot_policy(policy_fn: PolicyFn | str, path: str | Path, trials: int = 20, obs_kind: str = "state",
                embodiment: str = "coco", title: str = "") -> list[Trial]:
    """Replays the static and dynamic trials of `policy_fn` and draws the failures (and two successes)."""
    replayed = replay_all(policy_fn, trials, obs_kind, embodiment)
    draw(pick(replayed), path, title)
    return replayed
