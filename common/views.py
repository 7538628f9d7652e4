"""Foxglove views of Steps and Statuses: the JSON messages both the MCAP record and the live view carry.

One builder for both, so one Foxglove layout (`docs/foxglove-layout.json`) serves a live learner and a
recorded run. Every view is a plain dict in a Foxglove schema's JSON form (bytes as base64); nothing here
needs the Foxglove SDK. Per Step key `pvp4real/robot/<id>/step`:

| topic | schema | what |
|---|---|---|
| `<key>/scalars` | `pvp4real.StepScalars` | index, a_n, a_h, intervened, mode (agent/human), weights version, box |
| `<key>/rgb` | `foxglove.CompressedImage` | the RGB JPEG exactly as the robot sent it (RGB-D task) |
| `<key>/depth` | `foxglove.RawImage` | the depth PNG-16 decoded losslessly to `16UC1` millimetres (RGB-D task) |
| `<key>/box_canvas` | `foxglove.CompressedImage` | a blank 16:9 frame for the box to be drawn on (box task) |
| `<key>/box` | `foxglove.ImageAnnotations` | the person's box, in the pixels of `rgb` or `box_canvas` |

Per Status key `pvp4real/robot/<id>/status`: `<key>/scalars` (`pvp4real.StatusScalars`: mode and reason,
owner, warning, weights version, takeover rate, loop rate). Foxglove decodes compressed images in the browser
at 8 bits a channel (depth in mm would look near black), hence depth as a `RawImage` `16UC1`, a documented
Image-panel encoding with a colour map.
"""

from __future__ import annotations

import base64
import dataclasses
from typing import Any

import cv2
import msgpack
import numpy as np

MODE_CODES = {"agent": 0, "human": 1, "stopped": 2}  # numeric mode, for a state-transitions plot
CANVAS = (320, 180)  # width, height of the box task's blank frame: the 1280x720 camera's 16:9
BOX_COLOR = {"r": 1.0, "g": 0.55, "b": 0.0, "a": 1.0}
LINE_LOOP = 2  # foxglove.PointsAnnotationType.LINE_LOOP (JSON carries enums as numbers)

_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_NUMBERS = {"type": "array", "items": {"type": "number"}}
COMPRESSED_IMAGE_SCHEMA = {  # foxglove.CompressedImage, JSON encoding (bytes as base64)
    "type": "object", "title": "foxglove.CompressedImage",
    "properties": {"timestamp": _TIME, "frame_id": {"type": "string"},
                   "data": {"type": "string", "contentEncoding": "base64"}, "format": {"type": "string"}},
}
RAW_IMAGE_SCHEMA = {
    "type": "object", "title": "foxglove.RawImage",
    "properties": {"timestamp": _TIME, "frame_id": {"type": "string"}, "width": {"type": "integer"},
                   "height": {"type": "integer"}, "encoding": {"type": "string"}, "step": {"type": "integer"},
                   "data": {"type": "string", "contentEncoding": "base64"}},
}
_POINT = {"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"}}}
_COLOR = {"type": "object", "properties": {c: {"type": "number"} for c in "rgba"}}
IMAGE_ANNOTATIONS_SCHEMA = {
    "type": "object", "title": "foxglove.ImageAnnotations",
    "properties": {"circles": {"type": "array"}, "texts": {"type": "array"}, "points": {"type": "array", "items": {
        "type": "object", "properties": {"timestamp": _TIME, "type": {"type": "integer"},
                                         "points": {"type": "array", "items": _POINT}, "outline_color": _COLOR,
                                         "thickness": {"type": "number"}}}}},
}
STEP_SCALARS_SCHEMA = {
    "type": "object", "title": "pvp4real.StepScalars",
    "properties": {"episode": {"type": "string"}, "index": {"type": "integer"}, "a_n": _NUMBERS, "a_h": _NUMBERS,
                   "intervened": {"type": "boolean"}, "mode": {"type": "string"}, "mode_code": {"type": "integer"},
                   "done": {"type": "boolean"}, "terminal_reason": {"type": "string"},
                   "weights_version": {"type": "integer"}, "tick_ms": {"type": "number"}, "box": _NUMBERS},
}
STATUS_SCALARS_SCHEMA = {
    "type": "object", "title": "pvp4real.StatusScalars",
    "properties": {"mode": {"type": "string"}, "mode_code": {"type": "integer"}, "reason": {"type": "string"},
                   "owner": {"type": "string"}, "warning": {"type": "string"}, "weights_version": {"type": "integer"},
                   "takeover_rate": {"type": "number"}, "tick_hz": {"type": "number"},
                   "tick_p99_ms": {"type": "number"}, "steps": {"type": "integer"}, "spooled": {"type": "integer"},
                   "weights_refused": {"type": "integer"}, "episode": {"type": "string"}},
}


@dataclasses.dataclass(frozen=True)
class View:
    """One Foxglove message: its topic, schema name, JSON schema and JSON object."""

    topic: str
    schema: str
    json_schema: dict[str, Any]
    message: dict[str, Any]


