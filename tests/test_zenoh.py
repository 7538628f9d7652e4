"""Messages over real Zenoh sessions on 127.0.0.1: peer to peer, through a router, and liveliness."""

from __future__ import annotations

import queue

import pytest
import zenoh

from pvp4real.common import protocol as p
from pvp4real.common import topics, transport
from tests.messages import examples
from tests.test_protocol import assert_same

STREAMS = {
    "Step": (topics.step("r0"), transport.STEP),
    "Takeover": (topics.takeover("r0"), transport.TAKEOVER),
    "Weights": (topics.weights("default"), transport.WEIGHTS),
    "Status": (topics.status("r0"), transport.STATUS),
    "SimState": (topics.sim_state("r0"), transport.SIM_STATE),
}
WAIT_S = 10.0


def subscribe(session: zenoh.Session, key: str) -> tuple[zenoh.Subscriber, queue.Queue]:
    inbox: queue.Queue = queue.Queue()
    sub = session.declare_subscriber(key, lambda s: inbox.put((str(s.key_expr), s.payload.to_bytes())))
    return sub, inbox


def send_and_receive(pub_session: zenoh.Session, sub_session: zenoh.Session, name: str, sub_key: str) -> p.Message:
    key, qos = STREAMS[name]
    msg = examples()[name]
    sub, inbox = subscribe(sub_session, sub_key)
    pub = transport.declare_publisher(pub_session, key, qos)
    assert transport.wait_matching(pub, WAIT_S), "no subscriber matched"
    pub.put(p.encode(msg))
    got_key, payload = inbox.get(timeout=WAIT_S)
    assert got_key == key
    pub.undeclare()
    sub.undeclare()
    return p.decode(payload, type(msg))


@pytest.mark.parametrize("name", sorted(STREAMS))
def test_every_message_type_arrives_decoded(sessions, hub, name: str) -> None:
    a = sessions(listen=[hub])
    b = sessions(connect=[hub])
    wildcard = STREAMS[name][0].replace("/r0/", "/*/").replace("/default/", "/*/")
    local = p.decode(p.encode(examples()[name]), p.MESSAGE_TYPES[name])  # JPEG is lossy: compare decoded
    assert_same(send_and_receive(a, b, name, wildcard), local)


def test_a_router_session_relays_between_two_clients(sessions, hub) -> None:
    sessions(mode="router", listen=[hub])
    robot = sessions(mode="client", connect=[hub])
    laptop = sessions(mode="client", connect=[hub])
    got = send_and_receive(robot, laptop, "Takeover", topics.takeover("*"))
    assert_same(got, examples()["Takeover"])


def test_liveliness_token_vanishes_when_its_session_closes(sessions, hub) -> None:
    watcher_session = sessions(listen=[hub])
    watch = transport.LivelinessWatch(watcher_session, topics.robot_alive("*", "*"))
    teleop = sessions(connect=[hub])
    token = transport.declare_token(teleop, topics.robot_alive("r0", "teleop"))
    key = topics.robot_alive("r0", "teleop")
    assert watch.wait(lambda alive: key in alive, WAIT_S)
    teleop.close()
    assert watch.wait(lambda alive: key not in alive, WAIT_S)
    watch.close()
    del token


def test_a_late_watcher_sees_tokens_declared_before_it(sessions, hub) -> None:
    robot = sessions(listen=[hub])
    token = transport.declare_token(robot, topics.robot_alive("r7", "actor"))
    watch = transport.LivelinessWatch(sessions(connect=[hub]), topics.robot_alive("*", "actor"))
    assert watch.wait(lambda alive: topics.robot_alive("r7", "actor") in alive, WAIT_S)
    watch.close()
    del token


def test_wait_matching_times_out_without_a_subscriber(sessions, hub) -> None:
    pub = transport.declare_publisher(sessions(listen=[hub]), topics.status("lonely"), transport.STATUS)
    assert not transport.wait_matching(pub, 0.2)
