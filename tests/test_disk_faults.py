"""A full disk or a read-only mount under the outputs: one line and exit 2 from every command.

Tests run as root here, where chmod blocks nothing, so the file system's refusal is injected:
``os.replace`` (every atomic write ends in it, roamcal's and the log writers') raises ENOSPC or
EROFS for paths under the test's folder. ``diff`` writes only to stdout, which goes to the
real /dev/full.
"""

from __future__ import annotations

import errno
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from cliutil import run_cli
from simrun import SimRun

WORDS = {errno.ENOSPC: "No space left on device: the disk is full; free space or pass another "
                       "--out",
         errno.EROFS: "Read-only file system: the file system is read-only; pass another --out"}


@pytest.fixture(params=[errno.ENOSPC, errno.EROFS], ids=["full", "read-only"])
def refused(request: pytest.FixtureRequest, tmp_path: Path,
            monkeypatch: pytest.MonkeyPatch) -> int:
    """Make every rename into ``tmp_path/refused`` fail as the parametrised errno says."""
    code: int = request.param
    real = os.replace
    root = str(tmp_path / "refused")

    def replace(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> None:
        if os.fspath(dst).startswith(root):
            raise OSError(code, os.strerror(code), os.fspath(src))
        real(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    return code


def last_error(err: str) -> str:
    """Return the last stderr line, which must be roamcal's error; no traceback anywhere."""
    assert "Traceback" not in err, err
    line = err.strip().splitlines()[-1]
    assert line.startswith("roamcal: error: "), err
    return line


def test_calibrate(sim_run: SimRun, tmp_path: Path, refused: int,
                   monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "refused" / "cal"
    shutil.copytree(sim_run.out, out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    code, _, err = run_cli(monkeypatch, capsys, "calibrate", sim_run.log, "--config",
                           sim_run.log.parent / "config.yaml", "--out", out, "--force")
    assert code == 2
    line = last_error(err)
    assert line.startswith(f"roamcal: error: {out}/") and WORDS[refused] in line
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_track(sim_run: SimRun, tmp_path: Path, refused: int,
               monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "refused" / "track"
    code, _, err = run_cli(monkeypatch, capsys, "track", sim_run.log, "--calibration",
                           sim_run.out / "calibration.yaml", "--out", out)
    assert code == 2
    line = last_error(err)
    assert line.startswith(f"roamcal: error: {out}/") and WORDS[refused] in line
    assert not out.exists()  # the folder it made is removed again, empty


def test_batch(sim_run: SimRun, tmp_path: Path, refused: int,
               monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "refused" / "batch"
    code, _, err = run_cli(monkeypatch, capsys, "batch", sim_run.log, "--config",
                           sim_run.log.parent / "config.yaml", "--out", out)
    assert code == 2
    assert last_error(err) == (f"roamcal: error: {out / 'summary.csv'}: cannot write it "
                               f"({WORDS[refused]})")
    assert not (out / "summary.json").exists() and not (out / "drive").exists()


def test_report(sim_run: SimRun, tmp_path: Path, refused: int,
                monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    target = tmp_path / "refused" / "report.html"
    code, _, err = run_cli(monkeypatch, capsys, "report", sim_run.out, "--out", target)
    assert code == 2
    assert last_error(err).startswith(f"roamcal: error: {target}: cannot write it "
                                      f"({WORDS[refused]}")
    assert not target.exists()


def test_simulate(tmp_path: Path, refused: int, monkeypatch: pytest.MonkeyPatch,
                  capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "refused" / "sim"
    code, _, err = run_cli(monkeypatch, capsys, "simulate", "--duration", "12", "--out", out)
    assert code == 2
    line = last_error(err)
    assert line.startswith(f"roamcal: error: {out}") and WORDS[refused] in line
    assert not [p for p in out.rglob("*") if p.is_file()]  # no half-written log


def test_diff_into_a_full_stdout(sim_run: SimRun) -> None:
    cal = str(sim_run.out / "calibration.yaml")
    with open("/dev/full", "w") as full:
        done = subprocess.run([sys.executable, "-c", "from roamcal.cli import main; main()",
                               "diff", cal, cal], stdout=full, stderr=subprocess.PIPE, text=True,
                              timeout=60)
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [
        "roamcal: error: the system refused a read or write (No space left on device); is "
        "stdout redirected to a full or read-only disk?"]
