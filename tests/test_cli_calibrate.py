"""``roamcal calibrate`` end to end: CSV and simulated MCAP in, four files out, exit codes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from cliutil import run_cli, run_main
from handheld import HANDHELD, HANDHELD_CONFIG, handheld_stream

from roamcal.report.trajectory import read_trajectory

ROAMCAL = Path(sys.executable).with_name("roamcal")
OUTPUTS = ("calibration.yaml", "trajectory.csv", "residuals.json", "config.used.yaml")


def run(args: list[str], monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
        ) -> tuple[int, str, str]:
    """Run roamcal.cli.main with these arguments; return (exit code, stdout, stderr)."""
    return run_cli(monkeypatch, capsys, *args, columns=None)


@pytest.fixture(scope="module")
def handheld_csv(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """Write a 30 s simulated hand-held log in the real file's CSV layout, and its config."""
    folder = tmp_path_factory.mktemp("handheld")
    stream, _ = handheld_stream(duration=30.0, disturbance=None)
    imu, mag = stream["imu"], stream["mag"]
    t = (imu.t_ns - imu.t_ns[0]) * 1e-9
    gyro = np.degrees(imu.values("gyro_x", "gyro_y", "gyro_z"))
    accel = imu.values("accel_x", "accel_y", "accel_z") / 9.80665
    field = mag.values("mag_x", "mag_y", "mag_z")
    header = ["Time (s)", *(f"Gyroscope {a} (deg/s)" for a in "XYZ"),
              *(f"Accelerometer {a} (g)" for a in "XYZ"),
              *(f"Magnetometer {a} (uT)" for a in "XYZ")]
    log = folder / "imu_mag_handheld.csv"
    np.savetxt(log, np.column_stack([t, gyro, accel, field]), delimiter=",", fmt="%.9g",
               header=",".join(header), comments="")
    config = folder / "handheld.yaml"
    config.write_text(yaml.safe_dump(HANDHELD_CONFIG))
    return log, config


@pytest.fixture(scope="module")
def calibrated_csv(handheld_csv: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory
                   ) -> tuple[Path, str]:
    """Run ``roamcal calibrate`` on the CSV once; return the output folder and stdout."""
    log, config = handheld_csv
    out = tmp_path_factory.mktemp("calibrated") / "run"
    code, stdout, err = run_main("calibrate", log, "--config", config, "--out", out)
    assert code == 0, err
    return out, stdout


def test_calibrate_csv_writes_the_four_files(calibrated_csv) -> None:
    out, stdout = calibrated_csv
    assert set(OUTPUTS) <= {p.name for p in out.iterdir()}
    doc = yaml.safe_load((out / "calibration.yaml").read_text())
    hard = doc["sensors"]["mag"]["hard_iron"]
    assert hard["unit"] == "uT" and np.allclose(hard["value"], [12.0, -5.0, 8.0], atol=0.4)
    assert doc["extras"]["pipeline"] == "attitude-only"
    assert "field-norm spread" in stdout and "mag.hard_iron" in stdout
    lines = (out / "trajectory.csv").read_text().splitlines()
    assert lines[0].startswith("t,x,y,z,qw")
    t = read_trajectory(out / "trajectory.csv")["t"].to_numpy()  # the log's clock: 0 to 29.99 s
    assert len(t) == 301 and t[0] == 0.0 and t[-1] == pytest.approx(29.99)  # 10 Hz and the end
    assert np.diff(t).max() == pytest.approx(0.1)


def test_existing_run_is_refused_unless_force(handheld_csv, tmp_path, monkeypatch, capsys
                                              ) -> None:
    log, config = handheld_csv
    out = tmp_path / "run"
    out.mkdir()
    (out / "calibration.yaml").write_text("sensors: {}\n")
    args = ["calibrate", str(log), "--config", str(config), "--out", str(out)]
    code, _, err = run(args, monkeypatch, capsys)
    assert code == 2
    assert "--force" in err and len(err.strip().splitlines()) == 1
    assert (out / "calibration.yaml").read_text() == "sensors: {}\n"  # untouched
    code, _, _ = run([*args, "--force"], monkeypatch, capsys)
    assert code == 0
    assert "mag" in yaml.safe_load((out / "calibration.yaml").read_text())["sensors"]


def test_calibration_chains_into_the_next_run(handheld_csv, calibrated_csv, tmp_path,
                                              monkeypatch, capsys) -> None:
    log, config = handheld_csv
    first = calibrated_csv[0]
    second = tmp_path / "second"
    code, _, err = run(["calibrate", str(log), "-c", str(config), "-o", str(second),
                        "--calibration", str(first / "calibration.yaml")], monkeypatch, capsys)
    assert code == 0
    assert "is not a parameter" not in err  # every calibrated parameter is a config key
    used = yaml.safe_load((second / "config.used.yaml").read_text())
    got = yaml.safe_load((first / "calibration.yaml").read_text())
    assert np.allclose(used["sensors"]["mag"]["params"]["hard_iron"],
                       got["sensors"]["mag"]["hard_iron"]["value"])
    assert np.allclose(used["sensors"]["imu"]["params"]["gyro_scale"],
                       got["sensors"]["imu"]["gyro_scale"]["value"])


