"""The `pvp4real` command: dispatches to subcommands registered as entry points.

Each part (actor, learner, teleop, common) registers its subcommands in the `pvp4real.commands`
entry-point group, and its benchmarks in `pvp4real.benchmarks`, so this module imports none of them:
the robot never loads the learner, and the teleop never loads either.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from importlib.metadata import entry_points

from pvp4real.common.config import ConfigError

COMMANDS = "pvp4real.commands"
BENCHMARKS = "pvp4real.benchmarks"


def _registered(group: str) -> dict[str, object]:
    return {ep.name: ep for ep in entry_points(group=group)}


def _usage(prog: str, group: str) -> str:
    names = ", ".join(sorted(_registered(group)))
    return f"usage: {prog} COMMAND [options]  (COMMAND: {names}; COMMAND --help for its options)"


def _dispatch(prog: str, group: str, argv: Sequence[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage(prog, group))
        return 0 if argv else 2
    name, rest = argv[0], list(argv[1:])
    registered = _registered(group)
    if name not in registered:
        print(f"{prog}: unknown command {name!r}\n{_usage(prog, group)}", file=sys.stderr)
        return 2
    command: Callable[[list[str]], int | None] = registered[name].load()  # type: ignore[attr-defined]
    try:
        return int(command(rest) or 0)
    except ConfigError as exc:  # e.g. transport's refusal of an exposed endpoint: one line, no traceback
        print(f"{prog} {name}: {exc}", file=sys.stderr)
        return 2


def bench(argv: Sequence[str]) -> int:
    """`pvp4real bench NAME [--json FILE] ...`: runs one registered benchmark."""
    return _dispatch("pvp4real bench", BENCHMARKS, argv)


def main(argv: Sequence[str] | None = None) -> int:
    return _dispatch("pvp4real", COMMANDS, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    sys.exit(main())
