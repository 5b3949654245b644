"""One run per output folder: a second calibrate, track or batch into it exits 2 at once.

The first run is a real ``roamcal calibrate`` subprocess, stopped (SIGSTOP) while it holds the
lock so the timing is certain; the second is a real subprocess too (issue 15, must-fix 5).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from cliutil import run_cli
from simrun import SimRun

from roamcal.fsutil import LOCK_FILE, FolderInUse, folder_lock

ROAMCAL = [sys.executable, "-c", "from roamcal.cli import main; main()"]


def start_calibrate(sim_run: SimRun, out: Path) -> subprocess.Popen[str]:
    """Start ``roamcal calibrate`` of the shared drive into ``out`` in a subprocess."""
    return subprocess.Popen([*ROAMCAL, "calibrate", str(sim_run.log), "--config",
                             str(sim_run.log.parent / "config.yaml"), "--out", str(out),
                             "--force"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)


def wait_for_lock(out: Path, proc: subprocess.Popen[str], timeout_s: float = 60.0) -> None:
    """Wait until ``proc`` holds the lock of ``out`` (its pid in the lock file)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if (out / LOCK_FILE).read_text().split() == [str(proc.pid)]:
                return
        except (FileNotFoundError, IndexError):
            pass
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        time.sleep(0.02)
    raise AssertionError(f"{proc.pid} never took the lock of {out}")


def error_lines(stderr: str) -> list[str]:
    """Return stderr's roamcal error lines (the import table is not one)."""
    return [line for line in stderr.splitlines() if line.startswith("roamcal: error:")]


@pytest.mark.slow  # a subprocess run; the full suite keeps it
def test_a_second_run_into_a_busy_folder_exits_2_at_once_naming_the_pid(
        sim_run: SimRun, tmp_path: Path) -> None:
    out = tmp_path / "out"
    first = start_calibrate(sim_run, out)
    config = str(sim_run.log.parent / "config.yaml")
    seconds = {}
    try:
        wait_for_lock(out, first)
        first.send_signal(signal.SIGSTOP)  # hold it there while the other runs try
        for second, args in {
                "calibrate": ["calibrate", str(sim_run.log), "--config", config],
                "track": ["track", str(sim_run.log), "--calibration",
                          str(sim_run.out / "calibration.yaml"), "--force"],
                "batch": ["batch", str(sim_run.log), "--config", config]}.items():
            tic = time.monotonic()
            other = subprocess.run([*ROAMCAL, *args, "--out", str(out)], capture_output=True,
                                   text=True, timeout=60)
            seconds[second] = time.monotonic() - tic
            assert other.returncode == 2, other.stderr
            assert "Traceback" not in other.stderr
            assert error_lines(other.stderr) == [
                f"roamcal: error: {out} is in use by another roamcal run (pid {first.pid}); "
                f"wait for it to finish, or pass another --out"], second
            assert (out / LOCK_FILE).read_text().split() == [str(first.pid)]  # still its own
    finally:
        first.send_signal(signal.SIGCONT)
        first.wait(timeout=120)
    assert max(seconds.values()) < 20, seconds  # refused before any import or solve
    assert first.returncode == 0, first.stderr.read() if first.stderr else ""
    assert (out / "calibration.yaml").is_file() and (out / "report.html").is_file()
    assert not (out / LOCK_FILE).exists()  # released on exit


@pytest.mark.slow  # a subprocess run; the full suite keeps it
def test_the_lock_of_a_killed_run_does_not_block(sim_run: SimRun, tmp_path: Path) -> None:
    out = tmp_path / "out"
    first = start_calibrate(sim_run, out)
    wait_for_lock(out, first)
    first.kill()
    first.wait()
    assert (out / LOCK_FILE).read_text().split() == [str(first.pid)]  # stale: its pid is dead
    second = start_calibrate(sim_run, out)
    _, err = second.communicate(timeout=120)
    assert second.returncode == 0, err
    assert (out / "calibration.yaml").is_file() and not (out / LOCK_FILE).exists()


def test_the_lock_is_released_when_the_run_fails(sim_run: SimRun, tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    shutil.copytree(sim_run.out, out)
    corrupt = tmp_path / "corrupt.mcap"
    corrupt.write_bytes(sim_run.log.read_bytes()[:64] + bytes(range(256)) * 8)
    code, _, err = run_cli(monkeypatch, capsys, "calibrate", corrupt, "--config",
                           sim_run.log.parent / "config.yaml", "--out", out, "--force")
    assert code == 2 and "corrupt.mcap" in err
    assert not (out / LOCK_FILE).exists()
    with folder_lock(out):  # nothing holds it any more
        pass
    missing = tmp_path / "new" / "deeper"
    code, _, _ = run_cli(monkeypatch, capsys, "calibrate", corrupt, "--config",
                         sim_run.log.parent / "config.yaml", "--out", missing)
    assert code == 2 and not (tmp_path / "new").exists()  # the folders it made are gone again


def test_folder_lock_is_reentrant_in_a_process_and_exclusive_across(tmp_path: Path) -> None:
    out = tmp_path / "out"
    holder = subprocess.Popen([sys.executable, "-c",
                               "import sys, time; from roamcal.fsutil import folder_lock\n"
                               f"with folder_lock({str(out)!r}):\n"
                               "    print('held', flush=True); time.sleep(60)"],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline() == "held\n"
        with pytest.raises(FolderInUse, match=f"pid {holder.pid}"), folder_lock(out):
            pass
    finally:
        holder.kill()
        holder.wait()
    with folder_lock(out), folder_lock(out):  # the CLI around a run, the writers inside it
        assert (out / LOCK_FILE).read_text().split() == [str(os.getpid())]
    assert not (out / LOCK_FILE).exists()
