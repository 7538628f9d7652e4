"""The disk-trouble state alone: one line when trouble begins, one when it ends, and in between neither a
write that slips through on a nearly full disk nor a flapping one writes more (hysteresis by time and
free space). The clock is stepped by hand; free space is the real filesystem's."""

from __future__ import annotations

import errno
import logging
from pathlib import Path

import pytest

from pvp4real.common.diskstate import DiskState

FULL = OSError(errno.ENOSPC, "No space left on device")


def state(tmp_path: Path, now: list[float], headroom: int = 0) -> DiskState:
    return DiskState(logging.getLogger("pvp4real.test.disk"), tmp_path, "nothing is acknowledged", retry_s=1.0,
                     settle_s=5.0, headroom_bytes=headroom, clock=lambda: now[0])


def lines(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == "pvp4real.test.disk"]


def test_other_errors_are_not_disk_trouble(tmp_path: Path) -> None:
    disk = state(tmp_path, [0.0])
    assert not disk.failed(OSError(errno.EACCES, "Permission denied")) and not disk.failed(ValueError("x"))
    assert disk.trouble == "" and disk.errors == 0 and disk.due()


def test_trouble_is_said_once_and_retried_once_a_second(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    now = [100.0]
    disk = state(tmp_path, now)
    with caplog.at_level(logging.INFO):
        for _ in range(50):
            assert disk.failed(FULL)
    assert disk.trouble == "No space left on device" and disk.errors == 50 and disk.episodes == 1
    assert not disk.due()
    now[0] += 1.0
    assert disk.due()
    assert len(lines(caplog)) == 1 and lines(caplog)[0].startswith(f"cannot write {tmp_path} (No space left")


def test_writes_that_slip_through_between_failures_do_not_end_the_trouble(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    now = [100.0]
    disk = state(tmp_path, now)
    with caplog.at_level(logging.INFO):
        for _ in range(100):  # a nearly full disk: every other small write fits, 4 s apart at most
            disk.failed(FULL)
            now[0] += 4.0
            disk.ok()
    assert disk.trouble and disk.episodes == 1 and len(lines(caplog)) == 1
    now[0] += 1.0  # 5 s since the last failure
    with caplog.at_level(logging.INFO):
        disk.ok()
    assert disk.trouble == "" and disk.due()
    assert len(lines(caplog)) == 2 and "can be written again (after 100 failed writes)" in lines(caplog)[1]


def test_trouble_ends_only_with_headroom_free(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    now = [100.0]
    disk = state(tmp_path, now, headroom=1 << 62)  # more than any filesystem has
    disk.failed(FULL)
    now[0] += 3600.0
    caplog.clear()
    with caplog.at_level(logging.INFO):
        disk.ok()
    assert disk.trouble and len(lines(caplog)) == 0
    disk.headroom_bytes = 0
    with caplog.at_level(logging.INFO):
        disk.ok()
    assert disk.trouble == "" and len(lines(caplog)) == 1


def test_a_flapping_disk_says_at_most_two_lines_per_settle_time(tmp_path: Path,
                                                                caplog: pytest.LogCaptureFixture) -> None:
    now = [100.0]
    disk = state(tmp_path, now)
    with caplog.at_level(logging.INFO):
        for _ in range(600):  # 600 s of a write failing and one working every second
            disk.failed(FULL)
            now[0] += 0.5
            disk.ok()
            now[0] += 0.5
    assert disk.episodes == 1 and len(lines(caplog)) == 1
    caplog.clear()
    with caplog.at_level(logging.INFO):
        for _ in range(100):  # fails, then works for 5 s: each cycle begins the trouble (but the first) and ends it
            disk.failed(FULL)
            now[0] += 5.0
            disk.ok()
    assert len(lines(caplog)) == 2 * 100 - 1 <= 2 * (500 / disk.settle_s)
    assert disk.episodes == 100
