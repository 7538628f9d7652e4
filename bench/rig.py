"""The multi-process rig of `bench safety` and of the safety tests: an actor on a loopback hub, scripted people.

Real processes: an actor (fake robot, real time) on a fresh router, a scripted person (`person` role: its own
teleop token, Takeovers at 20 Hz) and, as asked, a load: a hostile publisher (`hostile` role: random bytes,
container bombs at each key's size limit, weights with absurd specs and shapes, image decompression bombs, a
takeover flood from other teleops, as fast as it can) or busy-loop processes (`busy` role). The fake robot's
motor register (shared memory) is watched live.

The roles run as `python -m pvp4real.bench.rig person|hostile|busy ...`.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from pvp4real.bench.common import free_endpoint, launch, spawn, stop_process, wait_for

__all__ = ["HOSTILE_KINDS", "Rig", "load", "role", "spawn", "stop_process", "wait_for"]
HOSTILE_KINDS = ("random", "bombs", "weights", "images", "flood")


# ---------------------------------------------------------------------------------------------------------------
# roles (each its own process)


def _session(connect: str) -> Any:
    from pvp4real.common.config import NetConfig
    from pvp4real.common.transport import open_session

    return open_session(NetConfig(connect=[connect]))


def _takeover(robot: str, teleop: str, seq: int, engaged: bool, a_h: tuple[float, float]) -> bytes:
    """A Takeover exactly as protocol.encode writes it (built here: this role needs no OpenCV)."""
    return msgpack.packb({"k": "Takeover", "v": 1, "robot": robot, "t": time.monotonic(), "seq": seq,
                          "engaged": engaged, "a_h": {"dtype": "float32", "shape": [2],
                                                      "data": struct.pack("<2f", *(a_h if engaged else (0, 0)))},
                          "device": "bench", "estop": False, "teleop": teleop, "sim_seq": -1}, use_bin_type=True)


def person(args: argparse.Namespace) -> int:
    """A person holding the deadman: Takeovers at 20 Hz; stdin lines `engage X Y`, `release`, `freeze`,
    `freeze-engage X Y` (that one message engaged with X Y, then released), `quit`.

    `freeze` composes the next Takeover, then stops this process (SIGSTOP) before sending it: after SIGCONT it
    goes out, composed long before (what a teleop frozen between compose and send does). Every send is logged
    to `--log` as `sent_monotonic seq engaged composed_monotonic`."""
    from pvp4real.common import topics, transport

    state: dict[str, Any] = {"engaged": False, "a_h": (0.0, 0.0), "quit": False}
    changed = threading.Event()

    def read_commands() -> None:
        for line in sys.stdin:
            if line.split():
                _command(state, line.split())
                changed.set()
        state.update(quit=True)
        changed.set()

    with _session(args.connect) as session, open(args.log, "w", buffering=1) as log:
        token = transport.declare_token(session, topics.teleop_alive(args.robot, args.teleop))
        pub = transport.declare_publisher(session, topics.takeover(args.robot), transport.TAKEOVER)
        threading.Thread(target=read_commands, daemon=True).start()
        print("ready", flush=True)
        seq = 0
        while not state["quit"]:
            seq += 1
            frozen_a_h = state.pop("frozen_a_h", None)
            freeze = frozen_a_h is not None or state.pop("freeze", False)
            if frozen_a_h is not None:
                state.update(engaged=False)
            engaged = frozen_a_h is not None or bool(state["engaged"])
            data = _takeover(args.robot, args.teleop, seq, engaged, frozen_a_h or state["a_h"])
            composed = time.monotonic()
            if freeze:
                os.kill(os.getpid(), signal.SIGSTOP)  # frozen between compose and send
            pub.put(data)
            log.write(f"{time.monotonic():.6f} {seq} {int(engaged)} {composed:.6f}\n")
            if state.pop("hang", False):
                os.kill(os.getpid(), signal.SIGSTOP)  # the line above is exactly the last Takeover sent
            changed.wait(0.05)
            changed.clear()
        pub.put(_takeover(args.robot, args.teleop, seq + 1, False, (0.0, 0.0)))
        pub.undeclare()
        token.undeclare()
    return 0


def _command(state: dict[str, Any], words: list[str]) -> None:
    if words[0] == "engage":
        state.update(engaged=True, a_h=(float(words[1]), float(words[2])))
    elif words[0] == "release":
        state.update(engaged=False)
    elif words[0] == "freeze":
        state.update(freeze=True)
    elif words[0] == "freeze-engage":  # one engaged message, frozen before it is sent; released after
        state.update(frozen_a_h=(float(words[1]), float(words[2])))  # one key: the loop takes it at once
    elif words[0] == "hang":  # freeze right after the next send (and its log line): a teleop that hangs
        state.update(hang=True)
    elif words[0] == "quit":
        state.update(quit=True)


def hostile_payloads(robot: str, kinds: list[str], bomb_cap: int, seed: int = 0) -> list[tuple[str, bytes]]:
    """(key, payload) pairs of every hostile kind asked for."""
    from pvp4real.common import topics

    rng = np.random.default_rng(seed)
    keys = {"takeover": (topics.takeover(robot), 1024), "step": (topics.step(robot), 1 << 21),
            "status": (topics.status(robot), 4096), "sim": (topics.sim_state(robot), 1 << 18),
            "weights": (topics.weights("default"), 1 << 27)}
    out: list[tuple[str, bytes]] = []
    if "random" in kinds:
        out += [(key, rng.bytes(n)) for key, _ in keys.values() for n in (1, 60, 900, 5000)]
    if "bombs" in kinds:
        for key, limit in keys.values():
            n = min(limit, bomb_cap) - 5
            out.append((key, b"\xdd" + struct.pack(">I", n) + b"\x90" * n))  # n empty arrays
            out.append((key, b"\xdf" + struct.pack(">I", n // 2) + b"\x00\x90" * (n // 2)))  # a map of them
            out.append((key, b"\x91" * (n // 8) + b"\xc0"))  # nested deeper than anything sane
    if "weights" in kinds:
        out += [(keys["weights"][0], data) for data in absurd_weights()]
    if "images" in kinds:
        out += [(keys["step"][0], data) for data in image_bombs(robot)]
    if "flood" in kinds:
        out += [(keys["takeover"][0], _takeover(robot, f"intruder-{i}", 1, True, (-1.0, 1.0))) for i in range(64)]
    return out


def absurd_weights() -> list[bytes]:
    """Weights maps that parse as msgpack but declare impossible networks or arrays."""
    import hashlib

    def msg(spec: dict, params: dict, version: int) -> bytes:
        text = json.dumps(spec, sort_keys=True, separators=(",", ":"))
        return msgpack.packb({"k": "Weights", "v": 1, "robot": "", "t": time.monotonic(), "seq": version,
                              "policy": "default", "version": version, "spec": spec,
                              "spec_hash": hashlib.sha256(text.encode()).hexdigest()[:16], "params": params},
                             use_bin_type=True)

    huge = {"kind": "mlp", "obs_dim": 25, "hidden": [1 << 20, 1 << 20], "act_dim": 2}
    array = {"dtype": "float32", "shape": [0, 1 << 40], "data": b""}
    return [msg(huge, {"mu.0.weight": array}, 1 << 40),
            msg({"kind": "mlp", "obs_dim": 25, "hidden": [256, 256], "act_dim": 2},
                {"mu.0.weight": {"dtype": "float32", "shape": [1 << 31, 1 << 31], "data": b"\0" * 16}}, 1 << 41),
            msg({"kind": "cnn", "channels": [1 << 16] * 8, "observation_shape": [84, 84, 20]},
                {"a": {"dtype": "float32", "shape": [-1, 4], "data": b""}}, 1 << 42),
            msg({"kind": "mlp", "obs_dim": 25, "hidden": [256, 256], "act_dim": 2},
                {"x": {"dtype": "float32", "shape": [10_000] * 6, "data": b""}}, 1 << 43)]


def image_bombs(robot: str) -> list[bytes]:
    """Steps whose images claim to be enormous (PNG / JPEG headers), the first thing a decoder reads."""
    png = b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + struct.pack(">IIBBBBB", 60000, 60000, 16, 0, 0, 0, 0)
    jpeg = b"\xff\xd8\xff\xc0\x00\x11\x08" + struct.pack(">HH", 65000, 65000) + b"\x03" + b"\x00" * 9
    step = {"k": "Step", "v": 1, "robot": robot, "t": 0.0, "seq": 1, "episode": "x", "index": 0,
            "a_n": {"dtype": "float32", "shape": [2], "data": b"\0" * 8}, "a_h": None, "intervened": False,
            "takeover_start": False, "done": False, "terminal_reason": "", "weights_version": -1, "tick_ms": 0.0,
            "teleop": "", "takeover_seq": -1, "rgb": jpeg + b"\0" * 1000, "depth": png + b"\0" * 1000, "box": None}
    return [msgpack.packb(step, use_bin_type=True)]


def hostile(args: argparse.Namespace) -> int:
    """Publishes every payload of `--kinds` round-robin, as fast as it can, until SIGTERM/SIGINT."""
    from pvp4real.common import transport

    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    payloads = hostile_payloads(args.robot, args.kinds.split(","), args.bomb_cap)
    sent = 0
    with _session(args.connect) as session:
        pubs = {key: transport.declare_publisher(session, key, transport.TAKEOVER) for key, _ in payloads}
        print("ready", len(payloads), flush=True)
        while not stop.is_set():
            key, data = random.choice(payloads)
            pubs[key].put(data)
            sent += 1
        for pub in pubs.values():
            pub.undeclare()
    print("sent", sent, flush=True)
    return 0


def busy(args: argparse.Namespace) -> int:
    """Keeps one core busy until killed, or for `--seconds` (> 0)."""
    end = time.monotonic() + args.seconds if args.seconds > 0 else float("inf")
    x = 0
    while time.monotonic() < end:
        for _ in range(10_000):
            x = (x * 31 + 7) % 1_000_003
    return 0


def role_main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m pvp4real.bench.rig")
    parser.add_argument("role", choices=["person", "hostile", "busy"])
    parser.add_argument("--connect", default="")
    parser.add_argument("--robot", default="robot0")
    parser.add_argument("--teleop", default="person-0")
    parser.add_argument("--log", default=os.devnull)
    parser.add_argument("--kinds", default=",".join(HOSTILE_KINDS))
    parser.add_argument("--bomb-cap", type=int, default=1 << 21)
    parser.add_argument("--seconds", type=float, default=0.0, help="busy: stop after this long (0: when killed)")
    args = parser.parse_args(argv)
    return {"person": person, "hostile": hostile, "busy": busy}[args.role](args)


# ---------------------------------------------------------------------------------------------------------------
# the rig: actor + person (+ load)


def role(name: str, hub: str, log: Path, *extra: str, stdin: Any = subprocess.DEVNULL) -> subprocess.Popen:
    """One role of this module as its own process, connected to `hub`."""
    return spawn(["-m", "pvp4real.bench.rig", name, "--connect", hub, *extra], log, stdin)


def _state(pid: int) -> str:
    """The process state letter (`T`: stopped)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return ""


