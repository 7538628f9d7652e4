"""Whether two runs recorded the same Steps (run: .venv/bin/python docs/same_run.py RUN_DIR_A RUN_DIR_B).

The paced clock's promise is that a seed gives the same run whatever the machine's speed or load
(docs/how-it-works.md, "The paced clock"); this checks it on what the learners recorded. Every Step of the
two records is compared field by field: its place in its episode, the episode it opens or continues (the
ids themselves differ between runs), the human's and the novice's actions, the takeover flags, the end, and
the observation (the RGB and depth frames as decoded from what travelled, or the follow task's box).
Header fields that carry wall-clock time (t, tick_ms) or a process's identity (robot, teleop, weights
epoch) are left out.
Exit status 0: identical; 1: they differ (the first difference is printed).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from pvp4real.common.protocol import Step, decode
from pvp4real.common.recording import read_records, record_files

FIELDS = ("index", "intervened", "takeover_start", "done", "terminal_reason", "a_n", "a_h", "rgb", "depth", "box")


def recorded_steps(run_dir: Path) -> list[Step]:
    return [decode(r.data, Step) for r in read_records(record_files(run_dir), schema="Step")]


def _value(step: Step, field: str) -> object:
    value = getattr(step, field)
    return value.tobytes() if isinstance(value, np.ndarray) else value


def episode_order(steps: list[Step]) -> list[int]:
    """Each Step's episode as its number in order of appearance: runs name their episodes differently."""
    seen: dict[str, int] = {}
    return [seen.setdefault(s.episode, len(seen)) for s in steps]


def differences(a: list[Step], b: list[Step]) -> list[tuple[int, list[str]]]:
    """(Step number, the fields that differ) for every Step where the runs differ, the count included."""
    found = [(i, [f for f in FIELDS if _value(x, f) != _value(y, f)] + (["episode"] if ea != eb else []))
             for i, (x, y, ea, eb) in enumerate(zip(a, b, episode_order(a), episode_order(b), strict=False))]
    found = [(i, fields) for i, fields in found if fields]
    if len(a) != len(b):
        found.append((min(len(a), len(b)), ["count"]))
    return found


def refused_labels(run_dir: Path) -> int | str:
    """Intervened Steps the learner stored as novice steps: no Takeover it received backed their label
    (`learner/labels.py`); a Takeover that reached the robot but not the learner in time makes runs differ."""
    try:
        return sum(json.loads((run_dir / "stats.json").read_text())["labels"]["forged"].values())
    except (OSError, KeyError, ValueError):
        return "?"


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__.strip().splitlines()[0], file=sys.stderr)
        return 2
    runs = [recorded_steps(Path(d)) for d in argv]
    for d, steps in zip(argv, runs, strict=True):
        print(f"{d}: {len(steps)} Steps, {len(set(s.episode for s in steps))} episodes, "
              f"{sum(s.intervened for s in steps)} intervened, {refused_labels(Path(d))} human labels refused")
    found = differences(*runs)
    if not found:
        print(f"identical: all {len(runs[0])} Steps ({', '.join(FIELDS)}, episode order)")
        return 0
    at, fields = found[0]
    print(f"they differ at {len(found)} Steps, first at Step {at}: {', '.join(fields)}")
    for d, steps in zip(argv, runs, strict=True):
        if at < len(steps):
            s = steps[at]
            print(f"  {d}: seq {s.seq} index {s.index} intervened {s.intervened} a_n {s.a_n} a_h {s.a_h} "
                  f"done {s.done} {s.terminal_reason}")
    return 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
