"""What every benchmark shares: its options, its JSON file, its table, and the processes and ports it uses.

The JSON file of every benchmark has one shape (docs/benchmarks.md reads them alike):
`{"benchmark": NAME, "config": {resolved options}, "rows": [one dict per table row], "figures": {the rest},
"meta": {"written_utc", "host", "cpus", "load_avg_1m", "partial"}}`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from pvp4real.common.config import option, parse_or_exit

T = TypeVar("T")


def options(cls: type[T], name: str, argv: Sequence[str]) -> T:
    """The benchmark's config from its flags (`pvp4real bench NAME --help` lists them); a bad one exits 2."""
    return parse_or_exit(cls, list(argv), prog=f"pvp4real bench {name}")


def json_option() -> Any:
    return option("", "write the figures to this JSON file (empty: none)")


def learner_option(name: str, **override: Any) -> Any:
    """A learner hyperparameter as the learner declares it (its default and doc), for a benchmark's config.

    Imported here, not at the top: the teleop's benchmark shares this module and must not load the learner."""
    from pvp4real.learner.config import LearnerConfig

    field = next(f for f in dataclasses.fields(LearnerConfig) if f.name == name)
    default = override.pop("default", field.default)
    return option(default, override.pop("doc", field.metadata.get("doc", "")), **override)


def machine() -> dict[str, Any]:
    """Where the figures were measured: wall-clock figures on a shared box move with its load."""
    return {"host": socket.gethostname(), "cpus": os.cpu_count(), "load_avg_1m": round(os.getloadavg()[0], 2)}


def write_json(path: str | Path, benchmark: str, config: Any, rows: list[dict[str, Any]] | None = None,
               figures: dict[str, Any] | None = None, partial: bool = False) -> None:
    """The envelope above, written atomically (tmp + rename): a stopped run leaves the previous file whole."""
    if not path:
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {"written_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **machine(), "partial": partial}
    config_dict = dataclasses.asdict(config) if dataclasses.is_dataclass(config) else dict(config)
    payload = {"benchmark": benchmark, "config": config_dict, "rows": rows or [], "figures": figures or {},
               "meta": meta}
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(payload, indent=1, default=str) + "\n")
    tmp.replace(path)


def read_json(path: str | Path) -> dict[str, Any]:
    return json.loads(Path(path).read_text())


@dataclass(frozen=True)
class Column:
    """One column of a benchmark's table: its header, the row key it shows, and how."""

    header: str
    key: str
    fmt: str = ""  # a format spec ("8.2f"); a missing or None value shows as "-"
    width: int = 0  # 0: as wide as the header or the widest cell
    align: str = ">"  # figures right-aligned; "<" for text (the first column always is)


def _cell(row: dict[str, Any], column: Column) -> str:
    value = row.get(column.key)
    if value is None:
        return "-"
    try:
        return format(value, column.fmt)
    except (TypeError, ValueError):
        return str(value)


def table(columns: Sequence[Column], rows: Sequence[dict[str, Any]]) -> str:
    """The rows under their headers, two spaces between columns; the first column left-aligned (names)."""
    cells = [[_cell(row, c) for c in columns] for row in rows]
    widths = [max([c.width, len(c.header), *(len(r[i]) for r in cells)]) for i, c in enumerate(columns)]
    aligns = ["<", *(c.align for c in columns[1:])]

    def line(values: Sequence[str]) -> str:
        return "  ".join(f"{v:{a}{w}}" for v, a, w in zip(values, aligns, widths, strict=True)).rstrip()

    return "\n".join([line([c.header for c in columns]), *(line(r) for r in cells)])


def print_table(columns: Sequence[Column], rows: Sequence[dict[str, Any]]) -> None:
    print(table(columns, rows), flush=True)


def free_port() -> int:
    """A TCP port free on loopback (the OS picks it; another process may take it before it is bound again)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def wait_for(predicate: Callable[[], T], timeout: float, what: str, poll: float = 0.02) -> T:
    """The first truthy value of `predicate()`, polled; TimeoutError naming `what` after `timeout` seconds."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(poll)
    raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")


def spawn(argv: list[str], log: Path, stdin: Any = subprocess.DEVNULL, background: bool = False) -> subprocess.Popen:
    """`python ARGV` with its output in `log`; `background`: one torch thread and a lower priority, so that a
    learner sharing the box with the robot does not stand in for the robot's own CPU load."""
    prefix = ["nice", "-n", "10"] if background else []
    env = {**os.environ, "PYTHONUNBUFFERED": "1", **({"OMP_NUM_THREADS": "1"} if background else {})}
    with open(log, "wb") as out:
        return subprocess.Popen([*prefix, sys.executable, *argv], stdout=out, stderr=subprocess.STDOUT, stdin=stdin,
                                env=env)


def launch(command: list[str], log: Path, stdin: Any = subprocess.DEVNULL,
           background: bool = False) -> subprocess.Popen:
    """`pvp4real COMMAND ...` as its own process (the real entry point, as a deployment starts it)."""
    return spawn(["-m", "pvp4real.common.cli", *command], log, stdin, background)


def stop_process(proc: subprocess.Popen, sig: int = signal.SIGINT, timeout: float = 30.0) -> int:
    """Resumes a frozen process, sends `sig`, waits; kills it after `timeout`. Its exit code."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.kill(proc.pid, signal.SIGCONT)
        proc.send_signal(sig)
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


def log_line(text: str) -> None:
    """Progress on stderr, so stdout keeps only the tables."""
    print(text, file=sys.stderr, flush=True)


def percentile(values: Sequence[float], q: float) -> float:
    import numpy as np

    return float(np.percentile(values, q)) if len(values) else float("nan")
