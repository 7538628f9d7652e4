"""The learner's live Foxglove view: real Zenoh sessions, a real Foxglove server, a protocol client."""

from __future__ import annotations

import base64
import threading
from pathlib import Path
from typing import Any

import cv2
import msgpack
import numpy as np
import pytest

from pvp4real.common import topics, transport
from pvp4real.common.config import ConfigError, parse_or_exit
from pvp4real.common.protocol import Status, Step, encode
from pvp4real.learner.config import LearnerConfig
from pvp4real.learner.live_view import LiveView, check_host
from pvp4real.learner.service import LearnerService
from tests.foxglove_client import FoxgloveClient
from tests.messages import corridor_frame

NAV, FOLLOW = "r0", "r1"


def nav_step(index: int, intervened: bool) -> Step:
    rgb, depth = corridor_frame(index)
    return Step(robot=NAV, t=100.0 + 0.2 * index, seq=index, episode="r0-boot-0", index=index,
                a_n=np.array([0.4, -0.25], np.float32), a_h=np.array([0.9, 0.5], np.float32) if intervened else None,
                intervened=intervened, weights_version=5, tick_ms=1.5, rgb=rgb, depth=depth)


def box_step(index: int) -> Step:
    return Step(robot=FOLLOW, t=50.0 + 0.2 * index, seq=index, episode="r1-boot-0", index=index,
                a_n=np.array([0.1, 0.2], np.float32), weights_version=6,
                box=np.array([0.5, 0.4, 0.2, 0.5, 1.0], np.float32))


def step_topics(robot: str, *views: str) -> list[str]:
    return [f"{topics.step(robot)}/{v}" for v in views]


NAV_TOPICS = [*step_topics(NAV, "scalars", "rgb", "depth", "link"), f"{topics.status(NAV)}/scalars"]
FOLLOW_TOPICS = step_topics(FOLLOW, "scalars", "box_canvas", "box", "link")


class Robots:
    """Two robots' Step and Status publishers on their own session, matched with the view's subscribers."""

    def __init__(self, session: Any) -> None:
        self.pubs = {key: transport.declare_publisher(session, key, qos) for key, qos in (
            (topics.step(NAV), transport.STEP), (topics.step(FOLLOW), transport.STEP),
            (topics.status(NAV), transport.STEP))}
        for pub in self.pubs.values():
            assert transport.wait_matching(pub, 10.0)

    def put(self, key: str, msg: Any) -> bytes:
        data = encode(msg)
        self.pubs[key].put(data)
        return data


@pytest.fixture
def learner(hub: str, sessions: Any, tmp_path: Path) -> Any:
    """A real learner service (navigation task) with the view on, running in a thread."""
    cfg = LearnerConfig(task="nav", view=True, view_port=0, listen=[hub], batch_size=2, device="cpu",
                        run_dir=str(tmp_path / "run"))
    service = LearnerService(cfg, sessions(listen=[hub]), tmp_path / "run")
    stop = threading.Event()
    thread = threading.Thread(target=service.run, args=(stop,), daemon=True)
    thread.start()
    from tests.system_helpers import wait_for

    wait_for(lambda: service.published_version >= 0, 60, "the learner's first weights")  # the lag needs a version
    yield service
    stop.set()
    thread.join(60)
    service.close()


