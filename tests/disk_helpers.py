"""A small real filesystem for disk-trouble tests: a tmpfs mounted for the test (root, CAP_SYS_ADMIN), filled
to ENOSPC with a ballast file or remounted read-only (EROFS). Where mounting is not permitted the test is
skipped with the reason; nothing here simulates the errors."""

from __future__ import annotations

import contextlib
import errno
import os
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest


@contextlib.contextmanager
def small_tmpfs(path: Path, size_mb: int) -> Iterator[Path]:
    path.mkdir(parents=True, exist_ok=True)
    run = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "tmpfs", str(path)],
                         capture_output=True, text=True)
    if run.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({run.stderr.strip() or run.returncode}): disk-full tests need one")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


def fill(folder: Path, leave_bytes: int = 0) -> Path:
    """Writes a ballast file until the filesystem is full (less `leave_bytes`); returns it (delete to free)."""
    ballast = folder / "ballast"
    chunk = b"\0" * (1 << 16)
    with open(ballast, "wb", buffering=0) as f, contextlib.suppress(OSError):
        while True:
            st = os.statvfs(folder)
            room = st.f_bavail * st.f_frsize - leave_bytes
            if room <= 0:
                break
            f.write(chunk[:min(len(chunk), room)])
    return ballast


def is_full(folder: Path) -> bool:
    try:
        with open(folder / ".probe", "wb", buffering=0) as f:
            f.write(b"\0" * 4096)
    except OSError as exc:
        return exc.errno == errno.ENOSPC
    finally:
        with contextlib.suppress(OSError):
            (folder / ".probe").unlink()
    return False


def remount(folder: Path, mode: str) -> None:
    """`mode`: "ro" or "rw"."""
    subprocess.run(["mount", "-o", f"remount,{mode}", str(folder)], check=True, capture_output=True)
