"""Writes docs/foxglove-layout.json, the Foxglove layout of the live view and of a learner's MCAP record.

Run: .venv/bin/python docs/foxglove_layout.py [ROBOT]  (default robot0, the demo's robot). Topic names are
`common.views`' (the same live and recorded); the layout is Foxglove's classic import format (Layouts >
Import from file), which Foxglove and Lichtblick both read.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

OUT = Path(__file__).with_name("foxglove-layout.json")


def topic(robot: str, stream: str, view: str) -> str:
    return f"pvp4real/robot/{robot}/{stream}/{view}"


def path(name: str, field: str) -> str:
    return f'"{name}".{field}'  # topic names without a leading slash are quoted in message paths


def series(name: str, field: str, label: str) -> dict[str, Any]:
    return {"value": path(name, field), "enabled": True, "timestampMethod": "receiveTime", "label": label}


def layout(robot: str) -> dict[str, Any]:
    step, status = (lambda v: topic(robot, "step", v)), topic(robot, "status", "scalars")
    scalars, link = step("scalars"), step("link")
    plot = {"showLegend": True, "legendDisplay": "top", "isSynced": True, "followingViewWidth": 60,
            "minYValue": -1.05, "maxYValue": 1.05}
    panels = {
        "Image!rgb": {"imageMode": {"imageTopic": step("rgb"), "annotations": {step("box"): {"visible": True}}}},
        "Image!depth": {"imageMode": {"imageTopic": step("depth"), "colorMode": "colormap", "colorMap": "turbo",
                                      "minValue": 0, "maxValue": 8000}},
        "Image!box": {"imageMode": {"imageTopic": step("box_canvas"),
                                    "annotations": {step("box"): {"visible": True}}}},
        "Plot!linear": {**plot, "title": "linear: a_n vs a_h", "paths": [
            series(scalars, "a_n[0]", "a_n (policy)"), series(scalars, "a_h[0]", "a_h (person)")]},
        "Plot!angular": {**plot, "title": "angular: a_n vs a_h", "paths": [
            series(scalars, "a_n[1]", "a_n (policy)"), series(scalars, "a_h[1]", "a_h (person)")]},
        "StateTransitions!mode": {"isSynced": True, "paths": [
            series(scalars, "mode", "Step: agent / human"), series(status, "mode", "Status: agent / human / stopped"),
            series(status, "reason", "why")]},
        "Plot!takeover": {"showLegend": True, "legendDisplay": "top", "isSynced": True, "followingViewWidth": 120,
                          "minYValue": 0, "maxYValue": 1, "paths": [
                              series(link, "takeover_rate", "takeover rate, last 100 Steps (view)"),
                              series(status, "takeover_rate", "takeover rate (robot)")]},
        "Plot!link": {"showLegend": True, "legendDisplay": "top", "isSynced": True, "followingViewWidth": 60, "paths": [
            series(link, "jitter_ms", "arrival gap - sender gap, ms"),
            series(link, "delay_above_min_ms", "one-way delay above its minimum, ms"),
            series(link, "weights_lag", "weights lag (versions)")]},
        "RawMessages!status": {"topicPath": status, "diffEnabled": False, "expansion": "all"},
    }
    cameras = {"first": "Image!rgb", "second": {"first": "Image!depth", "second": "Image!box", "direction": "row"},
               "direction": "column", "splitPercentage": 60}
    plots = {"first": {"first": "Plot!linear", "second": "Plot!angular", "direction": "column"},
             "second": {"first": "StateTransitions!mode",
                        "second": {"first": {"first": "Plot!takeover", "second": "Plot!link", "direction": "row"},
                                   "second": "RawMessages!status", "direction": "row", "splitPercentage": 67},
                        "direction": "column", "splitPercentage": 35},
             "direction": "column", "splitPercentage": 50}
    return {"configById": panels, "globalVariables": {}, "userNodes": {}, "playbackConfig": {"speed": 1.0},
            "layout": {"first": cameras, "second": plots, "direction": "row", "splitPercentage": 38}}


if __name__ == "__main__":
    OUT.write_text(json.dumps(layout(sys.argv[1] if len(sys.argv) > 1 else "robot0"), indent=1) + "\n")
    print(f"wrote {OUT}")