@pytest.mark.slow
def test_every_channel_carries_what_the_robots_sent(learner: Any, hub: str, sessions: Any) -> None:
    """The learner's view, a Foxglove protocol client subscribed to every channel, two robots (the box robot's
    Steps are the wrong task for this learner, which drops them; the view shows what every robot sends)."""
    view = learner.view
    robots = Robots(sessions(connect=[hub]))
    with FoxgloveClient(view.url) as client:
        client.pump(lambda c: c.server_info, 60, "serverInfo")
        # channels appear with their first message: one round to advertise them, one to check
        robots.put(topics.step(NAV), nav_step(0, False))
        robots.put(topics.step(FOLLOW), box_step(0))
        robots.put(topics.status(NAV), Status(robot=NAV, mode="agent"))
        client.pump(lambda c: set(NAV_TOPICS + FOLLOW_TOPICS) <= set(c.channels), 60, "every channel advertised")
        assert {c["topic"]: c["schemaName"] for c in client.channels.values()} == {
            **dict.fromkeys(step_topics(NAV, "rgb"), "foxglove.CompressedImage"),
            **dict.fromkeys(step_topics(FOLLOW, "box_canvas"), "foxglove.CompressedImage"),
            **dict.fromkeys(step_topics(NAV, "depth"), "foxglove.RawImage"),
            **dict.fromkeys(step_topics(FOLLOW, "box"), "foxglove.ImageAnnotations"),
            **dict.fromkeys(step_topics(NAV, "scalars") + step_topics(FOLLOW, "scalars"), "pvp4real.StepScalars"),
            **dict.fromkeys(step_topics(NAV, "link") + step_topics(FOLLOW, "link"), "pvp4real.StepLink"),
            f"{topics.status(NAV)}/scalars": "pvp4real.StatusScalars"}
        client.subscribe(NAV_TOPICS + FOLLOW_TOPICS)

        sent_nav = robots.put(topics.step(NAV), nav_step(1, True))
        robots.put(topics.step(FOLLOW), box_step(1))
        robots.put(topics.status(NAV), Status(robot=NAV, mode="stopped", reason="teleop gone", weights_version=5,
                                              takeover_rate=0.25))
        client.pump(lambda c: c.latest(f"{topics.step(NAV)}/scalars", lambda m: m["index"] == 1)
                    and c.latest(f"{topics.step(FOLLOW)}/scalars", lambda m: m["index"] == 1)
                    and c.latest(f"{topics.status(NAV)}/scalars", lambda m: m["mode"] == "stopped"),
                    60, "the second round")
        client.pump(lambda c: all(c.latest(t) for t in NAV_TOPICS + FOLLOW_TOPICS), 60, "a message on every channel")
    check_nav(client, sent_nav, learner.published_version)
    check_follow(client)
    assert learner.ingest.stats.steps == 2 and learner.ingest.stats.transitions == 1  # the learner had them too


def check_nav(client: FoxgloveClient, sent: bytes, published: int) -> None:
    wire = msgpack.unpackb(sent, raw=False)
    scalars = client.latest(f"{topics.step(NAV)}/scalars", lambda m: m["index"] == 1)
    assert scalars["mode"] == "human" and scalars["intervened"] is True and scalars["weights_version"] == 5
    assert np.allclose(scalars["a_n"], [0.4, -0.25]) and np.allclose(scalars["a_h"], [0.9, 0.5])
    rgb = client.latest(f"{topics.step(NAV)}/rgb")
    assert rgb["format"] == "jpeg" and base64.b64decode(rgb["data"]) == wire["rgb"]  # the JPEG as sent
    depth = client.latest(f"{topics.step(NAV)}/depth")
    png = cv2.imdecode(np.frombuffer(wire["depth"], np.uint8), cv2.IMREAD_UNCHANGED)
    got = np.frombuffer(base64.b64decode(depth["data"]), "<u2").reshape(depth["height"], depth["width"])
    assert depth["encoding"] == "16UC1" and depth["step"] == 2 * depth["width"] and np.array_equal(got, png)
    link = client.latest(f"{topics.step(NAV)}/link")
    assert 0 <= link["learner_weights_version"] <= published and link["weights_lag"] == link[
        "learner_weights_version"] - 5
    assert link["sender_gap_ms"] == pytest.approx(200.0) and link["arrival_gap_ms"] > 0  # Steps 0 and 1, seq 0 -> 1
    status = client.latest(f"{topics.status(NAV)}/scalars", lambda m: m["mode"] == "stopped")
    assert status["reason"] == "teleop gone" and status["mode_code"] == 2 and status["takeover_rate"] == 0.25


def check_follow(client: FoxgloveClient) -> None:
    scalars = client.latest(f"{topics.step(FOLLOW)}/scalars", lambda m: m["index"] == 1)
    assert scalars["mode"] == "agent" and scalars["a_h"] == [] and np.allclose(scalars["box"], [0.5, 0.4, 0.2, 0.5, 1])
    canvas = client.latest(f"{topics.step(FOLLOW)}/box_canvas")
    image = cv2.imdecode(np.frombuffer(base64.b64decode(canvas["data"]), np.uint8), cv2.IMREAD_COLOR)
    assert canvas["format"] == "png" and image.shape == (180, 320, 3)
    (outline,) = client.latest(f"{topics.step(FOLLOW)}/box")["points"]
    corners = [(p["x"], p["y"]) for p in outline["points"]]
    assert np.allclose(corners, [(128, 27), (192, 27), (192, 117), (128, 117)], atol=1e-3)  # (0.4..0.6)x320, ...
    assert outline["type"] == 2  # LINE_LOOP


