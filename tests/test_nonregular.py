"""Paths that are not what they should be: a FIFO or a device as a log, a folder where an output
file goes, --out as a dangling symlink. Each is one line and exit 2, before any reading."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from cliutil import run_cli
from simrun import SimRun

ROAMCAL = [sys.executable, "-c", "from roamcal.cli import main; main()"]


@pytest.fixture()
def fifo(tmp_path: Path) -> Path:
    """A named pipe with no writer: reading it would wait forever."""
    path = tmp_path / "drive.mcap"
    os.mkfifo(path)
    return path


def roamcal_error(err: str) -> str:
    """Return stderr as its one line (fail on anything more, a traceback above all)."""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("roamcal: error: "), err
    return lines[0]


def test_a_fifo_log_is_refused_without_a_hang(fifo: Path, sim_run: SimRun) -> None:
    done = subprocess.run([*ROAMCAL, "calibrate", str(fifo), "--config",
                           str(sim_run.log.parent / "config.yaml"), "--out",
                           str(fifo.parent / "out")], capture_output=True, text=True,
                          timeout=60)  # the old behaviour: blocked in open() for ever
    assert done.returncode == 2
    assert roamcal_error(done.stderr) == (
        f"roamcal: error: {fifo}: is a FIFO (named pipe), not a log file; give the path of an "
        f"MCAP file, a ROS bag or a CSV file")
    assert not (fifo.parent / "out").exists()


@pytest.mark.parametrize("command", ["inspect", "track"])
def test_inspect_and_track_refuse_a_fifo(fifo: Path, sim_run: SimRun, command: str,
                                         monkeypatch: pytest.MonkeyPatch,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    extra = ["--calibration", sim_run.out / "calibration.yaml", "--out", fifo.parent / "t"] \
        if command == "track" else []
    code, _, err = run_cli(monkeypatch, capsys, command, fifo, *extra)
    assert code == 2 and "is a FIFO (named pipe), not a log file" in roamcal_error(err)


def test_a_character_device_log_is_refused(sim_run: SimRun, tmp_path: Path,
                                           monkeypatch: pytest.MonkeyPatch,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run_cli(monkeypatch, capsys, "calibrate", "/dev/zero", "--config",
                           sim_run.log.parent / "config.yaml", "--out", tmp_path / "out")
    assert code == 2 and "/dev/zero: is a character device, not a log file" in roamcal_error(err)


def test_a_fifo_in_a_batch_fails_only_as_that_log(fifo: Path, sim_run: SimRun, tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "batch"
    code, _, _ = run_cli(monkeypatch, capsys, "batch", fifo, "--config",
                         sim_run.log.parent / "config.yaml", "--out", out, "--jobs", 1)
    assert code == 2
    (entry,) = json.loads((out / "summary.json").read_text())["logs"]
    assert entry["status"] == "failed" and entry["error_type"] == "LogReadError"
    assert "is a FIFO (named pipe)" in entry["error"]


@pytest.mark.parametrize("command", ["calibrate", "track", "batch", "simulate"])
def test_out_as_a_dangling_symlink_is_one_line(command: str, sim_run: SimRun, tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    out.symlink_to(tmp_path / "gone")
    config = sim_run.log.parent / "config.yaml"
    args = {"calibrate": ["calibrate", sim_run.log, "--config", config],
            "track": ["track", sim_run.log, "--calibration", sim_run.out / "calibration.yaml"],
            "batch": ["batch", sim_run.log, "--config", config],
            "simulate": ["simulate", "--duration", "12"]}[command]
    code, _, err = run_cli(monkeypatch, capsys, *args, "--out", out)
    assert code == 2
    assert f"--out {out}: {out} is a link to {tmp_path / 'gone'}, which does not exist" in \
        roamcal_error(err)
    assert out.is_symlink() and not (tmp_path / "gone").exists()


def test_report_into_a_folder_is_one_line(sim_run: SimRun, tmp_path: Path,
                                          monkeypatch: pytest.MonkeyPatch,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    target = tmp_path / "page.html"
    target.mkdir()
    code, _, err = run_cli(monkeypatch, capsys, "report", sim_run.out, "--out", target)
    assert code == 2
    assert roamcal_error(err) == (f"roamcal: error: {target}: is a folder where roamcal writes "
                                  f"a file; remove or rename it, or pass another output path")
