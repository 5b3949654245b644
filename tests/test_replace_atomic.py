"""A run's outputs switch as one set or not at all; a killed batch's summary agrees with it.

Issue 15, must-fix 6: with one target blocked, ``--force`` left the new trajectory and residuals
beside the old calibration.yaml; a SIGKILL of ``batch --force`` left summary.json out of step.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from cliutil import run_cli
from simrun import SimRun

from roamcal import pipeline
from roamcal.fsutil import WriteError
from roamcal.report import write_staged


def snapshot(folder: Path) -> dict[str, bytes]:
    """Return every file of a folder (not below) by name with its bytes."""
    return {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}


def test_a_folder_in_place_of_an_output_is_refused_before_the_solve(
        sim_run: SimRun, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    shutil.copytree(sim_run.out, out)
    (out / "trajectory.tum").unlink()
    (out / "trajectory.tum").mkdir()
    before = snapshot(out)

    def refuse(*_a: object, **_k: object) -> None:
        raise AssertionError("the solve ran although the output folder is blocked")

    monkeypatch.setattr(pipeline, "solve", refuse)
    code, _, err = run_cli(monkeypatch, capsys, "calibrate", sim_run.log, "--config",
                           sim_run.log.parent / "config.yaml", "--out", out, "--force")
    assert code == 2
    assert err.strip().splitlines() == [
        f"roamcal: error: {out / 'trajectory.tum'}: is a folder where roamcal writes its "
        f"trajectory.tum; remove or rename it and run again (the earlier outputs in {out} are "
        f"unchanged)"]
    assert snapshot(out) == before


def write_abc(text: str, names: tuple[str, ...] = ("a.txt", "b.txt", "c.txt")):
    """Return a write_staged writer that writes ``names`` holding ``text``."""
    def write(stage: Path) -> list[str]:
        for name in names:
            (stage / name).write_text(text)
        return list(names)
    return write


def test_a_rename_that_fails_mid_swap_puts_every_earlier_file_back(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "out"
    write_staged(out, write_abc("old", ("a.txt", "b.txt", "c.txt", "old_only.txt")),
                 ("a.txt", "b.txt", "c.txt", "old_only.txt"))
    before = snapshot(out)
    real = os.replace

    def refuse_c(src: str | Path, dst: str | Path) -> None:
        if Path(dst) == out / "c.txt" and ".roamcal-stage-" in str(src) \
                and ".previous" not in str(src):
            raise PermissionError(1, "Operation not permitted", str(dst))
        real(src, dst)

    monkeypatch.setattr(os, "replace", refuse_c)
    with pytest.raises(WriteError, match=r"c\.txt: cannot put it in place .*earlier outputs"):
        write_staged(out, write_abc("new"), ("a.txt", "b.txt", "c.txt", "old_only.txt"))
    assert snapshot(out) == before  # a and b back, the stale old_only.txt back too
    assert [p.name for p in out.iterdir() if p.name.startswith(".")] == []  # no debris


def test_a_folder_that_appears_during_the_run_leaves_the_old_set(tmp_path: Path) -> None:
    out = tmp_path / "out"
    write_staged(out, write_abc("old"), ("a.txt", "b.txt", "c.txt"))
    before = snapshot(out)

    def write_then_block(stage: Path) -> list[str]:
        names = write_abc("new")(stage)
        (out / "c.txt").unlink()
        (out / "c.txt").mkdir()  # e.g. another tool made it while this run solved
        before.pop("c.txt")
        return names

    with pytest.raises(WriteError, match=r"is a folder where roamcal writes its c\.txt"):
        write_staged(out, write_then_block, ("a.txt", "b.txt", "c.txt"))
    assert snapshot(out) == before and (out / "c.txt").is_dir()


def test_a_full_disk_while_staging_leaves_the_old_set(
        sim_run: SimRun, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    shutil.copytree(sim_run.out, out)
    before = snapshot(out)
    real = os.fsync
    calls = []

    def full_on_the_fourth(fd: int) -> None:
        calls.append(fd)
        if len(calls) >= 4:  # three files written, then the disk is full
            raise OSError(28, os.strerror(28))
        real(fd)

    monkeypatch.setattr(os, "fsync", full_on_the_fourth)
    code, _, err = run_cli(monkeypatch, capsys, "calibrate", sim_run.log, "--config",
                           sim_run.log.parent / "config.yaml", "--out", out, "--force")
    assert code == 2 and "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith(f"roamcal: error: {out}/") and "No space left on device" in last
    assert ".roamcal-stage-" not in last  # names the file in --out, not the staging folder
    assert snapshot(out) == before


@pytest.mark.slow  # a subprocess run; the full suite keeps it
def test_a_killed_batch_leaves_a_summary_that_agrees_with_the_log_folders(
        drives_20s: dict[int, Path], tmp_path: Path) -> None:
    out = tmp_path / "batch"
    logs = [drives_20s[1], drives_20s[2]]
    stems = ["car1_drive", "car2_drive"]
    for stem in stems:  # an earlier batch: both logs ok, with values the new run cannot give
        (out / stem).mkdir(parents=True)
        (out / stem / "calibration.yaml").write_text("sensors: {}\n")
    old = {"logs": [{"stem": s, "status": "ok", "params": {"wheels.k_speed": {"value": 9.0}}}
                    for s in stems]}
    (out / "summary.json").write_text(json.dumps(old))
    proc = subprocess.Popen([sys.executable, "-c", "from roamcal.cli import main; main()",
                             "batch", *map(str, logs), "--config",
                             str(logs[0].parent / "config.yaml"), "--out", str(out), "--jobs",
                             "1", "--force"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + 120
    try:
        while time.monotonic() < deadline:
            doc = json.loads((out / "summary.json").read_text())
            if any(e["status"] == "ok" for e in doc["logs"] if "duration_s" in e):
                break
            assert proc.poll() is None, "the batch ended before it could be killed"
            time.sleep(0.05)
    finally:
        proc.send_signal(signal.SIGKILL)  # the batch process only: its workers die with it
        proc.wait()
    doc = json.loads((out / "summary.json").read_text())
    assert doc["complete"] is False and doc["exit_code"] is None
    by = {e["stem"]: e for e in doc["logs"]}
    assert by["car1_drive"]["status"] == "ok"
    cal = yaml.safe_load((out / "car1_drive" / "calibration.yaml").read_text())
    assert by["car1_drive"]["params"]["wheels.k_speed"]["value"] == \
        pytest.approx(cal["sensors"]["wheels"]["k_speed"]["value"], rel=1e-12)
    assert by["car2_drive"]["status"] == "pending" and by["car2_drive"]["params"] == {}
    assert doc["counts"]["pending"] == 1 and doc["counts"]["ok"] == 1
    time.sleep(1.0)  # a worker left running would finish car2 now
    assert (out / "car2_drive" / "calibration.yaml").read_text() == "sensors: {}\n"
