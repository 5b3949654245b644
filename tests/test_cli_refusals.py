"""What ``roamcal calibrate`` refuses up front: one line, exit 2, no solve, nothing written."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from cliutil import run_cli

from roamcal import pipeline, sim


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 10 s simulated drive written as MCAP and as a ROS 1 bag, with its config."""
    folder = tmp_path_factory.mktemp("drive")
    sim.simulate_to_dir(folder, sim.SimOptions(duration_s=10.0, seed=3),
                        formats=("mcap", "ros1"), name="drive")
    return folder


@pytest.fixture()
def no_solve(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make any solve fail loudly, so a refusal is shown to come before the work."""
    def refuse(*_args: object, **_kw: object) -> None:
        raise AssertionError("the solve ran although the input should have been refused")

    monkeypatch.setattr(pipeline, "solve", refuse)


def calibrate(monkeypatch, capsys, drive: Path, *logs: object, out: object
              ) -> tuple[int, str, str]:
    """Run ``roamcal calibrate LOGS --config drive/config.yaml --out OUT``."""
    return run_cli(monkeypatch, capsys, "calibrate", *logs, "--config", drive / "config.yaml",
                   "--out", out)


def one_line(err: str) -> str:
    """Return stderr's single line (fail if it has more)."""
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    return lines[0]


def test_out_under_a_file(drive, tmp_path, monkeypatch, capsys, no_solve) -> None:
    blocker = tmp_path / "notes.txt"
    blocker.write_text("keep me")
    code, _, err = calibrate(monkeypatch, capsys, drive, drive / "drive.mcap",
                             out=blocker / "run")
    line = one_line(err)
    assert code == 2
    assert "notes.txt is a file" in line and "--out" in line
    assert blocker.read_text() == "keep me"


def test_out_is_a_file(drive, tmp_path, monkeypatch, capsys, no_solve) -> None:
    blocker = tmp_path / "run"
    blocker.write_text("keep me")
    code, _, err = calibrate(monkeypatch, capsys, drive, drive / "drive.mcap", out=blocker)
    assert code == 2 and "is a file, not a folder" in one_line(err)
    assert blocker.read_text() == "keep me"


def test_out_that_cannot_be_made(drive, monkeypatch, capsys, no_solve) -> None:
    code, _, err = calibrate(monkeypatch, capsys, drive, drive / "drive.mcap",
                             out="/proc/roamcal-no-such/run")
    line = one_line(err)
    assert code == 2 and "cannot make or write into it" in line
    assert "pass --out a folder you can write to" in line


def test_probe_leaves_no_folder_behind(drive, tmp_path, monkeypatch, capsys) -> None:
    """The up-front check makes the folders it probes and removes them again on refusal."""
    out = tmp_path / "a" / "b"
    code, _, err = run_cli(monkeypatch, capsys, "calibrate", drive / "missing.mcap", "--config",
                           drive / "config.yaml", "--out", out)
    assert code == 2 and "missing.mcap" in one_line(err)
    assert not (tmp_path / "a").exists()


def test_same_log_twice(drive, tmp_path, monkeypatch, capsys, no_solve) -> None:
    log = drive / "drive.mcap"
    code, _, err = calibrate(monkeypatch, capsys, drive, log, log, out=tmp_path / "run")
    line = one_line(err)
    assert code == 2 and "given twice (the same file" in line and "name each log once" in line
    assert not (tmp_path / "run").exists()


def test_copy_of_a_log(drive, tmp_path, monkeypatch, capsys, no_solve) -> None:
    copy = tmp_path / "copy.mcap"
    shutil.copy(drive / "drive.mcap", copy)
    code, _, err = calibrate(monkeypatch, capsys, drive, drive / "drive.mcap", copy,
                             out=tmp_path / "run")
    line = one_line(err)
    assert code == 2 and "copy.mcap" in line and "the same content as" in line


def test_same_drive_in_two_formats(drive, tmp_path, monkeypatch, capsys, no_solve) -> None:
    code, _, err = calibrate(monkeypatch, capsys, drive, drive / "drive.mcap",
                             drive / "drive.bag", out=tmp_path / "run")
    line = one_line(err)
    assert code == 2
    assert "drive.bag" in line and "the same recording given twice" in line
    assert "pass only one of them" in line
    assert not (tmp_path / "run").exists()


def test_track_out_under_a_file(drive, tmp_path, monkeypatch, capsys) -> None:
    blocker = tmp_path / "notes.txt"
    blocker.write_text("keep me")
    code, _, err = run_cli(monkeypatch, capsys, "track", drive / "drive.mcap", "--calibration",
                           drive / "truth.yaml", "--out", blocker / "track")
    line = one_line(err)
    assert code == 2 and "notes.txt is a file" in line and "--out" in line
    assert blocker.read_text() == "keep me"
