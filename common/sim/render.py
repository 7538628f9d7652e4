"""Pictures of the fake robot: `pvp4real sim-render --task nav|follow --out FILE.png`.

One PNG per run: the world from above with the robot's path (and the people's), and what the robot saw at a
few moments: RGB and depth frames (nav) or the camera view with the detector's box (follow).
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..obs import DEPTH_MAX_M
from .base import BaseSim
from .envs import make_sim
from .nav_world import RECESS_DEPTH_M, RECESS_WIDTH_M, WIDTH_M, X_MAX, X_MIN
from .snapshot import camera_view, depth_colour

N_SNAPSHOTS = 4


def run_episode(sim: BaseSim, policy: Callable[[BaseSim], np.ndarray]) -> list[dict]:
    """Drives one episode, keeping what the pictures need at every step."""
    log = [_record(sim)]
    while not sim.done:
        sim.step(policy(sim))
        log.append(_record(sim))
    return log


def _record(sim: BaseSim) -> dict:
    r = sim.robot
    entry = {"step": sim.steps, "t": sim.t, "pose": r.pose(), "view": camera_view(sim)}
    if sim.task == "nav":
        entry["people"] = [(p.x, p.y) for p in sim.world.walkers]
        entry["frame"] = {k: v.copy() for k, v in sim.frame.items()}
        entry["nearest"] = _nearest_ahead(sim)
    else:
        entry["person"] = (sim.person.x, sim.person.y)
        entry["box"] = sim.frame["box"].copy()
    return entry


def _nearest_ahead(sim) -> float:
    """Distance to the nearest obstacle or person within 30° of the heading (for picking telling moments)."""
    x, y, th = sim.robot.pose()
    points = [((b[0] + b[2]) / 2, (b[1] + b[3]) / 2) for b in sim.world.boxes]
    points += [(b[0], b[1]) for b in sim.world.bins] + [(p.x, p.y) for p in sim.world.walkers]
    best = math.inf
    for px, py in points:
        d, bearing = math.hypot(px - x, py - y), math.atan2(py - y, px - x) - th
        if abs((bearing + math.pi) % (2 * math.pi) - math.pi) < math.radians(30):
            best = min(best, d)
    return best


def pick_moments(log: list[dict], task: str) -> list[int]:
    """The start, and the moments something is about 1.5-2.5 m ahead (nav) or spread over the episode."""
    n = len(log)
    if task == "follow":
        return sorted({round(float(i)) for i in np.linspace(0, n - 1, N_SNAPSHOTS)})
    near = [i for i, e in enumerate(log) if 1.2 < e["nearest"] < 2.6]
    groups: list[list[int]] = []
    for i in near:
        if groups and i - groups[-1][-1] <= 3:
            groups[-1].append(i)
        else:
            groups.append([i])
    picks = [0, *[g[len(g) // 2] for g in groups][: N_SNAPSHOTS - 1]]
    spare = [int(i) for i in np.linspace(0, n - 1, N_SNAPSHOTS + 2)[1:-1] if int(i) not in picks]
    return sorted(picks + spare[: N_SNAPSHOTS - len(picks)])


# ------------------------------------------------------------------------------------------------ figure
def draw_nav_map(ax, sim, log: list[dict], moments: list[int]) -> None:
    from matplotlib.patches import Circle, Rectangle

    for x0, y0, x1, y1 in sim.world.walls:
        ax.plot([x0, x1], [y0, y1], color="0.2", lw=2)
    for x0, side in sim.world.recesses:
        y = -RECESS_DEPTH_M if side == 0 else WIDTH_M
        ax.add_patch(Rectangle((x0, y), RECESS_WIDTH_M, RECESS_DEPTH_M, color="0.85", zorder=0))
    for (x0, y0, x1, y1), c in zip(sim.world.boxes, sim.world.box_colour, strict=True):
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color=c, ec="k"))
    for (bx, by, br, _), c in zip(sim.world.bins, sim.world.bin_colour, strict=True):
        ax.add_patch(Circle((bx, by), br, color=c, ec="k"))
    for k, person in enumerate(sim.world.walkers):
        path = np.array([e["people"][k] for e in log])
        ax.plot(path[:, 0], path[:, 1], ":", color=person.colours[1], lw=1.5)
        for i in moments:
            px, py = log[i]["people"][k]
            ax.add_patch(Circle((px, py), person.radius, color=person.colours[1], ec="k", alpha=0.8))
    _draw_robot_path(ax, log, moments)
    ax.set_xlim(X_MIN - 0.3, X_MAX + 0.3)
    ax.set_ylim(-RECESS_DEPTH_M - 0.2, WIDTH_M + RECESS_DEPTH_M + 0.2)
    entries = [("line", {"color": "0.2", "lw": 2}, "wall"),
               ("marker", {"marker": "s", "color": "0.6", "mec": "k"}, "obstacle (box, bin)")]
    if sim.world.walkers:
        colour = sim.world.walkers[0].colours[1]
        entries += [("line", {"ls": ":", "color": colour, "lw": 1.5}, "walking person's path"),
                    ("marker", {"marker": "o", "color": colour, "mec": "k"}, "person at snapshot n")]
    _legend(ax, entries + _robot_legend(), below=True)


def draw_follow_map(ax, sim, log: list[dict], moments: list[int]) -> None:
    from matplotlib.patches import Circle

    path = np.array([e["person"] for e in log])
    ax.plot(path[:, 0], path[:, 1], "-", color="tab:orange", lw=2)
    for n, i in enumerate(moments):
        ax.add_patch(Circle(log[i]["person"], sim.person.half_width, color="tab:orange", ec="k"))
        ax.text(log[i]["person"][0] + 0.35, log[i]["person"][1], str(n + 1), fontsize=9, color="tab:orange",
                weight="bold")
    _draw_robot_path(ax, log, moments)
    _frame_the_lot(ax, np.concatenate([path, np.array([e["pose"][:2] for e in log])]))
    _legend(ax, [("line", {"color": "tab:orange", "lw": 2}, "person's path"),
                 ("marker", {"marker": "o", "color": "tab:orange", "mec": "k"}, "person at snapshot n"),
                 *_robot_legend()])


def _robot_legend() -> list[tuple[str, dict, str]]:
    return [("marker", {"marker": ".", "color": "#00ffff", "ms": 8}, "robot's path, start (cyan)"),
            ("marker", {"marker": ".", "color": "#ff00ff", "ms": 8}, "... to end (magenta)"),
            ("line", {"color": "k", "lw": 1.5, "marker": ">"}, "robot's heading at snapshot n")]


def _legend(ax, entries: list[tuple[str, dict, str]], below: bool = False) -> None:
    """A legend from proxy artists: what every colour and marker of the map means."""
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], ls="none", **style) if kind == "marker" else Line2D([], [], **style)
               for kind, style, _ in entries]
    place = ({"loc": "upper center", "bbox_to_anchor": (0.5, -0.12), "ncol": 4} if below
             else {"loc": "upper left", "bbox_to_anchor": (1.01, 1.0)})
    ax.legend(handles, [label for *_, label in entries], fontsize=8, **place)


def _frame_the_lot(ax, points: np.ndarray, pad: float = 1.0, min_ratio: float = 0.45) -> None:
    """Axis limits around the paths, never thinner than `min_ratio` (a straight walk stays readable)."""
    lo, hi = points.min(axis=0) - pad, points.max(axis=0) + pad
    span = hi - lo
    need = np.maximum(span, min_ratio * span[::-1])
    mid = (lo + hi) / 2
    ax.set_xlim(mid[0] - need[0] / 2, mid[0] + need[0] / 2)
    ax.set_ylim(mid[1] - need[1] / 2, mid[1] + need[1] / 2)


def _draw_robot_path(ax, log: list[dict], moments: list[int]) -> None:
    poses = np.array([e["pose"] for e in log])
    ax.scatter(poses[:, 0], poses[:, 1], c=np.arange(len(poses)), cmap="cool", s=6, zorder=3)
    for n, i in enumerate(moments):
        x, y, th = poses[i]
        ax.annotate("", (x + 0.6 * math.cos(th), y + 0.6 * math.sin(th)), (x, y),
                    arrowprops={"arrowstyle": "->", "color": "k", "lw": 1.5}, zorder=4)
        ax.text(x, y - 0.35, str(n + 1), fontsize=9, ha="center", va="top", weight="bold", zorder=5)
    ax.set_aspect("equal")


def make_figure(sim: BaseSim, log: list[dict], title: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    moments = pick_moments(log, sim.task)
    nav = sim.task == "nav"
    fig = plt.figure(figsize=(16, 10.5) if nav else (15, 10), constrained_layout=True)
    grid = fig.add_gridspec(3 if nav else 2, len(moments), height_ratios=[0.8, 1, 1] if nav else [1.7, 1])
    ax = fig.add_subplot(grid[0, :])
    (draw_nav_map if nav else draw_follow_map)(ax, sim, log, moments)
    ax.set_title(title if nav else f"{title}\nbelow: the camera at snapshot n, the detector's box in green "
                 "(centre cx, cy and size w, h as fractions of the image)")
    for n, i in enumerate(moments):
        views = [log[i]["frame"]["rgb"], depth_colour(log[i]["frame"]["depth"])] if nav else [log[i]["view"]]
        for row, image in enumerate(views):
            sub = fig.add_subplot(grid[1 + row, n])
            sub.imshow(image, interpolation="nearest")
            sub.set_title(_caption(sim, log[i], n, row), fontsize=10)
            sub.axis("off")
    return fig


def _caption(sim: BaseSim, entry: dict, n: int, row: int) -> str:
    head = f"{n + 1}: t = {entry['t']:.1f} s"
    if sim.task == "nav":
        return f"{head}, RGB 84x84" if row == 0 else f"{head}, depth (yellow near, blue {DEPTH_MAX_M:.0f} m)"
    cx, cy, w, h, valid = entry["box"]
    box = f"box cx {cx:.2f} cy {cy:.2f} w {w:.2f} h {h:.2f}" if valid > 0.5 else "no detection"
    return f"{head}   {box}"


def cli(argv: list[str]) -> int:
    from ..config import ArgParser
    from .evaluate import SUBTASKS

    parser = ArgParser(prog="pvp4real sim-render", description=__doc__.strip().splitlines()[0],
                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--task", choices=("nav", "follow"), required=True, help="which world")
    parser.add_argument("--out", type=Path, required=True, help="PNG file to write")
    parser.add_argument("--embodiment", choices=("coco", "go2"), default="coco", help="fake robot's profile")
    parser.add_argument("--scenario", default=None, help="train, or an evaluation sub-task: nav: "
                        f"{', '.join(SUBTASKS['nav'])}; follow: {', '.join(SUBTASKS['follow'])} "
                        "(default: train for nav, left_curve for follow)")
    parser.add_argument("--seed", type=int, default=None, help=f"episode seed (default: {DEFAULT_NAV_SEED} for nav, "
                        "0 for follow)")
    args = parser.parse_args(argv)
    scenario = args.scenario or ("train" if args.task == "nav" else "left_curve")
    if scenario not in ("train", *SUBTASKS[args.task]):
        parser.error(f"--scenario {scenario}: {args.task} has train, {', '.join(SUBTASKS[args.task])}")
    seed = args.seed if args.seed is not None else (DEFAULT_NAV_SEED if args.task == "nav" else 0)
    sim = make_sim(args.task, args.embodiment, seed=seed, scenario=scenario)
    log = run_episode(sim, lambda s: s.expert_action())
    title = (f"{args.task} / {scenario} / {args.embodiment} / seed {seed}: expert, {sim.steps} steps, "
             f"{sim.outcome}")
    fig = make_figure(sim, log, title)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=80)
    print(f"wrote {args.out} ({title})")
    return 0


DEFAULT_NAV_SEED = 3  # a training corridor with an obstacle, a walker and a sudden appearance