class Rig:
    """An actor (fake robot) on a fresh loopback hub, a scripted person, and the motor register to watch."""

    def __init__(self, tmp: Path, deadline_s: float = 0.3, actor_args: tuple[str, ...] = ()) -> None:
        self.tmp, self.deadline_s = tmp, deadline_s
        self.hub = free_endpoint()
        self.procs: list[subprocess.Popen] = []
        from pvp4real.common.config import NetConfig
        from pvp4real.common.transport import open_session

        # the hub everyone connects to: a router, as in a fleet (docs/how-it-works.md), so that every Takeover has a
        # path to the guard even while a peer-to-peer link is down (a frozen person's link times out under load)
        self.session = open_session(NetConfig(mode="router", listen=[self.hub]))
        self.actor = launch(["actor", "--driver", "fake", "--connect", self.hub,
                            "--takeover-deadline-s", str(deadline_s), "--stats-file", str(tmp / "actor.json"),
                            "--spool-dir", str(tmp / "spool"), *actor_args], tmp / "actor.log")
        self.person_log = tmp / "person.log"
        self.person = role("person", self.hub, tmp / "person.out", "--log", str(self.person_log),
                           stdin=subprocess.PIPE)
        self.procs += [self.actor, self.person]
        self.register = self._attach_register()

    def _attach_register(self) -> Any:
        from pvp4real.actor.motor import MotorRegister

        def path() -> str | None:
            for line in (self.tmp / "actor.log").read_text(errors="replace").splitlines():
                if "motor register at " in line:
                    return line.split("motor register at ", 1)[1].strip()
            if self.actor.poll() is not None:
                raise RuntimeError(f"the actor exited: {(self.tmp / 'actor.log').read_text()[-3000:]}")
            return None

        return MotorRegister.attach(wait_for(path, 120, "the actor's motor register"))

    def say(self, line: str) -> None:
        self.person.stdin.write((line + "\n").encode())
        self.person.stdin.flush()

    def sent(self) -> list[tuple[float, int, int, float]]:
        rows = []
        for line in self.person_log.read_text().splitlines():
            parts = line.split()
            if len(parts) == 4:
                rows.append((float(parts[0]), int(parts[1]), int(parts[2]), float(parts[3])))
        return rows

    def moving_as(self, linear: float, since: float) -> bool:
        t, lin, _ = self.register.read()
        return t > since and abs(lin - linear) < 1e-6

    def trial(self, a_h: tuple[float, float] = (0.6, 0.2), hold_s: float = 0.3, timeout: float = 30.0) -> float:
        """Engage, hold, freeze the person; returns last Takeover sent → first zero at the motor register (s)."""
        linear = a_h[0] * 1.5  # the coco profile's v_max: what the register holds while the person drives
        start = time.monotonic()
        self.say(f"engage {a_h[0]} {a_h[1]}")
        wait_for(lambda: self.moving_as(linear, start), timeout, "the robot to follow the person")
        time.sleep(hold_s)
        self.say("hang")  # the person freezes itself right after its next Takeover: that one is the last
        wait_for(lambda: _state(self.person.pid) == "T", timeout, "the person to freeze")
        frozen_at = time.monotonic()
        last = max(t for t, *_ in self.sent())
        zero = wait_for(lambda: time.monotonic() > last + self.deadline_s + 0.2 and self._stopped_since(),
                        timeout, "zero velocity")
        os.kill(self.person.pid, signal.SIGCONT)
        wait_for(lambda: any(t > frozen_at for t, *_ in self.sent()), timeout, "the person to resume")
        self.say("release")
        return zero - last

    def _stopped_since(self) -> float | None:
        """While the newest command is zero: the instant of the first zero after the last motion, else None."""
        log = self.register.log(600)
        if not log or log[-1][1:] != (0.0, 0.0):
            return None
        moving = [i for i, (_, lin, ang) in enumerate(log) if lin != 0.0 or ang != 0.0]
        return log[moving[-1] + 1][0] if moving else log[0][0]

    def _first_zero(self, since: float) -> float | None:
        """The first zero command at or after `since` that ended motion (the command before it moved)."""
        moving = False
        for t, lin, ang in self.register.log(2000):
            zero = lin == 0.0 and ang == 0.0
            if zero and moving and t >= since:
                return t
            moving = not zero
        return None

    def rss_mb(self) -> dict[str, float]:
        """Private resident memory (RssAnon, MB) of the actor and of its guard, and their shared memory
        (RssShmem: Zenoh maps other processes' shared-memory pools to read their large messages)."""
        out = {}
        for name, pid in (("actor", self.actor.pid), *(("guard", p) for p in self.guard_pids())):
            with contextlib.suppress(OSError):
                for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                    if line.startswith(("RssAnon:", "RssShmem:")):
                        key = name if line.startswith("RssAnon:") else f"{name}_shmem"
                        out[key] = int(line.split()[1]) / 1024
        return out

    def guard_pids(self) -> list[int]:
        text = (self.tmp / "actor.log").read_text(errors="replace")
        return [int(line.split("guard pid ")[1].split()[0]) for line in text.splitlines() if "guard pid " in line]

    def weights_version(self) -> int | None:
        """The weights version in the actor's newest Status (a ring channel, read here: no Python callback runs
        in this process's Zenoh threads, which also route for everyone as the hub)."""
        if not hasattr(self, "_status"):
            import zenoh

            from pvp4real.common import topics

            self._status = self.session.declare_subscriber(topics.status("robot0"), zenoh.handlers.RingChannel(8))
            self._version: int | None = None
        from pvp4real.common.protocol import DecodeError, Status, decode

        while (sample := self._status.try_recv()) is not None:
            with contextlib.suppress(DecodeError):
                self._version = decode(sample.payload.to_bytes(), Status).weights_version
        return self._version

    def close(self) -> dict[str, Any]:
        if hasattr(self, "_status"):
            self._status.undeclare()
        for proc in reversed(self.procs[2:]):
            stop_process(proc, signal.SIGTERM)
        with contextlib.suppress(BrokenPipeError, OSError):
            self.say("quit")
        code = stop_process(self.actor)
        stop_process(self.person)
        self.register.close()
        self.session.close()
        try:
            stats = json.loads((self.tmp / "actor.json").read_text())
        except (OSError, ValueError):
            stats = {}
        stats["exit_code"] = code
        return stats


def load(rig: Rig, kinds: list[str], busy_procs: int, bomb_cap: int) -> None:
    if "busy" in kinds:
        for i in range(busy_procs):
            rig.procs.append(role("busy", rig.hub, rig.tmp / f"busy-{i}.log"))
    hostile_kinds = [k for k in kinds if k != "busy"]
    if hostile_kinds:
        rig.procs.append(role("hostile", rig.hub, rig.tmp / "hostile.log", "--kinds", ",".join(hostile_kinds),
                              "--bomb-cap", str(bomb_cap)))
        wait_for(lambda: "ready" in (rig.tmp / "hostile.log").read_text(), 120, "the hostile publisher")




if __name__ == "__main__":
    sys.exit(role_main(sys.argv[1:]))
