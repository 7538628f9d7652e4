"""Shared fixtures: real Zenoh sessions on 127.0.0.1, a free port each, multicast scouting off."""

from __future__ import annotations

import socket
from collections.abc import Callable, Iterator

import pytest
import zenoh

from pvp4real.common.config import NetConfig
from pvp4real.common.transport import open_session


def free_port() -> int:
    """A TCP port nobody listens on right now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


@pytest.fixture(autouse=True, scope="session")
def _private_state_home(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """Actors spool under $XDG_STATE_HOME/pvp4real/spool/<robot> by default (stable across restarts): every test
    process and its children get a fresh one, so no run ever replays a Step another run left behind."""
    import os

    old = os.environ.get("XDG_STATE_HOME")
    os.environ["XDG_STATE_HOME"] = str(tmp_path_factory.mktemp("state-home"))
    yield
    if old is None:
        os.environ.pop("XDG_STATE_HOME", None)
    else:
        os.environ["XDG_STATE_HOME"] = old


@pytest.fixture(autouse=True)
def _one_torch_thread() -> Iterator[None]:
    """Small networks run faster on one thread, and far faster while other processes share the cores."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def hub() -> str:
    """An endpoint for this test alone: the first session listens there, the others connect to it."""
    return endpoint(free_port())


@pytest.fixture
def sessions() -> Iterator[Callable[..., zenoh.Session]]:
    """`open(mode="peer", listen=[...], connect=[...])` opens a session that is closed after the test."""
    opened: list[zenoh.Session] = []

    def open_(mode: str = "peer", listen: list[str] | None = None, connect: list[str] | None = None) -> zenoh.Session:
        session = open_session(NetConfig(mode=mode, listen=listen or [], connect=connect or []))
        opened.append(session)
        return session

    yield open_
    for session in reversed(opened):
        session.close()
