"""`pvp4real actor`: the light process on the robot (numpy, torch CPU, zenoh; never SB3 or the learner)."""

from __future__ import annotations

import dataclasses
import logging
import signal
import socket
import sys
import threading
from typing import Any

from pvp4real.actor.config import ActorConfig
from pvp4real.common.config import parse_or_exit
from pvp4real.common.files import write_json_atomic

log = logging.getLogger("pvp4real.actor")
SWITCH_INTERVAL_S = 0.0005


def _install_stop_signals(stop: threading.Event) -> None:
    def handler(signum: int, _frame: Any) -> None:
        stop.set()

    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, handler)


def main(cfg: ActorConfig, stop: threading.Event | None = None, live: bool = False) -> int:
    """Drives the robot until `stop` (or SIGINT/SIGTERM, or `max_steps` ticks); 2 if the driver cannot start.

    `live` (the CLI): a progress line every few seconds and a summary at exit (`actor.live`)."""
    import torch

    import pvp4real.actor.drivers  # noqa: F401 - registers the drivers
    from pvp4real.actor.driver import DriverUnavailableError, make_driver
    from pvp4real.actor.guard import GuardLostError
    from pvp4real.actor.loop import Actor
    from pvp4real.actor.pace import PaceError
    from pvp4real.actor.spool import SpoolLockedError, SpoolUnwritableError
    from pvp4real.actor.weights import read_weights_file
    from pvp4real.common.transport import open_session

    if cfg.weights:
        read_weights_file(cfg.weights, cfg.task)  # a file that cannot drive: one line (UserError), nothing started
    torch.set_num_threads(1)  # one core for inference: the loop must not fight the other processes
    # A Takeover wakes the Zenoh and safety threads while the loop may hold the GIL (rendering, encoding);
    # the default 5 ms switch interval would then be the engage latency's floor.
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    stop = stop or threading.Event()
    _install_stop_signals(stop)
    from pvp4real.actor.live import ActorProgress
    from pvp4real.common.reach import ReachWatch

    cfg = concrete_listen(cfg)
    code = 0
    with open_session(cfg) as session:
        reach = ReachWatch(session, cfg, log).start()  # a peer retries quietly: say when nobody is there
        try:
            driver = make_driver(cfg, session)
            driver.connect()
        except DriverUnavailableError as exc:
            print(f"pvp4real actor: {exc}", file=sys.stderr)
            reach.close()
            return 2
        try:
            actor = Actor(cfg, session, driver)
        except (SpoolLockedError, SpoolUnwritableError) as exc:
            print(f"pvp4real actor: {exc}", file=sys.stderr)
            driver.close()
            reach.close()
            return 2
        reach.ignore(lambda: actor.guard.zid)
        progress = ActorProgress(session, cfg, actor, log).start() if live else None
        try:
            log.info("actor %s: driver %s, task %s, policy %s, %.1f Hz x%.0f; drives with %s", cfg.robot, cfg.driver,
                     cfg.task, cfg.policy, cfg.rate_hz, cfg.speedup, actor.policy.describe())
            actor.run(stop)
        except GuardLostError as exc:
            print(f"pvp4real actor: {exc}; the robot was stopped", file=sys.stderr)
            code = 3
        except PaceError as exc:
            print(f"pvp4real actor: {exc}; the robot was stopped", file=sys.stderr)
            code = 4
        finally:
            reach.close()
            actor.close()
            report = actor.report() if cfg.stats_file else None  # before the driver closes its command log
            driver.close()
            if progress is not None:
                progress.close()
            if report is not None:
                write_json_atomic(cfg.stats_file, report)
    return code


def concrete_listen(cfg: ActorConfig) -> ActorConfig:
    """A peer's listen endpoint with its port fixed now (not the OS's pick at open), so the guard can dial it."""
    if cfg.mode != "peer" or cfg.zenoh_config or (cfg.listen and not any(e.endswith(":0") for e in cfg.listen)):
        return cfg
    listen = [_with_free_port(e) for e in (cfg.listen or ["tcp/127.0.0.1:0"])]
    return dataclasses.replace(cfg, listen=listen)


def _with_free_port(endpoint: str) -> str:
    if not endpoint.endswith(":0") or not endpoint.startswith("tcp/"):
        return endpoint
    host = endpoint[4:].rsplit(":", 1)[0]
    with socket.socket(socket.AF_INET6 if host.startswith("[") else socket.AF_INET) as s:
        s.bind((host.strip("[]"), 0))
        return f"tcp/{host}:{s.getsockname()[1]}"


def cli(argv: list[str]) -> int:
    cfg = parse_or_exit(ActorConfig, argv, prog="pvp4real actor")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s actor %(levelname)s %(message)s")
    return main(cfg, live=True)
