"""Every failure is one line and exit 2 (issue 15): cases that ended in a traceback before.

Each test runs the real entry point and checks the exit code, that stderr is one line naming
the file (or option), and no traceback; where the problem is knowable before the solve, that
nothing was written.
"""

from __future__ import annotations

import json
import random
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from cliutil import refused, run_cli
from logfactory import write

from roamcal.attitude import AttitudeError, calibrate_attitude

SAMPLE = Path(__file__).resolve().parents[1] / "sample_logs" / "drive_60s"
CSV_RUN = Path(__file__).resolve().parents[1] / "sample_logs" / "drive_30s_csv" / "drive_csv"


# ----------------------------------------------------------------------------- damaged logs


def test_ros2_metadata_not_utf8(tmp_path, monkeypatch, capsys) -> None:
    bag = write(tmp_path / "bag", "ros2-sqlite3")
    folder = bag if bag.is_dir() else bag.parent
    (folder / "metadata.yaml").write_bytes((folder / "metadata.yaml").read_bytes() + b"\xff\xfe")
    for cmd in (("inspect", folder), ("calibrate", folder, "--out", tmp_path / "out")):
        code, _, err = run_cli(monkeypatch, capsys, *cmd)
        refused(code, err, "metadata.yaml is not UTF-8")  # was UnicodeDecodeError
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("seed", [5, 7, 13])  # these flips make rosbags raise AssertionError
def test_ros1_bit_flipped_chunk(tmp_path, monkeypatch, capsys, seed) -> None:
    bag = write(tmp_path / "log.bag", "ros1")
    rng = random.Random(seed)
    data = bytearray(bag.read_bytes())
    for _ in range(20):
        i = rng.randrange(200, len(data))
        data[i] ^= 1 << rng.randrange(8)
    bag.write_bytes(bytes(data))
    code, _, err = run_cli(monkeypatch, capsys, "calibrate", bag, "--out", tmp_path / "out")
    refused(code, err, "log.bag")


def test_ros1_zero_filled_chunk(tmp_path, monkeypatch, capsys) -> None:
    bag = write(tmp_path / "log.bag", "ros1")
    data = bytearray(bag.read_bytes())
    data[3000:6000] = bytes(3000)
    bag.write_bytes(bytes(data))
    code, _, err = run_cli(monkeypatch, capsys, "calibrate", bag, "--out", tmp_path / "out")
    assert code in (0, 2) and "Traceback" not in err
    if code == 2:
        refused(code, err)


@pytest.mark.parametrize("damage", ["truncate-half", "truncate-page", "zero-page"])
def test_truncated_or_zeroed_sqlite_bag(tmp_path, monkeypatch, capsys, damage) -> None:
    bag = write(tmp_path / "bag", "ros2-sqlite3")
    folder = bag if bag.is_dir() else bag.parent
    db = next(folder.glob("*.db3"))
    data = bytearray(db.read_bytes())
    if damage == "truncate-half":
        data = data[:len(data) // 2]
    elif damage == "truncate-page":
        data = data[:4096 + 100]
    else:
        data[8192:12288] = bytes(4096)  # apsw's CorruptError leaked from rosbags
    db.write_bytes(bytes(data))
    for cmd in (("inspect", folder), ("calibrate", folder, "--out", tmp_path / "out")):
        code, _, err = run_cli(monkeypatch, capsys, *cmd)
        assert "Traceback" not in err and code in (0, 2), err
        if code == 2:  # a read error names the bag; calibrate may refuse the short log instead
            refused(code, err, *((folder.name,) if cmd[0] == "inspect" else ()))


@pytest.mark.parametrize("where", ["header", "data"])
def test_csv_field_over_the_csv_limit(tmp_path, monkeypatch, capsys, where) -> None:
    log = tmp_path / "imu.csv"
    lines = ["t,gyro_x,gyro_y,gyro_z,accel_x,accel_y,accel_z"] + [
        f"{i * 0.01},0,0,0,0,0,9.8" for i in range(20)]
    huge = "x" * 200_000
    if where == "header":
        lines[0] = f't,"{huge}",gyro_y,gyro_z,accel_x,accel_y,accel_z'
    else:
        lines[3] = f'0.02,"{huge}",0,0,0,0,9.8'
    log.write_text("\n".join(lines) + "\n")
    code, _, err = run_cli(monkeypatch, capsys, "inspect", log)
    refused(code, err, "imu.csv")
    assert len(err) < 600  # the field is quoted short, not 200,000 characters


# ----------------------------------------------------------------------------- options


def test_sensor_name_with_csv_characters_is_refused_before_the_solve(tmp_path, monkeypatch,
                                                                     capsys) -> None:
    doc = yaml.safe_load((SAMPLE / "config.yaml").read_text())
    doc["sensors"]['gn,"ss\n'] = doc["sensors"].pop("gnss")
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump(doc))
    out = tmp_path / "out"
    code, _, err = run_cli(monkeypatch, capsys, "calibrate", SAMPLE / "drive.mcap", "--config",
                           cfg, "--out", out)
    refused(code, err, "c.yaml", "sensor name contains ','")  # was ArrowInvalid after solving
    assert not out.exists() or not any(out.iterdir())