@pytest.mark.slow
def test_the_picture_is_written_at_close(hub: str, sessions: Any, tmp_path: Path) -> None:
    cfg = LearnerConfig(view=True, view_port=0, listen=[hub])
    live = LiveView(sessions(listen=[hub]), cfg, run_dir=tmp_path)
    robots = Robots(sessions(connect=[hub]))
    for i in range(12):
        robots.put(topics.step(NAV), nav_step(i, intervened=4 <= i < 8))
    from tests.system_helpers import wait_for

    wait_for(lambda: live.tracks[NAV].shown + live.tracks[NAV].skipped >= 12, 60, "the view to see 12 Steps")
    live.close()
    image = cv2.imread(str(tmp_path / "view.png"))
    assert image is not None and image.shape[1] > 600


def test_a_taken_port_is_a_clear_error(hub: str, sessions: Any) -> None:
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        cfg = LearnerConfig(view=True, view_port=taken.getsockname()[1])
        with pytest.raises(RuntimeError, match="choose another --view-port"):
            LiveView(sessions(listen=[hub]), cfg)


def test_a_non_loopback_view_needs_insecure() -> None:
    with pytest.raises(ConfigError, match="insecure"):
        LearnerConfig(view=True, view_host="0.0.0.0").validate()
    with pytest.raises(ConfigError, match="insecure"):
        check_host(LearnerConfig(view_host="192.168.1.5"))
    assert parse_or_exit(LearnerConfig, ["--view", "--view-host", "0.0.0.0", "--insecure"]).view_host == "0.0.0.0"
    check_host(LearnerConfig(view_host="::1"))


@pytest.mark.slow
def test_a_stalled_viewer_does_not_slow_or_lose_ingestion(capsys: pytest.CaptureFixture[str]) -> None:
    """Ingest rate with the view off, on, and on with a client that never reads (one run); no Step lost."""
    from pvp4real.bench.view import print_report, run

    rows = run("follow", 200, 32, rounds=1, progress=lambda line: None)
    assert [r["case"] for r in rows] == ["off", "on", "stalled"]
    capsys.readouterr()
    print_report(rows)
    table = [line.split()[:2] for line in capsys.readouterr().out.splitlines()]  # the bench's report, not shown
    assert all(["median", row["case"]] in table for row in rows), table
    for row in rows:
        assert (row["steps_ingested"], row["gaps"], row["missing_steps"], row["bad"]) == (200, 0, 0, 0), row
    for row in rows[1:]:  # the view kept showing while its one client was stalled
        assert row["view_shown"] > 0, row


def test_the_record_and_the_layout_use_the_views_topics(tmp_path: Path) -> None:
    """One layout serves both: the MCAP record has the view's Step topics and schemas; the layout names no other."""
    import json
    import re

    from pvp4real.common.recording import Recorder, read_records, record_step_for_foxglove
    from pvp4real.common.views import status_views, step_views

    live: dict[str, str] = {}
    with Recorder(tmp_path / "r.mcap") as rec:
        for key, step in ((topics.step(NAV), nav_step(3, True)), (topics.step(FOLLOW), box_step(3))):
            data = encode(step)
            record_step_for_foxglove(rec, key, data)
            live |= {v.topic: v.schema for v in step_views(key, data, 0)}
    recorded = {r.key: r.schema for r in read_records([tmp_path / "r.mcap"])}
    assert recorded == {t: name.removeprefix("pvp4real.") for t, name in live.items()} and len(live) == 6
    live |= {v.topic: v.schema for v in status_views(topics.status(NAV), Status(robot=NAV), 0)}
    live |= dict.fromkeys(step_topics(NAV, "link"), "pvp4real.StepLink")

    layout = json.loads((Path(__file__).parents[1] / "docs" / "foxglove-layout.json").read_text())
    text = json.dumps(layout["configById"])
    named = set(re.findall(r"pvp4real/robot/robot0/[a-z_/]+", text))
    in_views = {re.sub(f"/robot/({NAV}|{FOLLOW})/", "/robot/robot0/", t) for t in live}
    assert named and named <= in_views, named - in_views
    assert {"pvp4real/robot/robot0/step/rgb", "pvp4real/robot/robot0/step/box"} <= named
