"""batch --timeout-per-log: a log that runs longer is stopped (its process killed), recorded as
timed out, and the summary is written all the same."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest
from cliutil import run_cli
from simrun import SimRun

from roamcal import batch as bt
from roamcal.config import Config


def sleep_on_slow_logs(log: Path, config: Config, out: Path) -> int | None:
    """Write a minimal run into ``out``; on a log named slow*, note the pid and hang first."""
    if log.name.startswith("slow"):
        (out.parent / "slow.pid").write_text(str(os.getpid()))
        time.sleep(60)
        (out.parent / "slow.finished").write_text("the timeout did not stop me")
    out.mkdir(parents=True, exist_ok=True)
    (out / "calibration.yaml").write_text("sensors: {}\n")
    return 1


def pid_alive(pid: int) -> bool:
    """Return True while a process of this id exists."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_a_log_past_the_timeout_is_stopped_and_recorded(tmp_path: Path, sim_run: SimRun
                                                       ) -> None:
    logs = []
    for name in ("fast.mcap", "slow.mcap", "fast2.mcap"):
        logs.append(tmp_path / name)
        logs[-1].write_bytes(b"x")
    out = tmp_path / "out"
    opts = bt.BatchOptions(logs=tuple(map(str, logs)), config=sim_run.config, out_dir=out,
                           jobs=2, runner=sleep_on_slow_logs, timeout_s=1.5)
    tic = time.perf_counter()
    outcome = bt.run_batch(opts)
    seconds = time.perf_counter() - tic
    assert seconds < 20  # not the 60 s the slow log would take
    by = {r.result.stem: r.result for r in outcome.records}
    assert by["fast"].ok and by["fast2"].ok
    slow = by["slow"]
    assert not slow.ok and slow.timed_out and slow.error_type == "timeout"
    assert slow.duration_s == pytest.approx(1.5, abs=1.0)
    assert "longer than --timeout-per-log 1.5 s" in slow.error
    assert outcome.exit_code == 2
    assert "1 timed out after 1.5 s (slow)" in bt.describe(outcome)
    pid = int((out / "slow.pid").read_text())
    assert not pid_alive(pid)  # the work is stopped, not abandoned
    time.sleep(0.5)
    assert not (out / "slow.finished").exists()
    doc = json.loads((out / "summary.json").read_text())
    entry = {e["stem"]: e for e in doc["logs"]}["slow"]
    assert entry["status"] == "timed_out" and entry["exit_code"] == 2
    assert doc["counts"] == {"logs": 3, "ok": 2, "gate_failed": 0, "failed": 0,
                             "timed_out": 1, "pending": 0}
    assert doc["complete"] is True and doc["timeout_per_log_s"] == 1.5
    assert (out / "summary.csv").read_text().count("timed_out") == 1


def test_the_cli_stops_a_real_calibration(sim_run: SimRun, tmp_path: Path,
                                          monkeypatch: pytest.MonkeyPatch,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    code, _, err = run_cli(monkeypatch, capsys, "batch", sim_run.log, "--config",
                                sim_run.log.parent / "config.yaml", "--out", out,
                                "--timeout-per-log", "0.2")
    assert code == 2 and "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith(
        "roamcal: error: 0 of 1 log(s) ran; 1 timed out after 0.2 s (drive)")
    (entry,) = json.loads((out / "summary.json").read_text())["logs"]
    assert entry["status"] == "timed_out"
    folder = out / "drive"
    assert not (folder / "calibration.yaml").exists()
    debris = [p.name for p in folder.iterdir() if p.name.startswith(".")] \
        if folder.exists() else []
    assert debris == []  # no staging folder or lock of the stopped run


@pytest.mark.parametrize(("args", "message"), [
    (["--timeout-per-log", "0"], "Invalid value for '--timeout-per-log'"),
    (["--timeout-per-log", "5", "--scheduler", "tcp://127.0.0.1:1"],
     "roamcal: error: --timeout-per-log works on local processes only"),
])
def test_bad_timeouts_exit_2_before_any_run(args: list[str], message: str, sim_run: SimRun,
                                            tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run_cli(monkeypatch, capsys, "batch", sim_run.log, "--config",
                           sim_run.log.parent / "config.yaml", "--out", tmp_path / "out", *args)
    assert code == 2 and message in err
    assert not (tmp_path / "out").exists()