@pytest.mark.parametrize("args, needle", [
    (["calibrate", "no_such.mcap"], "no such file"),
    (["calibrate", "{log}"], "config"),  # a CSV without --config
])
def test_bad_input_is_one_line_and_exit_2(args, needle, handheld_csv, tmp_path, monkeypatch,
                                          capsys) -> None:
    log, _ = handheld_csv
    monkeypatch.chdir(tmp_path)
    code, _, err = run([a.format(log=log) for a in args], monkeypatch, capsys)
    assert code == 2
    assert needle in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_simulated_mcap_uses_the_vehicle_graph(drive_40s, tmp_path, monkeypatch, capsys
                                               ) -> None:
    """The drive ``roamcal simulate --duration 40 --seed 3`` wrote (conftest.drive_40s)."""
    out = tmp_path / "run"
    code, stdout, _ = run(["calibrate", str(drive_40s / "drive.mcap"), "--config",
                           str(drive_40s / "config.yaml"), "--out", str(out)],
                          monkeypatch, capsys)
    assert code == 0, stdout
    doc = yaml.safe_load((out / "calibration.yaml").read_text())
    truth = yaml.safe_load((drive_40s / "truth.yaml").read_text())
    assert doc["datum"] == truth["datum"] and "vehicle graph" in stdout
    assert doc["sensors"]["mag"]["hard_iron"]["unit"] == "T"  # MagneticField keeps tesla
    assert doc["log"]["files"][0]["name"] == "drive.mcap"


@pytest.mark.slow
@pytest.mark.skipif(not HANDHELD.exists(), reason="real hand-held log absent")
def test_real_handheld_through_the_installed_command(tmp_path: Path) -> None:
    """The real hand-held log: 135 s, magnetometer at 20 Hz held to 100 Hz, two disturbances."""
    config = tmp_path / "handheld.yaml"
    config.write_text(yaml.safe_dump(HANDHELD_CONFIG))
    out = tmp_path / "out"
    proc = subprocess.run([str(ROAMCAL), "calibrate", str(HANDHELD), "--config", str(config),
                           "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "import summary" in proc.stderr  # the importer's drop table
    doc = yaml.safe_load((out / "calibration.yaml").read_text())
    assert doc["log"]["files"][0]["sha256"]
    spread = doc["extras"]["field_norm_spread"]["mag"]
    assert spread["before"] == pytest.approx(0.048, abs=0.002)
    # A still sensor's own noise spreads the norm by about 0.7 %: no calibration goes below
    # that; the honest bound reached is about 0.9 % over the undisturbed readings.
    assert spread["noise_floor"] == pytest.approx(0.0073, abs=0.001)
    assert spread["after_inliers"] < 0.0095
    assert spread["after_inliers"] < spread["before_inliers"]
    quiet = spread["undisturbed"]  # the same raw-chosen readings before and after
    assert quiet["after"] < quiet["before"] and quiet["count"] < spread["all"]["count"]
    sensors = doc["sensors"]
    assert np.all(np.abs(np.array(sensors["imu"]["gyro_bias"]["value"])) < 1e-3)
    assert np.all(np.abs(np.array(sensors["mag"]["soft_iron"]["value"]) - np.eye(3)) < 0.1)
    assert sensors["mag"]["hard_iron"]["unit"] == "uT"
    # the magnet near the sensor from about 100 s to 116 s is rejected
    import pandas as pd

    res = pd.read_csv(out / "residuals.csv")
    mag = res[(res.sensor == "mag") & (res.component == "x")]
    inside = (mag.t > 101) & (mag.t < 115)
    assert mag.outlier[inside].mean() > 0.95
    assert mag.outlier[~inside].mean() < 0.3


PHIDGETS = HANDHELD.parent / "phidgets_imu_mag_nan.bag"


@pytest.mark.slow
@pytest.mark.skipif(not PHIDGETS.exists(), reason="real Phidgets bag absent")
def test_ros_bag_without_config_is_auto_mapped(tmp_path, monkeypatch, capsys) -> None:
    """A ROS 1 bag, half its MagneticField samples NaN, upside down, turned about z only."""
    out = tmp_path / "out"
    code, stdout, err = run(["calibrate", str(PHIDGETS), "--out", str(out)], monkeypatch, capsys)
    assert code == 0, err
    assert "no --config" in stdout and "import summary" in err
    doc = yaml.safe_load((out / "calibration.yaml").read_text())
    sensors = doc["sensors"]
    mag_name = next(n for n, s in sensors.items() if s.get("kind") == "magnetometer")
    assert sensors[mag_name]["hard_iron"]["unit"] == "T"  # MagneticField stays in tesla
    spread = doc["extras"]["field_norm_spread"][mag_name]
    # turned about z only: hard iron plus per-axis scale (the z scale held) takes the spread
    # from 14 % to 5.6 %; the factor 3 asked before was met only by a soft iron with det < 0
    assert spread["after"] < spread["before"] / 2
    assert np.linalg.det(np.asarray(sensors[mag_name]["soft_iron"]["value"], float)) > 0
    imu_name = next(n for n, s in sensors.items() if s.get("kind") == "imu")
    assert "held at 1" in sensors[imu_name]["gyro_scale"]["note"]  # barely turned about x, y
