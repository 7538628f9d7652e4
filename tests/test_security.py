"""Secure by default: every process listens and connects on loopback unless told
otherwise, and an endpoint beyond loopback without TLS + mTLS + user/password is refused at start
(one line, exit 2) unless `--insecure`, which then warns at start and every minute."""

from __future__ import annotations

import logging
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from pvp4real.bench.netns import LaptopAndRobots, why_unavailable
from pvp4real.common import transport
from pvp4real.common.config import NetConfig
from pvp4real.common.router import router_config
from tests.conftest import free_port
from tests.system_helpers import CLI, interrupt, start, wait_for


@pytest.fixture
def far() -> Iterator[str]:
    """A non-loopback address that is this test's own: a network namespace's end of a veth pair, removed after
    (no other address is ever a target)."""
    why = why_unavailable()
    if why:
        pytest.skip(f"cannot make network namespaces: {why}")
    with LaptopAndRobots() as hosts:
        yield hosts.add_robot().addr


def refused(argv: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *argv], capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)


@pytest.mark.slow
@pytest.mark.parametrize("argv", [
    ["learner", "--listen", "tcp/0.0.0.0:{port}"],
    ["learner", "--mode", "client", "--connect", "tcp/{far}:{port}"],
    ["actor", "--mode", "client", "--connect", "tcp/{far}:{port}", "--max-steps", "3"],
    ["actor", "--listen", "tcp/[::]:{port}", "--max-steps", "3"],
    ["teleop", "--device", "simulated", "--mode", "client", "--connect", "tcp/{far}:{port}"],
    ["teleop", "--device", "simulated", "--multicast-scouting"],
    ["router", "--listen", "tcp/0.0.0.0:{port}"],
    ["learner", "--mode", "client", "--connect", "tls/{far}:{port}"],  # TLS alone is not enough
], ids=lambda a: " ".join(a[:3]))
def test_an_exposed_endpoint_without_tls_and_auth_is_refused_in_one_line(argv: list[str], tmp_path: Path,
                                                                        far: str) -> None:
    port = free_port()
    run = refused([a.format(port=port, far=far) for a in argv] + (["--run-dir", str(tmp_path / "run")]
                                                          if argv[0] == "learner" else []))
    lines = run.stderr.strip().splitlines()
    assert run.returncode == 2, run.stderr[-2000:]
    assert len(lines) == 1 and "refusing to start" in lines[0] and "--insecure" in lines[0], run.stderr
    assert lines[0].startswith(f"pvp4real {argv[0]}: ")
    assert not (tmp_path / "run").exists()  # refused before anything was made


@pytest.mark.slow
def test_the_actor_with_insecure_runs_and_warns(tmp_path: Path, far: str) -> None:
    """A peer's connect endpoint is retried in the background: the actor runs its steps and says it is exposed
    (a peer dialling another machine must listen beyond loopback, or nothing routes the teleop to it)."""
    run = subprocess.run([*CLI, "actor", "--connect", f"tcp/{far}:{free_port()}", "--insecure",
                                "--listen", f"tcp/0.0.0.0:{free_port()}",
                                "--max-steps", "3", "--speedup", "5"],
                         capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert run.returncode == 0, run.stderr[-2000:]
    warnings = [line for line in run.stderr.splitlines() if "INSECURE" in line]
    assert len(warnings) >= 1 and f"connects to tcp/{far}" in warnings[0], run.stderr[-2000:]


@pytest.mark.slow
@pytest.mark.parametrize("argv", [["learner", "--listen", "tcp/0.0.0.0:{port}", "--insecure"],
                                  ["router", "--listen", "tcp/0.0.0.0:{port}", "--insecure"],
                                  ["teleop", "--device", "simulated", "--listen", "tcp/0.0.0.0:{port}",
                                   "--insecure"]], ids=lambda a: a[0])
def test_insecure_processes_start_and_warn(argv: list[str], tmp_path: Path) -> None:
    log = tmp_path / "out.log"
    extra = ["--run-dir", str(tmp_path / "run")] if argv[0] == "learner" else []
    proc = start([a.format(port=free_port()) for a in argv] + extra, log)
    try:
        text = wait_for(lambda: "INSECURE" in log.read_text() and log.read_text(), 90, "the insecure warning")
        assert "listens on tcp/0.0.0.0" in text and proc.poll() is None  # it runs
    finally:
        interrupt(proc)


def test_defaults_stay_on_loopback() -> None:
    for mode in ("peer", "router"):
        conf = transport.zenoh_config(NetConfig(mode=mode))
        assert transport._endpoints(conf, "listen", mode) == transport.DEFAULT_LISTEN
        assert transport.security_issues(conf, mode) == []
    router = router_config(None)
    assert transport._endpoints(router, "listen", "router") == ["tcp/127.0.0.1:7447"]
    assert transport.security_warning(NetConfig()) == ""
    assert "tcp/0.0.0.0:7447" in transport.security_warning(NetConfig(listen=["tcp/0.0.0.0:7447"], insecure=True))


@pytest.mark.parametrize("endpoint,local", [
    ("tcp/127.0.0.1:7447", True), ("tcp/127.3.2.1:1", True), ("tcp/[::1]:7447", True),
    ("tls/localhost:7447", True), ("unixsock-stream//tmp/zenoh.sock", True), ("tcp/127.0.0.1:7447#iface=lo", True),
    ("tcp/0.0.0.0:7447", False), ("tcp/[::]:0", False), ("tcp/192.168.1.10:7447", False),
    ("udp/10.0.0.1:7447", False), ("tls/laptop.local:7447", False), ("tcp/localhost.evil.example:1", False),
])
def test_loopback_endpoints(endpoint: str, local: bool) -> None:
    assert transport.is_loopback(endpoint) is local


def test_a_peer_given_a_file_without_endpoints_is_exposed_by_zenohs_default(tmp_path: Path) -> None:
    """Zenoh's own default listens on every interface (tcp/[::]:0): a file without listen endpoints is caught."""
    file = tmp_path / "z.json5"
    file.write_text("{}")
    issues = transport.security_issues(transport.zenoh_config(NetConfig(zenoh_config=str(file))), "peer")
    assert issues == ["listens on tcp/[::]:0 without TLS"]


def test_the_warning_repeats_until_the_session_closes(caplog: pytest.LogCaptureFixture) -> None:
    session = transport.open_session(NetConfig())
    with caplog.at_level(logging.WARNING, logger="pvp4real.transport"):
        thread = transport.warn_while_open(session, "INSECURE: test", every_s=0.05)
        wait_for(lambda: sum("INSECURE: test" in r.message for r in caplog.records) >= 3, 30, "three warnings")
        session.close()
        thread.join(10)
    assert not thread.is_alive()
