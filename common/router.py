"""`pvp4real router --config FILE.json5`: a Zenoh router for sites without `zenohd` (which is not on PyPI).

A Python session opened with `mode: "router"` routes peers and clients like zenohd does, with
the same JSON5 config: TLS, user/password and access control included (deploy/zenoh/router.json5, filled
by deploy/fleet.py). It runs until SIGINT or SIGTERM. Without `--config` it listens on loopback only; an endpoint beyond
loopback without TLS + mTLS + user/password is refused unless `--insecure` (common/transport.py).
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from pathlib import Path

import zenoh

from pvp4real.common.config import LINK_BUFFER_KIB
from pvp4real.common.transport import bound_link_buffers, check_exposure, warn_while_open

DEFAULT_LISTEN = ["tcp/127.0.0.1:7447"]


def router_config(config_file: str | Path | None, listen: list[str] | None = None,
                  buffer_kib: int = LINK_BUFFER_KIB) -> zenoh.Config:
    """The file's config in router mode; `listen` (if given) replaces its endpoints; multicast scouting off; each
    link's send buffer bounded to `buffer_kib` unless the file sets its own (the router forwards Weights)."""
    if config_file is not None and not Path(config_file).is_file():
        raise FileNotFoundError(f"no such config file: {config_file}")
    conf = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps("router"))
    if listen or not config_file:
        conf.insert_json5("listen/endpoints", json.dumps(listen or DEFAULT_LISTEN))
    conf.insert_json5("scouting/multicast/enabled", "false")
    bound_link_buffers(conf, buffer_kib)
    return conf


def open_router(config_file: str | Path | None, listen: list[str] | None = None,
                insecure: bool = False, buffer_kib: int = LINK_BUFFER_KIB) -> zenoh.Session:
    """Opens the router session (close it, or use `with`); refuses an exposed config unless `insecure`."""
    conf = router_config(config_file, listen, buffer_kib)
    warning = check_exposure(conf, "router", insecure)
    session = zenoh.open(conf)
    if warning:
        warn_while_open(session, warning)
    return session


def _wait_for_signal() -> None:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    while not stop.wait(1.0):
        pass


def cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="pvp4real router", description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=None, help="Zenoh JSON5 config (e.g. fleet/router/zenoh.json5)")
    parser.add_argument("--listen", action="append", default=None, help="endpoint to listen on (repeatable; "
                        f"replaces the file's; default without a file: {DEFAULT_LISTEN[0]})")
    parser.add_argument("--insecure", action="store_true", help="allow an endpoint beyond loopback without "
                        "TLS + mTLS + user/password (warns every minute)")
    parser.add_argument("--link-buffer-kib", type=int, default=LINK_BUFFER_KIB, help="TCP/TLS send buffer of "
                        "each link in KiB (0: the system's autotuning); bounds the Weights a Takeover waits behind "
                        f"on a shared WiFi hop (default {LINK_BUFFER_KIB}; the file's so_sndbuf wins)")
    args = parser.parse_args(argv)
    if args.link_buffer_kib < 0:
        parser.error("--link-buffer-kib: must be >= 0")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s router %(levelname)s %(message)s")
    try:
        session = open_router(args.config, args.listen, args.insecure, args.link_buffer_kib)
    except (FileNotFoundError, zenoh.ZError, ValueError) as exc:
        from pvp4real.common.cli import zenoh_error_text

        print(f"pvp4real router: {zenoh_error_text(str(exc)) if isinstance(exc, zenoh.ZError) else exc}",
              file=sys.stderr)
        return 2
    with session:
        endpoints = json.loads(router_config(args.config, args.listen).get_json("listen/endpoints"))
        print(f"pvp4real router {session.info.zid()}: listening on {', '.join(map(str, endpoints))}", flush=True)
        _wait_for_signal()
    print("pvp4real router: stopped", flush=True)
    return 0
