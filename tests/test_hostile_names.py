"""Hostile file names: undecodable bytes, control characters, formula cells, escape sequences."""

from __future__ import annotations

import csv
import json
import os
import shutil
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import yaml
from cliutil import run_cli

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_logs" / "drive_60s"
CSV_LOG = ROOT / "sample_logs" / "drive_30s_csv" / "drive_csv" / "imu.csv"
NOT_UTF8 = os.fsdecode(b"drive\xff")  # a name as Python sees undecodable bytes


@pytest.mark.slow
def test_calibrate_a_log_whose_name_is_not_utf8(tmp_path, monkeypatch, capsys) -> None:
    log = tmp_path / f"{NOT_UTF8}.mcap"
    shutil.copy(SAMPLE / "drive.mcap", log)
    out = tmp_path / "out"
    code, stdout, err = run_cli(monkeypatch, capsys, "calibrate", log, "--config",
                                SAMPLE / "config.yaml", "--out", out)
    assert code == 0, err
    for name in ("calibration.yaml", "report.html", "trajectory.kml", "estimate.mcap"):
        assert (out / name).stat().st_size > 0
    raw = (out / "calibration.yaml").read_bytes()
    doc = yaml.safe_load(raw.decode("utf-8", "surrogateescape"))
    assert doc["log"]["files"][0]["name"] == log.name  # the original bytes, written back
    assert "\udcff" not in stdout  # no raw surrogate reached the terminal


def test_batch_report_survives_hostile_names(tmp_path, monkeypatch, capsys) -> None:
    logs = tmp_path / "logs"
    logs.mkdir()
    names = [f"{NOT_UTF8}.mcap", "ctl\x01name.mcap", "=HYPERLINK(evil).mcap", "...bag"]
    for name in names:
        (logs / name).write_bytes(b"not a log")  # each fails fast: the writers are tested
    out = tmp_path / "out"
    junit = tmp_path / "junit.xml"
    code, _, err = run_cli(monkeypatch, capsys, "batch", *(logs / n for n in names),
                           "--config", SAMPLE / "config.yaml", "--out", out, "--jobs", "1",
                           "--junit", junit)
    assert code == 2  # the logs are bad input, and the batch still reports every one
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8",
                                                         errors="surrogateescape"))
    assert len(summary["logs"]) == len(names)
    root = ET.fromstring(junit.read_bytes())  # valid XML despite \x01 and \xff
    text = ET.tostring(root, encoding="unicode")
    assert "\\x01" in text and "\x01" not in text
    with (out / "summary.csv").open(encoding="utf-8", errors="surrogateescape") as fh:
        rows = list(csv.DictReader(fh))
    assert "'=HYPERLINK(evil)" in [row["stem"] for row in rows]  # neutralised, not dropped
    assert not any(v.startswith(("=", "+", "@")) for row in rows for v in row.values() if v)
    assert "\x01" not in err and "\x1b" not in err


def test_escape_sequences_in_names_never_reach_the_terminal(tmp_path, monkeypatch,
                                                            capsys) -> None:
    log = tmp_path / "imu\x1b[2J\x1b]0;owned\x07.csv"
    shutil.copy(CSV_LOG, log)
    code, stdout, err = run_cli(monkeypatch, capsys, "inspect", log)
    assert code == 0, err
    assert "\x1b" not in stdout + err and "\x07" not in stdout + err
    assert "imu\\x1b[2J" in stdout