@pytest.mark.parametrize("address, why", [("tls://127.0.0.1:1", "needs Dask's TLS settings"),
                                          ("inproc://nothing:1", "not inproc://"),
                                          ("inproc://nothing", "expected tcp://HOST:PORT")])
def test_scheduler_without_a_listener(tmp_path, monkeypatch, capsys, address, why) -> None:
    pytest.importorskip("distributed")
    code, _, err = run_cli(monkeypatch, capsys, "batch", SAMPLE / "drive.mcap", "--config",
                           SAMPLE / "config.yaml", "--out", tmp_path / "out", "--scheduler",
                           address)
    refused(code, err, why)  # tls:// was a TypeError traceback and a 30 s wait at exit


# ----------------------------------------------------------------------------- tampered runs


@pytest.fixture
def run_copy(sim_run, tmp_path) -> Path:
    """A copy of the session's calibrated 30 s run folder."""
    folder = tmp_path / "run"
    shutil.copytree(sim_run.out, folder)
    return folder


def _tamper_calibration(folder: Path, value: object) -> None:
    path = folder / "calibration.yaml"
    doc = yaml.safe_load(path.read_text())
    doc["sensors"]["gnss"]["lever_arm"]["value"] = value
    path.write_text(yaml.safe_dump(doc))


@pytest.mark.parametrize("tamper", ["not-utf8", "string", "list of strings"])
def test_tampered_calibration_for_report_diff_and_calibration(run_copy, sim_run, tmp_path,
                                                              monkeypatch, capsys,
                                                              tamper) -> None:
    cal = run_copy / "calibration.yaml"
    if tamper == "not-utf8":
        cal.write_bytes(cal.read_bytes() + b"\n# \xff\xfe\n")
    else:
        _tamper_calibration(run_copy, "abc" if tamper == "string" else ["a", "b", "c"])
    for cmd in (("report", run_copy), ("diff", sim_run.out / "calibration.yaml", cal),
                ("calibrate", sim_run.log, "--config", sim_run.config.path, "--calibration",
                 cal, "--out", tmp_path / "new")):
        code, _, err = run_cli(monkeypatch, capsys, *cmd)
        refused(code, err, "calibration.yaml")
    assert not (tmp_path / "new").exists() or not any((tmp_path / "new").iterdir())


@pytest.mark.parametrize("tamper", ["not-utf8", "strings"])
def test_tampered_residuals_for_report(run_copy, monkeypatch, capsys, tamper) -> None:
    res = run_copy / "residuals.json"
    if tamper == "not-utf8":
        res.write_bytes(b"\xff\xfe" + res.read_bytes())
    else:
        def strings(x: object) -> object:
            if isinstance(x, dict):
                return {k: strings(v) for k, v in x.items()}
            if isinstance(x, list):
                return [strings(v) for v in x]
            return "abc" if isinstance(x, float) else x

        res.write_text(json.dumps(strings(json.loads(res.read_text()))))
    code, _, err = run_cli(monkeypatch, capsys, "report", run_copy)
    refused(code, err, "run")  # was UnicodeDecodeError / TypeError


def test_fixed_lag_shorter_than_a_keyframe(sim_run, tmp_path, monkeypatch, capsys) -> None:
    code, _, err = run_cli(monkeypatch, capsys, "track", sim_run.log, "--calibration",
                           sim_run.out / "calibration.yaml", "--config", sim_run.config.path,
                           "--mode", "fixed-lag", "--lag", "1e-9", "--out", tmp_path / "t")
    refused(code, err, "--lag 1e-09", "keyframe spacing")  # was IndexError: 'x0'


def test_attitude_graph_gtsam_failure_names_the_sensors(monkeypatch) -> None:
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    import handheld

    from roamcal.attitude import solve

    def indeterminate(*args: object, **kwargs: object) -> None:
        raise RuntimeError("\nIndeterminant linear system detected while working near "
                           "variable 7782220156096217089 (Symbol: l1).\n\nThorough...")

    monkeypatch.setattr(solve, "solve", indeterminate)
    stream, _ = handheld.handheld_stream(duration=12.0)
    with pytest.raises(AttitudeError) as err:
        calibrate_attitude(stream, handheld.attitude_config())
    text = str(err.value)
    assert "\n" not in text and "'imu'" in text and "'mag'" in text
    assert "Indeterminant linear system" in text and "estimate fewer" in text


def test_csv_run_files_written_by_roamcal_still_read(tmp_path) -> None:
    """The new checks accept what roamcal itself writes (CSV logs with variances)."""
    from roamcal.config import load_config
    from roamcal.io import load_stream

    config = load_config(CSV_RUN / "config.yaml")
    stream = load_stream(sorted(CSV_RUN.glob("*.csv")), config)
    for data in stream.values():
        assert data.drops.implausible == 0 and data.drops.default_covariance == 0
        assert np.isfinite(pd.DataFrame(data.table).drop(columns="t_ns").to_numpy()).all()
