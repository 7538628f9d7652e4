"""Says when a process's configured endpoints reach nobody, instead of running on in silence.

A peer keeps retrying its `connect` endpoints (Zenoh does that; a robot may boot before the laptop), so
nothing fails: without this, an actor pointed at a port where nothing listens drives on with no warning.
`ReachWatch` logs one warning when no peer or router is connected, repeats it every `repeat_s` while that
lasts, and logs once when the link comes up.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Any

from pvp4real.common.config import NetConfig

CHECK_S = 1.0
REPEAT_S = 10.0


def connected(session: Any, ignore: frozenset[str] = frozenset()) -> int:
    """How many Zenoh peers and routers this session is connected to now, less the `ignore`d ids (the actor's
    own guard process is a peer of it, but no sign that the laptop is there)."""
    zids = [*session.info.peers_zid(), *session.info.routers_zid()]
    return sum(str(z) not in ignore for z in zids)


class ReachWatch:
    """A daemon thread that warns while `cfg.connect` is set and the session is connected to nobody."""

    def __init__(self, session: Any, cfg: NetConfig, log: logging.Logger, repeat_s: float = REPEAT_S,
                 first_s: float = 2.0) -> None:
        self.session, self.cfg, self.log = session, cfg, log
        self.repeat_s, self.first_s = repeat_s, first_s
        self.warnings = 0
        self._ignore: list[Any] = []  # callables giving a zid ("" while unknown)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="reach-watch", daemon=True)

    def ignore(self, zid: Any) -> None:
        """Not counted as reaching anyone: a peer of this process's own (the actor's guard), given as a callable
        returning its Zenoh id, read at each check (the guard says its id once it is up)."""
        self._ignore.append(zid)

    def start(self) -> ReachWatch:
        if self.cfg.connect:
            self._thread.start()
        return self

    def _run(self) -> None:
        alone, last_warning, wait = False, -math.inf, self.first_s
        while not self._stop.wait(wait):
            wait, now = CHECK_S, time.monotonic()
            try:
                n = connected(self.session, frozenset(str(z()) for z in self._ignore))
            except Exception:  # a closing session: the process is ending
                return
            if n == 0 and now - last_warning >= self.repeat_s:
                alone, last_warning = True, now
                self.warnings += 1
                self.log.warning("nothing reachable at %s (no Zenoh peer or router connected); still trying: "
                                 "start the other side, or check the address and port", ", ".join(self.cfg.connect))
            elif n and alone:
                alone, last_warning = False, -math.inf
                self.log.info("connected: %d Zenoh peer(s)/router(s) via %s", n, ", ".join(self.cfg.connect))

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
