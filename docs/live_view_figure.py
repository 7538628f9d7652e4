"""Draws docs/live-view.png from a run's MCAP record: the live view's picture, as the learner draws it at exit.

Run: `.venv/bin/pvp4real demo --task nav --steps 250 --run-dir runs/view`, then
`.venv/bin/python docs/live_view_figure.py runs/view`.
"""

from __future__ import annotations

import argparse
import collections
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from pvp4real.common.protocol import DecodeError, Step, decode
from pvp4real.common.recording import read_records, record_files
from pvp4real.learner.live_view import HISTORY, Shown, render_view

OUT = Path(__file__).with_name("live-view.png")


def history_from_records(paths: Iterable[Path]) -> tuple[list[Shown], np.ndarray | None, np.ndarray | None, str]:
    """The picture's inputs: the last HISTORY Steps of the first robot in the record, its newest frame and box."""
    history: collections.deque = collections.deque(maxlen=HISTORY)
    frame = box = None
    robot = ""
    for rec in read_records(paths, schema="Step"):
        try:
            step = decode(rec.data, Step)
        except DecodeError:
            continue
        robot = robot or step.robot
        if step.robot != robot:
            continue
        history.append(Shown(step.index, step.episode, step.a_n, step.a_h, step.intervened, step.weights_version))
        frame = step.rgb if step.rgb is not None else frame
        box = step.box if step.box is not None else box
    return list(history), frame, box, robot


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path, help="a run folder holding record-*.mcap")
    parser.add_argument("--out", type=Path, default=OUT, help="the PNG to write")
    args = parser.parse_args()
    history, frame, box, robot = history_from_records(record_files(args.run_dir))
    if not history:
        raise SystemExit(f"{args.run_dir}: its record holds no Step")
    render_view(history, frame, box, args.out, robot)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
