"""The `pvp4real` command: dispatches to subcommands registered as entry points.

Each part (actor, learner, teleop, common) registers its subcommands in the `pvp4real.commands`
entry-point group, and its benchmarks in `pvp4real.benchmarks`, so this module imports none of them:
the robot never loads the learner, and the teleop never loads either.

A failure the user caused (a `UserError`, e.g. a bad flag or a missing file, or a Zenoh session that cannot
open: nothing listening, a port in use, a TLS mismatch) is printed as one line naming the thing and the fix,
and the command exits 2; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import ast
import importlib.util
import re
import sys
from collections.abc import Callable, Sequence
from importlib.metadata import PackageNotFoundError, entry_points, version

from pvp4real.common.config import UserError

COMMANDS = "pvp4real.commands"
BENCHMARKS = "pvp4real.benchmarks"
SUMMARIES = {  # one line each for `pvp4real --help` (a plug-in's falls back to its module's docstring)
    "actor": "drive a robot (or the fake one) at 5 Hz with the newest policy, streaming every step",
    "learner": "train PVP4Real from the robots' steps and publish weights (run folder: runs/<time>-<task>)",
    "teleop": "take over a robot from a gamepad, joystick, keyboard or the simulated human",
    "demo": "learner + fake robot + simulated human on this machine, then the paper's table",
    "eval": "the paper's sub-task table of a saved policy (run folder, policy.weights or policy.zip); --live: "
            "scored trials on a robot",
    "sim-render": "a PNG of one fake-robot episode: the world, the trajectory and the camera's views",
    "router": "a Zenoh router for a fleet (robots and laptop connect to it)",
    "bench": "run one benchmark: bench NAME [--json FILE] (bench --help lists them)",
}
ZENOH_FIX = "check --mode, --connect, --listen and --zenoh-config"

def _registered(group: str) -> dict[str, object]:
    return {ep.name: ep for ep in entry_points(group=group)}


def _summary(name: str, ep: object, group: str) -> str:
    """The subcommand's one line, read without importing it (its module docstring's first line)."""
    if group == COMMANDS and name in SUMMARIES:
        return SUMMARIES[name]
    try:
        spec = importlib.util.find_spec(ep.value.split(":")[0])  # type: ignore[attr-defined]
        with open(spec.origin) as source:  # type: ignore[union-attr, arg-type]
            doc = ast.get_docstring(ast.parse(source.read())) or ""
    except (ImportError, AttributeError, OSError, SyntaxError, TypeError, ValueError):
        doc = ""
    first = doc.strip().splitlines()[0] if doc.strip() else ""
    return re.sub(r"^`[^`]*`:\s*", "", first)  # "`pvp4real bench sim`: how fast ..." -> "how fast ..."


def _version() -> str:
    try:
        return version("pvp4real")
    except PackageNotFoundError:  # pragma: no cover - running from a tree that is not installed
        return "unknown"


def _usage(prog: str, group: str) -> str:
    registered = _registered(group)
    width = max((len(n) for n in registered), default=0)
    lines = [f"usage: {prog} COMMAND [options]   ({prog} COMMAND --help: its options)", "", "commands:"]
    lines += [f"  {name:<{width}}  {_summary(name, ep, group)}" for name, ep in sorted(registered.items())]
    if group == COMMANDS:
        lines += ["", f"  {prog} --version    the installed version"]
    return "\n".join(lines)


def user_error_line(prog: str, exc: BaseException) -> str | None:
    """The one line for a failure the user caused, or None for a bug (which keeps its traceback)."""
    if isinstance(exc, UserError):
        return f"{prog}: {exc}"
    if type(exc).__name__ == "ZError" and type(exc).__module__.startswith("zenoh"):
        return f"{prog}: {zenoh_error_text(str(exc))}"
    return None


def zenoh_error_text(text: str) -> str:
    """Zenoh's session-open error in the user's terms: what could not be done, and the fix."""
    text = re.sub(r"\s+at\s+\S+?\.rs:\d+\.?", "", " ".join(text.split()))
    unreachable = re.findall(r"Single\(([^)]+)\)", text)
    if "Unable to connect" in text and unreachable:
        return (f"cannot connect to {', '.join(unreachable)}: nothing answers there (start the router or learner "
                "first; both ends must use the same address, port and protocol, tcp/ or tls/); --mode peer starts "
                "anyway and keeps retrying")
    bad = re.search(r"Endpoints must be of the form \S+: (\S+?)[\s\"]", text + " ")
    if bad:
        return f"{bad.group(1)!r} is not a Zenoh endpoint PROTO/ADDRESS (e.g. tcp/192.168.1.10:7447); {ZENOH_FIX}"
    in_use = re.search(r"bound to (\S+?):? \[", text)
    if "Address already in use" in text:
        where = in_use.group(1) if in_use else "the --listen endpoint"
        return f"cannot listen on {where}: the port is in use (another pvp4real or zenohd?); pick another --listen port"
    return f"cannot open the Zenoh session: {text[:300]} ({ZENOH_FIX})"


def _run(prog: str, command: Callable[[list[str]], int | None], argv: list[str]) -> int:
    try:
        return int(command(argv) or 0)
    except Exception as exc:
        line = user_error_line(prog, exc)
        if line is None:
            raise
        print(line, file=sys.stderr)
        return 2


def _dispatch(prog: str, group: str, argv: Sequence[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage(prog, group), file=sys.stdout if argv else sys.stderr)
        return 0 if argv else 2
    if argv[0] == "--version" and group == COMMANDS:
        print(f"pvp4real {_version()}")
        return 0
    name, rest = argv[0], list(argv[1:])
    registered = _registered(group)
    if name not in registered:
        print(f"{prog}: unknown command {name!r} (one of {', '.join(sorted(registered))}; see {prog} --help)",
              file=sys.stderr)
        return 2
    command: Callable[[list[str]], int | None] = registered[name].load()  # type: ignore[attr-defined]
    return _run(f"{prog} {name}", command, rest)


def bench(argv: Sequence[str]) -> int:
    """`pvp4real bench NAME [--json FILE] ...`: runs one registered benchmark."""
    return _dispatch("pvp4real bench", BENCHMARKS, argv)


def main(argv: Sequence[str] | None = None) -> int:
    return _dispatch("pvp4real", COMMANDS, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    sys.exit(main())
