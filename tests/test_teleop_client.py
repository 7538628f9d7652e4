"""The takeover client over real Zenoh sessions: immediate changes, re-send rate, release, liveliness."""

from __future__ import annotations

import io
import subprocess
import sys
import time

import numpy as np
import pytest

from pvp4real.common import topics, transport
from pvp4real.teleop.client import PrintSink
from pvp4real.teleop.config import TeleopConfig
from tests.system_helpers import wait_for
from tests.teleop_helpers import WAIT_S, ClientThread, ScriptedDevice, TakeoverInbox


def teleop_cfg(**kwargs) -> TeleopConfig:
    return TeleopConfig(robot="r0", device="scripted", **kwargs)


def start(sessions, hub, **kwargs):
    listener = sessions(listen=[hub])
    inbox = TakeoverInbox(listener)
    device = ScriptedDevice()
    teleop_session = sessions(connect=[hub])
    client = ClientThread(teleop_cfg(**kwargs), teleop_session, device)
    assert device.connected.wait(WAIT_S)
    inbox.wait_for(lambda m: not m.engaged)  # the link is up: the resend of the initial state arrives
    return listener, inbox, device, client


def test_an_engage_is_published_at_once_with_the_person_action(sessions, hub) -> None:
    _, inbox, device, client = start(sessions, hub)
    device.push(engaged=True, action=(0.5, -0.25))
    msg = inbox.wait_for(lambda m: m.engaged)
    np.testing.assert_allclose(msg.a_h, [0.5, -0.25])
    assert msg.device == "scripted" and msg.robot == "r0" and not msg.estop
    device.push(engaged=False, action=(0.5, -0.25))
    msg = inbox.wait_for(lambda m: not m.engaged)
    np.testing.assert_allclose(msg.a_h, [0.0, 0.0])  # released: the person's action no longer counts
    stats = client.stop()
    assert stats.changes >= 3


@pytest.mark.slow
def test_the_state_is_resent_at_the_configured_rate_while_nothing_changes(sessions, hub) -> None:
    _, inbox, device, client = start(sessions, hub, rate_hz=40.0)
    device.push(engaged=True, action=(0.1, 0.0))
    inbox.wait_for(lambda m: m.engaged)
    arrivals = [inbox.messages.get(timeout=WAIT_S)[0] for _ in range(41)]
    client.stop()
    gaps = np.diff(arrivals)
    # the resend period is 25 ms; a loaded CI box delays some, so check the median, not the tail
    assert 0.015 < float(np.median(gaps)) < 0.05, gaps


def test_seq_rises_and_actions_are_clamped_into_range(sessions, hub) -> None:
    _, inbox, device, client = start(sessions, hub)
    device.push(engaged=True, action=(3.0, float("nan")))
    msg = inbox.wait_for(lambda m: m.engaged)
    np.testing.assert_allclose(msg.a_h, [1.0, 0.0])
    later = inbox.next()
    assert later.seq > msg.seq
    client.stop()


def test_a_disconnected_device_is_sent_released_even_if_it_claims_engaged(sessions, hub) -> None:
    _, inbox, device, client = start(sessions, hub)
    device.push(engaged=True, action=(0.3, 0.3))
    inbox.wait_for(lambda m: m.engaged)
    device.push(engaged=True, action=(0.3, 0.3), connected=False)
    inbox.wait_for(lambda m: not m.engaged)
    for _ in range(5):
        assert not inbox.next().engaged
    client.stop()


def test_an_estop_is_sent_not_engaged(sessions, hub) -> None:
    _, inbox, device, client = start(sessions, hub)
    device.push(engaged=True, action=(0.3, 0.3), estop=True)
    msg = inbox.wait_for(lambda m: m.estop)
    assert not msg.engaged
    client.stop()


def test_stopping_sends_released_and_withdraws_the_liveliness_token(sessions, hub) -> None:
    listener, inbox, device, client = start(sessions, hub, teleop_id="pad-1")
    watch = transport.LivelinessWatch(listener, topics.teleop_alive("*", "*"))
    key = topics.teleop_alive("r0", "pad-1")
    assert watch.wait(lambda alive: key in alive, WAIT_S)
    device.push(engaged=True, action=(0.2, 0.0))
    assert inbox.wait_for(lambda m: m.engaged).teleop == "pad-1"  # every Takeover names its teleop
    stats = client.stop()
    assert device.closed.is_set()
    assert watch.wait(lambda alive: key not in alive, WAIT_S)
    last = inbox.wait_for(lambda m: m.seq == stats.last.seq)  # the last Takeover the client sent has arrived ...
    assert not last.engaged and inbox.messages.empty()  # ... its last word is "released", and nothing after it
    watch.close()


