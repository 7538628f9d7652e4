"""Disk trouble on a real filesystem (a small tmpfs, filled to ENOSPC or remounted read-only): the spool
applies its drop order (oldest never-sent novice Steps first, human ones last), counts every Step it could
not keep, and stores again by itself once there is space; a recorder's failed write leaves its file readable.
Repeated failures log a bounded number of lines."""

from __future__ import annotations

import logging
import subprocess
from pathlib import Path

import pytest

from pvp4real.actor.spool import Spool, SpoolUnwritableError
from pvp4real.common import ratelog
from pvp4real.common.recording import Recorder, read_records
from tests.disk_helpers import fill, remount, small_tmpfs
from tests.system_helpers import CLI


@pytest.mark.slow
def test_a_full_spool_disk_drops_in_the_stated_order_and_recovers(tmp_path: Path,
                                                                  caplog: pytest.LogCaptureFixture) -> None:
    with small_tmpfs(tmp_path / "fs", 2) as fs:
        spool = Spool(fs / "spool", max_bytes=100 << 20, segment_bytes=32 << 10)
        ballast = fill(fs, leave_bytes=300 << 10)
        records = [i.to_bytes(4, "little") * 256 for i in range(800)]  # 1 KB each: 800 KB for 300 KB of room
        with caplog.at_level(logging.WARNING):
            stored = [spool.append(r, human=i % 10 == 0) for i, r in enumerate(records)]
        assert spool.dropped > 0 and spool.dropped_human == 0
        kept = [int.from_bytes(spool.read(e)[:4], "little") for e in iter(spool.next_to_send, None)]
        assert {i for i in range(800) if i % 10 == 0} <= set(kept)  # every human Step kept
        novice = [i for i in kept if i % 10]
        assert novice == [i for i in range(800) if i % 10][-len(novice):]  # the oldest novice ones went first
        assert len(kept) + spool.dropped == 800 and all(stored)
        said = sum("cannot store a Step" in r.getMessage() for r in caplog.records)
        assert 1 <= said <= 2  # said once, then counted (a window of the rate limit)
        ballast.unlink()
        before = spool.dropped
        for i in range(100):
            assert spool.append(b"after-%d" % i)
        assert spool.dropped == before and not spool.disk_full
        spool.close()
        remount(fs, "ro")  # the kernel refuses it while a file is open for writing: the spool is closed
        try:
            with pytest.raises(SpoolUnwritableError, match="Read-only file system"):
                Spool(fs / "spool", max_bytes=100 << 20, segment_bytes=32 << 10)
        finally:
            remount(fs, "rw")
        again = Spool(fs / "spool", max_bytes=100 << 20, segment_bytes=32 << 10)
        assert again.damaged == 0 and len(again) == len(kept) + 100
        again.close()


@pytest.mark.slow
def test_a_recorder_write_that_finds_the_disk_full_leaves_the_file_readable(tmp_path: Path) -> None:
    with small_tmpfs(tmp_path / "fs", 1) as fs:
        rec = Recorder(fs / "record-0.mcap")
        rec.write("k/a", "Step", b"first")
        ballast = fill(fs)
        failed = 0
        for i in range(20):
            try:
                rec.write("k/b" if i % 2 else "k/a", "Step", b"x" * 5000)
            except OSError:
                failed += 1
        assert failed == 20
        ballast.unlink()
        rec.write("k/b", "Step", b"second")  # a channel whose registration failed is registered again
        rec.close()
        assert [(r.key, r.data) for r in read_records([fs / "record-0.mcap"])] == [("k/a", b"first"),
                                                                                   ("k/b", b"second")]


def test_a_failure_repeating_for_60_s_writes_a_few_lines(monkeypatch: pytest.MonkeyPatch,
                                                         caplog: pytest.LogCaptureFixture) -> None:
    now = [1000.0]
    monkeypatch.setattr(ratelog.time, "monotonic", lambda: now[0])  # the clock the limiter reads, stepped here
    limited = ratelog.RateLimitedLog(logging.getLogger("pvp4real.test"))
    key = None
    with caplog.at_level(logging.WARNING):
        for _ in range(15_000):  # 250 a second for 60 s: the lines it writes depend on the span, not the rate
            try:
                raise OSError(28, "No space left on device")
            except OSError as exc:
                limited.exception(exc, "step sender: pass failed")
                key = ratelog.failure_key(exc)
            now[0] += 0.004
        limited.flush()
    lines = [r for r in caplog.records if r.name == "pvp4real.test"]
    assert len(lines) <= 14 and "again" in lines[-1].getMessage()
    assert limited.count(key) == 15_000


@pytest.mark.slow
def test_a_learner_on_a_read_only_run_folder_says_so_in_one_line(tmp_path: Path) -> None:
    with small_tmpfs(tmp_path / "fs", 1) as fs:
        remount(fs, "ro")
        try:
            run = subprocess.run([*CLI, "learner", "--task", "follow", "--run-dir", str(fs / "run"), "--device", "cpu"],
                                 capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)
        finally:
            remount(fs, "rw")
    lines = [line for line in (run.stdout + run.stderr).splitlines() if line.strip()]
    assert run.returncode == 2 and len(lines) == 1 and "Read-only file system" in lines[0], lines
    assert not (fs / "run").exists()


@pytest.mark.slow
def test_an_actor_on_a_read_only_spool_folder_says_so_in_one_line(tmp_path: Path) -> None:
    with small_tmpfs(tmp_path / "fs", 1) as fs:
        (fs / "spool").mkdir()
        remount(fs, "ro")
        try:
            run = subprocess.run([*CLI, "actor", "--driver", "fake", "--max-steps", "3", "--unattended",
                                  "--spool-dir", str(fs / "spool")], capture_output=True, text=True, timeout=120,
                                 stdin=subprocess.DEVNULL)
        finally:
            remount(fs, "rw")
    errors = [line for line in run.stderr.splitlines() if line.startswith("pvp4real actor:")]
    assert run.returncode == 2 and "Traceback" not in run.stderr, run.stderr[-2000:]
    assert len(errors) == 1 and "Read-only file system" in errors[0] and "--spool-dir" in errors[0]
