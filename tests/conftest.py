"""Shared fixtures: real Zenoh sessions on 127.0.0.1, a free port each, multicast scouting off.

Two speeds: a test marked `slow` may start processes, train and wait on real time; every other test is the
fast tier (`python -m pytest -m "not slow"`), and starting a process in one fails it (`_in_process_only`)."""

from __future__ import annotations

import contextlib
import multiprocessing.process
import os
import platform
import socket
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path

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


# platform caches `uname -p` (a subprocess) on first use; SB3 asks for it in every save: asked once here
platform.platform()

# Every way a test (or the code it calls) could start a process: subprocess (run, Popen, check_output, ...),
# multiprocessing (fork, spawn, forkserver), and the os calls beneath them.
_PROCESS_STARTERS = [(subprocess.Popen, "_execute_child"), (multiprocessing.process.BaseProcess, "start"),
                     *((os, name) for name in ("fork", "forkpty", "posix_spawn", "posix_spawnp", "system")
                       if hasattr(os, name))]


@contextlib.contextmanager
def _in_process_only(item: pytest.Item) -> Iterator[None]:
    """While a fast-tier test (not marked `slow`) sets up, runs or tears down, starting a process fails it:
    the fast tier stays in-process by construction, and the full run checks the marks."""
    if item.get_closest_marker("slow") is not None:
        yield
        return

    def refuse(owner: object, name: str) -> Callable[..., None]:
        def refused(*args: object, **kwargs: object) -> None:
            what = f" {args[1]!r}" if owner is subprocess.Popen and len(args) > 1 else ""  # the command line
            pytest.fail(f"{item.nodeid} starts a process ({getattr(owner, '__name__', owner)}.{name}{what}) but is "
                        "in the fast tier: mark it @pytest.mark.slow, or keep it in-process", pytrace=True)

        return refused

    saved = [(owner, name, getattr(owner, name)) for owner, name in _PROCESS_STARTERS]
    for owner, name, _ in saved:
        setattr(owner, name, refuse(owner, name))
    try:
        yield
    finally:
        for owner, name, original in saved:
            setattr(owner, name, original)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_setup(item: pytest.Item) -> Iterator[None]:
    with _in_process_only(item):
        return (yield)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item: pytest.Item) -> Iterator[None]:
    with _in_process_only(item):
        return (yield)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_teardown(item: pytest.Item, nextitem: pytest.Item | None) -> Iterator[None]:
    with _in_process_only(item):
        return (yield)


@pytest.fixture(autouse=True)
def _private_state_home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Actors spool under $XDG_STATE_HOME/pvp4real/spool/<robot> by default (stable across restarts): every test
    and the processes it starts get a fresh one, so no test ever replays a Step another one left behind."""
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state-home"))


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread() -> Iterator[None]:
    """Small networks run faster on one thread, and far faster while other processes share the cores; for the
    whole session, so that module- and session-scoped fixtures that train (`trained_run`) get it too."""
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


@pytest.fixture(scope="session")
def trained_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A run folder of PVP4Real trained briefly on the follow task (`policy_helpers`), trained once for every
    test that only reads it (deploy and evaluation tests)."""
    from tests.policy_helpers import train_follow_run

    return train_follow_run(tmp_path_factory.mktemp("trained") / "run")