def test_a_dry_run_prints_instead_of_publishing() -> None:
    out = io.StringIO()
    device = ScriptedDevice()
    client = ClientThread(teleop_cfg(dry_run=True), None, device, sink=PrintSink(out, repeat_s=0.05))
    device.push(engaged=True, action=(0.5, 0.0))
    wait_for(lambda: "engaged=True" in out.getvalue() and "re-sent" in out.getvalue(), WAIT_S, "a re-sent engage")
    client.stop()
    text = out.getvalue()
    assert "engaged=True" in text and "a_h=(+0.500, +0.000)" in text and "(change)" in text
    assert "re-sent" in text


@pytest.mark.slow
def test_the_teleop_never_imports_the_actor_or_the_learner() -> None:
    code = (
        "import sys\n"
        "import pvp4real.teleop.main, pvp4real.teleop.client, pvp4real.teleop.display\n"
        "from pvp4real.teleop.client import load_devices\n"
        "load_devices()\n"
        "import pvp4real.bench.teleop\n"
        "bad = sorted(m for m in sys.modules if m.startswith(('pvp4real.actor', 'pvp4real.learner',"
        " 'stable_baselines3')))\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "", out.stdout


@pytest.mark.slow
def test_the_teleop_benchmark_runs_and_writes_its_figures(tmp_path) -> None:
    import json

    from pvp4real.bench import teleop as bench

    out = tmp_path / "teleop.json"
    bench.cli(["--events", "20", "--devices", "joystick", "--json", str(out)])  # speed is the bench's verdict
    (row,) = json.loads(out.read_text())["rows"]
    assert row["events"] == 20 and row["source"].startswith("joystick")
    assert 0 < row["p50_ms"] <= row["p99_ms"] <= row["max_ms"]


@pytest.mark.slow
def test_the_teleop_command_drives_over_the_network_and_releases_on_sigterm(sessions, hub, tmp_path) -> None:
    import os
    import signal

    from pvp4real.teleop.joystick import JS_EVENT_AXIS, JS_EVENT_BUTTON, js_event

    fifo = str(tmp_path / "js0")
    os.mkfifo(fifo)
    writer = os.open(fifo, os.O_RDWR)  # the pad exists before the teleop opens it
    listener = sessions(listen=[hub])
    inbox = TakeoverInbox(listener)
    watch = transport.LivelinessWatch(listener, topics.teleop_alive("r0", "*"))
    proc = subprocess.Popen([sys.executable, "-m", "pvp4real.common.cli", "teleop", "--robot", "r0",
                             "--device", "joystick", "--joystick.path", fifo, "--connect", hub],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert watch.wait(lambda alive: len(alive) == 1, 60)
        os.write(writer, js_event(JS_EVENT_AXIS, 1, -32767) + js_event(JS_EVENT_BUTTON, 5, 1))
        msg = inbox.wait_for(lambda m: m.engaged, 30)
        np.testing.assert_allclose(msg.a_h, [1.0, 0.0], atol=1e-3)
        assert msg.device == "joystick"
        # the default identity: <hostname>-<pid>-<4 hex>, the last chunk of its own liveliness token
        assert msg.teleop.split("-")[-2] == str(proc.pid) and len(msg.teleop.split("-")[-1]) == 4
        assert watch.alive() == {topics.teleop_alive("r0", msg.teleop)}
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0
        assert watch.wait(lambda alive: not alive, WAIT_S)
        newest: list = []  # the last word that arrives is "released"

        def released() -> bool:
            while not inbox.messages.empty():
                newest[:] = [inbox.messages.get()[1]]
            return bool(newest) and not newest[0].engaged

        wait_for(released, WAIT_S, "the teleop's last Takeover, released")
    finally:
        proc.kill()
        out = proc.communicate()[0]
        os.close(writer)
        watch.close()
    assert "stopped (released)" in out


def test_status_reaches_the_display_and_the_record_holds_what_went_both_ways(sessions, hub, tmp_path) -> None:
    from pvp4real.common.protocol import Status, decode, encode
    from pvp4real.common.recording import read_records

    record = tmp_path / "teleop.mcap"
    listener = sessions(listen=[hub])
    inbox = TakeoverInbox(listener)
    device = ScriptedDevice()
    seen = []

    class Spy:  # a display that keeps what it was shown
        def update(self, state, takeover, robot, now):
            seen.append(robot.status)

        def close(self):
            pass

    client = ClientThread(teleop_cfg(record=str(record)), sessions(connect=[hub]), device, display=Spy())
    inbox.wait_for(lambda m: not m.engaged)
    status_pub = transport.declare_publisher(listener, topics.status("r0"), transport.STATUS)
    assert transport.wait_matching(status_pub, WAIT_S)
    status = encode(Status(robot="r0", mode="agent", weights_version=7, steps=3))
    wait_for(lambda: status_pub.put(status) or any(s is not None and s.weights_version == 7 for s in seen), WAIT_S,
             "the Status on the display")  # put again each poll until the display shows it
    client.stop()
    status_pub.undeclare()
    records = list(read_records([record]))
    assert {r.schema for r in records} == {"Takeover", "Status"}
    status = next(r for r in records if r.key == topics.status("r0"))
    assert decode(status.data, Status).weights_version == 7


@pytest.mark.slow
def test_a_device_that_cannot_start_leaves_no_token_and_the_command_says_why(sessions, hub, tmp_path) -> None:
    import pytest

    from pvp4real.teleop.client import run_client
    from pvp4real.teleop.device import DeviceUnavailableError
    from pvp4real.teleop.joystick import LinuxJoystick

    cfg = TeleopConfig(robot="r0", device="joystick")
    cfg.joystick.path = str(tmp_path / "no-such-js")
    listener = sessions(listen=[hub])
    watch = transport.LivelinessWatch(listener, topics.teleop_alive("r0", "*"))
    import threading

    client_session = sessions(connect=[hub])
    with pytest.raises(DeviceUnavailableError, match="no-such-js"):
        run_client(cfg, client_session, LinuxJoystick(cfg), threading.Event())
    # a token declared after it on the same session arrives after any the client declared: then only it is alive
    probe = transport.declare_token(client_session, topics.teleop_alive("r0", "probe"))
    assert watch.wait(lambda alive: topics.teleop_alive("r0", "probe") in alive, WAIT_S)
    assert watch.alive() == {topics.teleop_alive("r0", "probe")}
    probe.undeclare()
    watch.close()
    out = subprocess.run([sys.executable, "-m", "pvp4real.common.cli", "teleop", "--device", "joystick",
                          "--joystick.path", cfg.joystick.path, "--dry-run"], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 2 and "cannot open" in out.stderr


class _OldReadings(ScriptedDevice):
    """A device whose readings are already 1 s old when the client gets them (a read stuck that long)."""

    def poll(self, timeout: float):
        import dataclasses

        state = super().poll(timeout)
        return dataclasses.replace(state, read_at=state.read_at - 1.0)


def test_takeover_t_is_the_reading_time_and_an_old_reading_is_never_sent_engaged(sessions, hub) -> None:
    listener = sessions(listen=[hub])
    inbox = TakeoverInbox(listener)
    device = _OldReadings()
    client = ClientThread(teleop_cfg(), sessions(connect=[hub]), device)
    assert device.connected.wait(WAIT_S)
    inbox.wait_for(lambda m: True)  # the link is up
    pushed = time.monotonic()
    device.push(engaged=True, action=(0.5, 0.5))
    arrivals = []
    while not arrivals or arrivals[-1] < pushed + 1.0:  # a second of engaged readings, each 1 s old
        arrived, msg = inbox.messages.get(timeout=WAIT_S)
        assert not msg.engaged and arrived - msg.t >= 1.0  # released, stamped with the old reading's time
        arrivals.append(arrived)
    stats = client.stop()
    assert stats.stale_readings >= 10 and stats.last is not None and not stats.last.engaged
    # re-sent at the rate from each send: an old reading's time never makes the client send without pause (a
    # client timed from the reading sent thousands in that second); twice the rate leaves room for the change
    # sent at once and for messages in flight at the push
    assert len([a for a in arrivals if a >= pushed]) <= 2 * teleop_cfg().rate_hz
