"""Terminal output: piped or narrow, no number or name is ever broken; ``calibrate --json``."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from rich.console import Console
from simrun import SimRun

from roamcal.config import load_config
from roamcal.console import natural_width, print_table, records
from roamcal.io import load_stream
from roamcal.report.calibration import _fmt
from roamcal.report.residuals import terminal_table as residual_table

ROAMCAL = Path(sys.executable).with_name("roamcal")


@pytest.fixture(scope="module")
def drive(drives_20s: dict[int, Path]) -> Path:
    """The folder of a 20 s simulated drive (IMU, GNSS, magnetometer, Ackermann), its config."""
    return drives_20s[1].parent


@pytest.fixture(scope="module")
def piped(drive: Path, tmp_path_factory: pytest.TempPathFactory
          ) -> tuple[subprocess.CompletedProcess[str], Path]:
    """Run calibrate with stdout and stderr piped, as CI does, at the default 80 columns."""
    out = tmp_path_factory.mktemp("run") / "out"
    env = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "LINES")}
    proc = subprocess.run([str(ROAMCAL), "calibrate", str(drive / "drive.mcap"), "--config",
                           str(drive / "config.yaml"), "--out", str(out)],
                          capture_output=True, text=True, env=env, timeout=300, check=False)
    return proc, out


@pytest.mark.slow
def test_piped_tables_keep_every_number_and_name_whole(piped) -> None:
    proc, out = piped
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    doc = yaml.safe_load((out / "calibration.yaml").read_text())
    cells = 0
    for sensor, params in doc["sensors"].items():
        for name, entry in params.items():
            if not isinstance(entry, dict):
                continue
            assert any(f"{sensor}.{name}" in ln for ln in lines), f"{sensor}.{name} broken"
            for piece in _fmt(entry["value"], entry["sigma"]).splitlines():
                assert any(piece in ln for ln in lines), f"{piece!r} broken across lines"
                cells += 1
    assert cells > 20
    # the import summary (stderr) names each sensor's kind and topic whole
    for word in ("magnetometer", "ackermann", "/imu/data", "/gnss/fix"):
        assert word in proc.stderr
    assert max(len(ln) for ln in lines) > 80  # wide lines, not folded to the default width


def test_narrow_terminal_prints_records_not_folded_cells(sim_run: SimRun) -> None:
    table = residual_table(json.loads((sim_run.out / "residuals.json").read_text()))
    assert natural_width(table) > 50
    buf = io.StringIO()
    narrow = Console(file=buf, width=50, force_terminal=True, color_system=None)
    print_table(narrow, table)
    text = buf.getvalue().splitlines()
    assert " ".join(" ".join(text).split()) == " ".join(" ".join(records(table)).split())
    assert all(len(ln) <= 50 for ln in text)
    assert "- sensor.component: gnss.e" in text and "    unit: m" in text
    # a table that fits is printed as a table
    buf = io.StringIO()
    roomy = Console(file=buf, width=200, force_terminal=True, color_system=None)
    print_table(roomy, table)
    assert "sensor.component" in buf.getvalue().splitlines()[2]


@pytest.mark.slow
def test_calibrate_json_summary(drive, tmp_path) -> None:
    out = tmp_path / "out"
    proc = subprocess.run([str(ROAMCAL), "calibrate", str(drive / "drive.mcap"), "--config",
                           str(drive / "config.yaml"), "--out", str(out), "--json"],
                          capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)  # stdout holds the JSON and nothing else
    doc = yaml.safe_load((out / "calibration.yaml").read_text())
    assert summary["pipeline"] == "vehicle"
    assert summary["converged"] is doc["solver"]["converged"]
    assert summary["solver"]["iterations"] == doc["solver"]["iterations"]
    lever = summary["parameters"]["gnss.lever_arm"]
    assert lever["unit"] == "m" and lever["estimated"] is True
    np.testing.assert_allclose(lever["value"], doc["sensors"]["gnss"]["lever_arm"]["value"])
    np.testing.assert_allclose(lever["sigma"], doc["sensors"]["gnss"]["lever_arm"]["sigma"])
    truth = yaml.safe_load((drive / "truth.yaml").read_text())
    true_lever = np.asarray(truth["sensors"]["gnss"]["lever_arm"]["value"]
                            if isinstance(truth["sensors"]["gnss"]["lever_arm"], dict)
                            else truth["sensors"]["gnss"]["lever_arm"])
    assert np.all(np.abs(np.asarray(lever["value"]) - true_lever)
                  < 4 * np.asarray(lever["sigma"]))
    assert set(summary["checks"]) >= {"notes", "correlations", "noise_hints"}
    assert summary["residuals"] == json.loads((out / "residuals.json").read_text())["sensors"]
    fixes = load_stream([drive / "drive.mcap"], load_config(drive / "config.yaml"))["gnss"]
    assert summary["residuals"]["gnss"]["count"] == len(fixes)  # every fix has its residual
    assert sorted(summary["files"]) == sorted(str(p) for p in out.iterdir()
                                              if not p.name.startswith("."))
