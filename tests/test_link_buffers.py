"""Every link's socket buffers are bounded (`link_buffer_kib`), so a Weights stream keeps few bytes queued at a
shared bottleneck in front of the Takeovers; a config file's own values win, 0 leaves the system's autotuning."""

from __future__ import annotations

import json
import queue
from collections.abc import Callable
from pathlib import Path

import zenoh

from pvp4real.common import topics, transport
from pvp4real.common.config import LINK_BUFFER_KIB, NetConfig
from pvp4real.common.router import router_config


def buffers(conf: zenoh.Config) -> dict[str, object]:
    return {key: json.loads(conf.get_json(key)) for key in transport.LINK_BUFFER_KEYS}


def test_every_process_bounds_its_tcp_and_tls_buffers_by_default() -> None:
    want = dict.fromkeys(transport.LINK_BUFFER_KEYS, LINK_BUFFER_KIB * 1024)
    assert buffers(transport.zenoh_config(NetConfig())) == want
    assert buffers(router_config(None)) == want
    assert set(want) == {"transport/link/tcp/so_sndbuf", "transport/link/tcp/so_rcvbuf",
                         "transport/link/tls/so_sndbuf", "transport/link/tls/so_rcvbuf"}


def test_zero_leaves_the_systems_autotuning() -> None:
    assert set(buffers(transport.zenoh_config(NetConfig(link_buffer_kib=0))).values()) == {None}
    assert set(buffers(router_config(None, buffer_kib=0)).values()) == {None}


def test_a_config_files_own_buffer_wins(tmp_path: Path) -> None:
    file = tmp_path / "z.json5"
    file.write_text('{transport: {link: {tls: {so_sndbuf: 65536}}}}')
    got = buffers(transport.zenoh_config(NetConfig(zenoh_config=str(file), link_buffer_kib=16)))
    assert got["transport/link/tls/so_sndbuf"] == 65536
    assert got["transport/link/tls/so_rcvbuf"] == got["transport/link/tcp/so_sndbuf"] == 16 * 1024
    assert buffers(router_config(file))["transport/link/tls/so_sndbuf"] == 65536


def test_a_weights_sized_message_crosses_bounded_links(sessions: Callable[..., zenoh.Session], hub: str) -> None:
    """1.1 MB (nav's q8 Weights) over a link whose buffers are 8 KiB each side arrives whole."""
    listener = sessions(listen=[hub])
    other = sessions(mode="client", connect=[hub])
    inbox: queue.Queue = queue.Queue()
    sub = other.declare_subscriber(topics.weights("default"), lambda s: inbox.put(s.payload.to_bytes()))
    pub = transport.declare_publisher(listener, topics.weights("default"), transport.WEIGHTS)
    assert transport.wait_matching(pub, 10.0)
    payload = bytes(range(256)) * 4300
    pub.put(payload)
    assert inbox.get(timeout=30.0) == payload
    sub.undeclare()
    pub.undeclare()
