"""A small client of Foxglove's WebSocket protocol (`foxglove.websocket.v1`, named `foxglove.sdk.v1` by the SDK).

Text frames are JSON control messages (`serverInfo`, `advertise`, ...); the client sends `subscribe`; binary
frames with opcode 1 are message data: subscription id (uint32 LE), log time (uint64 LE ns), payload.
"""

from __future__ import annotations

import json
import struct
import time
from typing import Any

from websockets.sync.client import ClientConnection, connect

SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01


class FoxgloveClient:
    """Connects, collects advertised channels, subscribes by topic and decodes JSON message data."""

    def __init__(self, url: str, max_queue: int | None = 64) -> None:
        self._connection = connect(url, subprotocols=[SUBPROTOCOL], max_queue=max_queue, open_timeout=10)
        self.ws: ClientConnection = self._connection.__enter__()
        self.server_info: dict[str, Any] = {}
        self.channels: dict[str, dict[str, Any]] = {}  # topic -> advertised channel
        self._subs: dict[int, str] = {}  # subscription id -> topic
        self.received: list[tuple[str, int, dict[str, Any]]] = []  # (topic, log time, decoded JSON)

    def _handle(self, frame: str | bytes) -> None:
        if isinstance(frame, str):
            msg = json.loads(frame)
            if msg["op"] == "serverInfo":
                self.server_info = msg
            elif msg["op"] == "advertise":
                for channel in msg["channels"]:
                    self.channels[channel["topic"]] = channel
            return
        if frame[0] == MESSAGE_DATA:
            sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
            self.received.append((self._subs[sub_id], log_time, json.loads(frame[13:])))

    def pump(self, until: Any, timeout: float, what: str) -> None:
        """Reads frames until `until(self)` holds; fails with `what` after `timeout` seconds."""
        deadline = time.monotonic() + timeout
        while not until(self):
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
            try:
                self._handle(self.ws.recv(timeout=min(left, 0.5)))
            except TimeoutError:
                continue

    def subscribe(self, topics: list[str]) -> None:
        subs = []
        for topic in topics:
            sub_id = len(self._subs) + 1
            self._subs[sub_id] = topic
            subs.append({"id": sub_id, "channelId": self.channels[topic]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def latest(self, topic: str, where: Any = lambda m: True) -> dict[str, Any] | None:
        for name, _, msg in reversed(self.received):
            if name == topic and where(msg):
                return msg
        return None

    def __enter__(self) -> FoxgloveClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self._connection.__exit__(None, None, None)