def step_views(key: str, data: bytes, stamp_ns: int) -> list[View]:
    """The Foxglove views of one Step payload as it travelled; call only on a Step that decoded cleanly.

    The JPEG is copied, never re-encoded; the PNG-16 is decoded losslessly (no resampling, no rescaling)."""
    obj: dict[str, Any] = msgpack.unpackb(data, raw=False)
    stamp = {"sec": stamp_ns // 10**9, "nsec": stamp_ns % 10**9}
    robot = str(obj["robot"])
    mode = "human" if obj["intervened"] else "agent"
    scalars = {"episode": obj["episode"], "index": obj["index"], "a_n": _floats(obj["a_n"]),
               "a_h": _floats(obj["a_h"]) if obj["a_h"] else [], "intervened": obj["intervened"], "mode": mode,
               "mode_code": MODE_CODES[mode], "done": obj["done"], "terminal_reason": obj["terminal_reason"],
               "weights_version": obj["weights_version"], "tick_ms": obj["tick_ms"],
               "box": _floats(obj["box"]) if obj["box"] else []}
    views = [View(f"{key}/scalars", "pvp4real.StepScalars", STEP_SCALARS_SCHEMA, scalars)]
    size = CANVAS
    if obj.get("rgb"):
        views.append(View(f"{key}/rgb", "foxglove.CompressedImage", COMPRESSED_IMAGE_SCHEMA, {
            "timestamp": stamp, "frame_id": robot, "data": _b64(obj["rgb"]), "format": "jpeg"}))
        depth = cv2.imdecode(np.frombuffer(obj["depth"], np.uint8), cv2.IMREAD_UNCHANGED)
        views.append(View(f"{key}/depth", "foxglove.RawImage", RAW_IMAGE_SCHEMA, raw_image_16uc1(depth, stamp, robot)))
        size = (depth.shape[1], depth.shape[0])
    elif scalars["box"]:
        views.append(View(f"{key}/box_canvas", "foxglove.CompressedImage", COMPRESSED_IMAGE_SCHEMA, {
            "timestamp": stamp, "frame_id": robot, "data": _canvas_png(), "format": "png"}))
    if scalars["box"]:
        views.append(View(f"{key}/box", "foxglove.ImageAnnotations", IMAGE_ANNOTATIONS_SCHEMA,
                          box_annotation(scalars["box"], size, stamp)))
    return views


def status_views(key: str, status: Any, stamp_ns: int) -> list[View]:
    """The Foxglove view of one decoded `Status`."""
    fields = ("mode", "reason", "owner", "warning", "weights_version", "takeover_rate", "tick_hz", "tick_p99_ms",
              "steps", "spooled", "weights_refused", "episode")
    scalars = {name: getattr(status, name) for name in fields}
    scalars["mode_code"] = MODE_CODES.get(status.mode, -1)
    return [View(f"{key}/scalars", "pvp4real.StatusScalars", STATUS_SCALARS_SCHEMA, scalars)]


def raw_image_16uc1(depth_mm: np.ndarray, stamp: dict[str, int], frame_id: str) -> dict[str, Any]:
    little = np.ascontiguousarray(depth_mm, dtype="<u2")
    return {"timestamp": stamp, "frame_id": frame_id, "width": int(little.shape[1]), "height": int(little.shape[0]),
            "encoding": "16UC1", "step": int(little.shape[1]) * 2, "data": _b64(little.tobytes())}


def box_annotation(box: list[float], size: tuple[int, int], stamp: dict[str, int]) -> dict[str, Any]:
    """The normalised (cx, cy, w, h, valid) box as a closed outline in the pixels of a `size` image."""
    points = []
    if box[4] >= 0.5:
        width, height = size
        x0, x1 = (box[0] - box[2] / 2) * width, (box[0] + box[2] / 2) * width
        y0, y1 = (box[1] - box[3] / 2) * height, (box[1] + box[3] / 2) * height
        points = [{"x": x0, "y": y0}, {"x": x1, "y": y0}, {"x": x1, "y": y1}, {"x": x0, "y": y1}]
    outline = {"timestamp": stamp, "type": LINE_LOOP, "points": points, "outline_color": BOX_COLOR, "thickness": 2.0}
    return {"circles": [], "texts": [], "points": [outline] if points else []}


_CANVAS_B64: list[str] = []


def _canvas_png() -> str:
    """A constant dark frame, encoded once per process."""
    if not _CANVAS_B64:
        ok, buf = cv2.imencode(".png", np.full((CANVAS[1], CANVAS[0], 3), 40, np.uint8))
        if not ok:
            raise RuntimeError("OpenCV could not encode the blank canvas")
        _CANVAS_B64.append(_b64(buf.tobytes()))
    return _CANVAS_B64[0]


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def _floats(array: dict[str, Any]) -> list[float]:
    return [float(x) for x in np.frombuffer(array["data"], dtype=array["dtype"])]
