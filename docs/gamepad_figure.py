"""Draws docs/gamepad.png, the default teleop mapping (run: .venv/bin/python docs/gamepad_figure.py)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.patches import Circle, FancyArrowPatch, FancyBboxPatch

OUT = Path(__file__).with_name("gamepad.png")
BODY, INK, HOT, STOP, OK = "#e9ecef", "#343a40", "#1971c2", "#c92a2a", "#2b8a3e"


def arrow(ax, start, end, color) -> None:
    ax.add_patch(FancyArrowPatch(start, end, arrowstyle="<|-|>", mutation_scale=14, color=color, lw=2))


def label(ax, xy, text_xy, text, color) -> None:
    ax.annotate(text, xy=xy, xytext=text_xy, color=color, fontsize=10.5, ha="center", va="center",
                arrowprops={"arrowstyle": "-", "color": color, "lw": 1.2})


def draw_body(ax) -> None:
    for x in (2.9, 9.1):  # grips, under the body
        ax.add_patch(Circle((x, 1.8), 1.0, fc=BODY, ec=INK, lw=2))
    ax.add_patch(FancyBboxPatch((2.0, 1.6), 8.0, 3.4, boxstyle="round,pad=0.1,rounding_size=1.4", fc=BODY, ec=INK,
                                lw=2))
    ax.add_patch(FancyBboxPatch((2.6, 5.05), 2.0, 0.35, boxstyle="round,pad=0.05", fc="#ced4da", ec=INK))
    ax.add_patch(FancyBboxPatch((7.4, 5.05), 2.0, 0.35, boxstyle="round,pad=0.05", fc=HOT, ec=INK))
    ax.text(3.6, 5.22, "LB", ha="center", va="center", fontsize=9, color=INK)
    ax.text(8.4, 5.22, "RB", ha="center", va="center", fontsize=9, color="white", weight="bold")


def draw_controls(ax) -> None:
    for (x, y), color in (((3.7, 3.8), HOT), ((7.3, 2.6), HOT)):  # sticks
        ax.add_patch(Circle((x, y), 0.62, fc="white", ec=color, lw=2.5))
        ax.add_patch(Circle((x, y), 0.3, fc="#adb5bd", ec=INK))
    arrow(ax, (3.7, 2.95), (3.7, 4.65), HOT)
    arrow(ax, (6.45, 2.6), (8.15, 2.6), HOT)
    for w, h in ((0.7, 0.22), (0.22, 0.7)):  # d-pad (unused by default)
        ax.add_patch(FancyBboxPatch((4.75 - w / 2, 2.6 - h / 2), w, h, boxstyle="round,pad=0.02", fc="#ced4da",
                                    ec=INK))
    for (x, y), name, color in (((8.5, 4.35), "Y", "#adb5bd"), ((9.1, 3.8), "B", STOP), ((7.9, 3.8), "X", "#adb5bd"),
                                ((8.5, 3.25), "A", "#adb5bd")):
        ax.add_patch(Circle((x, y), 0.27, fc=color, ec=INK))
        ax.text(x, y, name, ha="center", va="center", fontsize=9, color="white", weight="bold")
    ax.add_patch(FancyBboxPatch((6.45, 3.75), 0.45, 0.22, boxstyle="round,pad=0.03", fc=OK, ec=INK))


def draw_labels(ax) -> None:
    label(ax, (8.4, 5.4), (8.4, 6.4), "RB (right shoulder): HOLD = you drive\nlet go = the policy drives", HOT)
    label(ax, (3.25, 4.25), (1.6, 6.1), "left stick up/down:\nlinear (forward +)", HOT)
    label(ax, (7.5, 2.0), (6.4, 0.35), "right stick left/right: angular (left +)", HOT)
    label(ax, (9.35, 3.8), (11.3, 3.8), "B / circle:\nE-STOP (latches)", STOP)
    label(ax, (6.68, 3.9), (6.1, 5.75), "Start / options / +:\nclear the e-stop", OK)


def main() -> None:
    fig, ax = plt.subplots(figsize=(9, 5.4), dpi=110)
    ax.set_xlim(-0.2, 12.6)
    ax.set_ylim(-0.2, 7.2)
    ax.set_aspect("equal")
    ax.axis("off")
    draw_body(ax)
    draw_controls(ax)
    draw_labels(ax)
    ax.set_title("pvp4real teleop: default gamepad mapping (SDL names; Xbox, PlayStation, 8BitDo alike)",
                 fontsize=11)
    fig.tight_layout()
    fig.savefig(OUT)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
