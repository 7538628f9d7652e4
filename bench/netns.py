"""Robots on hosts of their own: network namespaces joined to this one by veth pairs (root only).

Each robot gets a namespace with its own loopback, one veth pair to this (the laptop's) namespace, a /30 of
10.213.0.0/16 assigned only to that pair, and, for every process started in it, a private /dev/shm: Zenoh
carries messages of 3 KB and more through shared memory between processes of one host, so without it big
payloads would never cross the link. `shape` puts tbf (optionally with an fq_codel child) on both ends of a
pair, the two directions of a link. Everything made is removed by `close` (use `with LaptopAndRobots()`).
"""

from __future__ import annotations

import itertools
import os
import random
import shutil
import subprocess
from dataclasses import dataclass, field

PREFIX = "10.213"  # the /16 the veths' /30s come from; no address outside the veths made here is ever used
TOOLS = ("ip", "tc", "unshare", "mount")
_instances = itertools.count()


def why_unavailable() -> str:
    """Why namespaces cannot be made here ("" when they can)."""
    if os.geteuid() != 0:
        return "network namespaces and veth pairs need root"
    missing = [t for t in TOOLS if shutil.which(t) is None]
    return f"no {', '.join(missing)} command (iproute2, util-linux)" if missing else ""


def sh(*argv: str) -> None:
    run = subprocess.run(list(argv), capture_output=True, text=True)
    if run.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)}: {run.stderr.strip() or run.returncode}")


def _used_subnets() -> set[str]:
    out = subprocess.run(["ip", "-o", "-4", "addr"], capture_output=True, text=True).stdout
    return {word.rsplit(".", 1)[0] for word in out.split() if word.startswith(PREFIX + ".")}


@dataclass
class RobotHost:
    """One robot's namespace: `addr` is its end of the pair, `laptop` the laptop's end."""

    ns: str
    laptop_if: str
    robot_if: str
    laptop: str
    addr: str

    def command(self, argv: list[str]) -> list[str]:
        """`argv` run inside the namespace with a fresh, private /dev/shm."""
        script = 'mount -t tmpfs -o size=512m tmpfs /dev/shm && exec "$@"'
        return ["ip", "netns", "exec", self.ns, "unshare", "--mount", "--propagation", "private",
                "sh", "-c", script, "sh", *argv]


@dataclass
class LaptopAndRobots:
    """The laptop is this namespace; `add_robot` makes one robot host each call."""

    tag: str = field(default_factory=lambda: f"pv{os.getpid() % 100000:05d}{next(_instances) % 100:02d}")
    robots: list[RobotHost] = field(default_factory=list)

    def __enter__(self) -> LaptopAndRobots:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def add_robot(self) -> RobotHost:
        i = len(self.robots)
        ns = f"{self.tag}{i}"
        host = RobotHost(ns=ns, laptop_if=f"{ns}l", robot_if=f"{ns}r", laptop="", addr="")
        self.robots.append(host)  # before anything exists: close() removes whatever part was made
        sh("ip", "netns", "add", ns)
        sh("ip", "link", "add", host.laptop_if, "type", "veth", "peer", "name", host.robot_if)
        sh("ip", "link", "set", host.robot_if, "netns", ns)
        used = _used_subnets()
        block = next(b for b in random.sample(range(1 << 14), 64)
                     if f"{PREFIX}.{b >> 6}.{(b & 63) * 4}" not in used)
        base = f"{PREFIX}.{block >> 6}"
        low = (block & 63) * 4
        host.laptop, host.addr = f"{base}.{low + 1}", f"{base}.{low + 2}"
        sh("ip", "addr", "add", f"{host.laptop}/30", "dev", host.laptop_if)
        sh("ip", "link", "set", host.laptop_if, "up")
        inside = ("ip", "netns", "exec", ns)
        sh(*inside, "ip", "addr", "add", f"{host.addr}/30", "dev", host.robot_if)
        sh(*inside, "ip", "link", "set", host.robot_if, "up")
        sh(*inside, "ip", "link", "set", "lo", "up")
        # the other robots' pairs (a fleet's router listens on the first pair's laptop end), and nothing else
        sh(*inside, "ip", "route", "add", f"{PREFIX}.0.0/16", "via", host.laptop)
        return host

    def shape(self, rate_mbit: float, queue: str = "fifo", latency_ms: float = 100.0) -> None:
        """tbf at `rate_mbit` on both ends of every robot's pair (0: unshaped); `queue` "fq_codel" puts an
        fq_codel under the tbf (as mac80211 queues per station), "fifo" leaves tbf's own byte FIFO of
        `latency_ms` at that rate."""
        if rate_mbit <= 0:
            return
        burst = max(16_000, int(rate_mbit * 1e6 / 8 / 250))  # 4 ms of the rate, at least a few packets
        for host in self.robots:
            for prefix, dev in (((), host.laptop_if), (("ip", "netns", "exec", host.ns), host.robot_if)):
                sh(*prefix, "tc", "qdisc", "replace", "dev", dev, "root", "handle", "1:", "tbf", "rate",
                   f"{rate_mbit}mbit", "burst", str(burst), "latency", f"{latency_ms}ms")
                if queue == "fq_codel":
                    try:
                        sh(*prefix, "tc", "qdisc", "add", "dev", dev, "parent", "1:1", "handle", "10:", "fq_codel")
                    except RuntimeError as exc:
                        raise RuntimeError(f"this kernel has no fq_codel qdisc (sch_fq_codel): {exc}") from None

    def close(self) -> None:
        for host in self.robots:
            subprocess.run(["ip", "link", "del", host.laptop_if], capture_output=True)  # removes both ends
            subprocess.run(["ip", "netns", "del", host.ns], capture_output=True)
        self.robots.clear()
