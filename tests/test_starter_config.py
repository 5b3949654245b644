"""Starter configs that calibrate: simulate -> inspect --write-config -> calibrate --config.

Placements come from the log's /tf_static; CSV headers are recognised; custom topics become
commented stubs; an existing file needs --force; inspect --config runs calibrate's checks.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from cliutil import run_cli

from roamcal import sim
from roamcal.config import load_config, parse_config
from roamcal.io import load_stream

TOPIC_SENSOR = {"/imu/data": "imu", "/gnss/fix": "gnss", "/imu/mag": "mag"}


MOUNT = {"imu_position": (0.25, -0.1, 0.4), "imu_rotation_rpy": (0.02, -0.03, 0.5),
         "mag_rotation_rpy": (0.0, 0.1, -0.2), "lever_arm": (0.9, 0.3, 1.4)}


@pytest.fixture(scope="module")
def mounted(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The 40 s drive (seed 3) with the sensors mounted at MOUNT, as MCAP, ROS 1 and ROS 2."""
    folder = tmp_path_factory.mktemp("mounted")
    opts = sim.SimOptions(duration_s=40.0, seed=3, **MOUNT)  # type: ignore[arg-type]
    sim.simulate_to_dir(folder, opts, formats=("mcap", "ros1", "ros2"))
    return folder


def test_round_trip_calibrates_every_parameter_within_three_sigma(
        drive_40s: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    log = drive_40s / "drive.mcap"
    cfg = tmp_path / "starter.yaml"
    code, _, _ = run_cli(monkeypatch, capsys, "inspect", log, "--write-config", cfg)
    assert code == 0
    code, _, err = run_cli(monkeypatch, capsys, "calibrate", log, "--config", cfg,
                           "--out", tmp_path / "out")
    assert code == 0, err
    truth = yaml.safe_load((drive_40s / "truth.yaml").read_text())["sensors"]
    got = yaml.safe_load((tmp_path / "out" / "calibration.yaml").read_text())["sensors"]
    names = {s.name: TOPIC_SENSOR[s.topic] for s in load_config(cfg).sensors.values()}
    checked = []
    for name, sensor in names.items():
        for param, entry in got[name].items():
            if not isinstance(entry, dict) or not entry.get("estimated"):
                continue
            value = np.asarray(entry["value"], float)
            sigma = np.asarray(entry["sigma"], float)
            true = np.asarray(truth[sensor][param]["value"], float)
            z = np.abs(value - true) / sigma
            assert np.all(z < 3.0), (name, param, value, true, sigma)
            checked.append(f"{sensor}.{param}")
    assert set(checked) >= {"imu.gyro_bias", "imu.accel_bias", "gnss.lever_arm",
                            "mag.hard_iron", "mag.soft_iron", "mag.field"}
    # the field was estimated because the starter config says so, not silently guessed
    assert "field" in load_config(cfg).sensors["imu_mag"].estimate


@pytest.mark.parametrize("fmt", ["mcap", "ros1", "ros2"])
def test_tf_static_placements_read_back_equal_to_the_truth(
        mounted: Path, tmp_path: Path, fmt: str, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    mount = MOUNT
    log = sim.log_path(mounted, "drive", fmt)
    cfg = tmp_path / "starter.yaml"
    code, _, err = run_cli(monkeypatch, capsys, "inspect", log, "--write-config", cfg)
    assert code == 0, err
    sensors = {s.topic: s for s in load_config(cfg).sensors.values()}
    imu, gnss, mag = sensors["/imu/data"], sensors["/gnss/fix"], sensors["/imu/mag"]
    assert imu.position == pytest.approx(mount["imu_position"], abs=1e-9)
    assert imu.rotation_rpy == pytest.approx(mount["imu_rotation_rpy"], abs=1e-9)
    assert gnss.param("lever_arm") == pytest.approx(mount["lever_arm"], abs=1e-9)
    assert mag.rotation_rpy == pytest.approx(mount["mag_rotation_rpy"], abs=1e-9)
    text = cfg.read_text()
    assert "# placement from /tf_static: base_link -> imu_link (header.frame_id of /imu/data)" \
        in text
    assert "base_link -> mag_link" in text


def test_custom_topic_is_a_commented_stub_listing_its_fields(
        drive_40s: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    log = drive_40s / "drive.bag"
    cfg = tmp_path / "starter.yaml"
    assert run_cli(monkeypatch, capsys, "inspect", log, "--write-config", cfg)[0] == 0
    text = cfg.read_text()
    stub = [ln for ln in text.splitlines() if ln.startswith("  #")]
    assert any("/quadrivio/odometry (quadrivio/msg/QuadOdometry)" in ln for ln in stub)
    assert {"  #     speed", "  #     steer", "  #     brake"} <= set(stub)
    config = load_config(cfg)  # the stub is a comment: the config reads only mapped topics
    assert {s.topic for s in config.sensors.values()} == set(TOPIC_SENSOR)
    # uncommenting the stub with its fields gives a sensor that reads the wheel readings
    doc = yaml.safe_load(text)
    doc["sensors"]["wheels"] = {"kind": "ackermann", "topic": "/quadrivio/odometry",
                                "fields": {"speed": "speed", "steer": "steer"}}
    stream = load_stream([log], parse_config(doc))
    o = sim.SimOptions()  # the wheels start late and stop early by the simulator's default spans
    span = 40.0 - dict(o.late_start_s)["wheels"] - dict(o.early_stop_s)["wheels"]
    assert len(stream["wheels"]) == round(span * o.wheels_rate_hz)


def test_write_config_refuses_an_existing_file_without_force(
        drive_40s: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    log = drive_40s / "drive.mcap"
    cfg = tmp_path / "mine.yaml"
    cfg.write_text("# hand edited\n")
    code, _, err = run_cli(monkeypatch, capsys, "inspect", log, "--write-config", cfg)
    assert code == 2
    assert err.count("\n") == 1 and "mine.yaml" in err and "--force" in err
    assert cfg.read_text() == "# hand edited\n"
    code, _, _ = run_cli(monkeypatch, capsys, "inspect", log, "--write-config", cfg, "--force")
    assert code == 0 and "imu_data:" in cfg.read_text()


def test_inspect_config_reports_what_calibrate_would_refuse(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    opts = sim.SimOptions(duration_s=8.0, seed=1)  # shorter than the 10 s a calibration needs
    sim.simulate_to_dir(tmp_path, opts)
    log, cfg = tmp_path / "drive.mcap", tmp_path / "config.yaml"
    code, _, err = run_cli(monkeypatch, capsys, "inspect", log, "--config", cfg)
    assert code == 2
    assert "calibrate would refuse" in err and "covers only 8.0 s" in err
    code, _, err_cal = run_cli(monkeypatch, capsys, "calibrate", log, "--config", cfg,
                               "--out", tmp_path / "out")
    assert code == 2 and "covers only 8.0 s" in err_cal
    assert not (tmp_path / "out" / "calibration.yaml").exists()


def test_inspect_config_passes_a_good_config(drive_40s: Path, monkeypatch: pytest.MonkeyPatch,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run_cli(monkeypatch, capsys, "inspect", drive_40s / "drive.mcap",
                           "--config", drive_40s / "config.yaml")
    assert code == 0 and "calibrate's checks pass (vehicle graph)" in out


def test_csv_log_is_inspected_with_columns_and_units_flagged(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    sim.simulate_to_dir(tmp_path, sim.SimOptions(duration_s=20.0, seed=2), formats=("csv",))
    imu_csv = tmp_path / "drive_csv" / "imu.csv"
    # a vendor-style header: aliases, gyro unit written, accel unit not
    table = np.loadtxt(imu_csv, delimiter=",", skiprows=1)[:, :7]
    vendor = tmp_path / "vendor.csv"
    head = "Time,Gyroscope X (rad/s),Gyroscope Y (rad/s),Gyroscope Z (rad/s),AccX,AccY,AccZ"
    t = (table[:, 0] - table[0, 0]) * 1e-9
    np.savetxt(vendor, np.column_stack([t, table[:, 1:]]), delimiter=",", header=head,
               comments="", fmt="%.10g")
    cfg = tmp_path / "starter.yaml"
    code, out, err = run_cli(monkeypatch, capsys, "inspect", vendor, "--write-config", cfg)
    assert code == 0, err
    assert "vendor" in out and "100.00" in out  # a row with the 100 Hz rate
    text = cfg.read_text()
    assert "# recognised by aliases: t <- 'Time', gyro_x <- 'Gyroscope X (rad/s)'" in text
    assert "GUESSED (not in the header, check): accel, t" in text
    assert "from the header: gyro" in text
    assert "no position source" not in text  # an IMU-only log calibrates attitude-only
    config = load_config(cfg)
    (imu,) = config.sensors.values()
    assert imu.file == "vendor.csv" and imu.units == {"gyro": "rad/s", "accel": "m/s^2", "t": "s"}
    assert "gyro_scale" in imu.estimate  # IMU-only: the attitude-only graph estimates it
    stream = load_stream([vendor], config)
    assert np.allclose(stream[imu.name].values("gyro_x", "gyro_y", "gyro_z"), table[:, 1:4])


def test_warns_when_the_log_has_no_imu(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    sim.simulate_to_dir(tmp_path, sim.SimOptions(duration_s=10.0), formats=("csv",))
    cfg = tmp_path / "starter.yaml"
    code, _, err = run_cli(monkeypatch, capsys, "inspect", tmp_path / "drive_csv" / "gnss.csv",
                           "--write-config", cfg)
    assert code == 0
    assert "warning: no IMU" in err and "# WARNING: no IMU" in cfg.read_text()


def test_simulate_writes_truth_tum_matching_truth_csv(tmp_path: Path) -> None:
    sim.simulate_to_dir(tmp_path, sim.SimOptions(duration_s=10.0, seed=4))
    from evo.tools import file_interface  # evo reads it as `evo_ape tum truth.tum ...` does

    tum = file_interface.read_tum_trajectory_file(str(tmp_path / "truth.tum"))
    truth = sim.simulate(sim.SimOptions(duration_s=10.0, seed=4)).truth
    assert tum.num_poses == len(truth)
    assert np.allclose(tum.timestamps, truth["t_ns"] * 1e-9, atol=1e-6, rtol=0)
    assert np.allclose(tum.positions_xyz, truth[["x", "y", "z"]], atol=1e-6)
    assert np.allclose(tum.orientations_quat_wxyz, truth[["qw", "qx", "qy", "qz"]], atol=1e-8)


def test_vehicle_graph_estimates_a_field_neither_given_nor_estimated(tmp_path: Path) -> None:
    from roamcal import pipeline

    result = sim.simulate(sim.SimOptions(duration_s=40.0, seed=5))
    doc = result.config
    mag = doc["sensors"]["mag"]
    mag["params"].pop("field")
    mag["estimate"] = ["hard_iron", "soft_iron"]
    config = parse_config(doc)
    assert pipeline.check(result.stream, config).notes[0].startswith("mag.field: estimated")
    sol, _ = pipeline.solve(result.stream, config)
    field = sol.param("mag", "field")
    assert field.estimated and any(n.startswith("mag.field: estimated") for n in sol.notes)
    truth = result.calibration["sensors"]["mag"]
    for name in ("hard_iron", "field"):
        p = sol.param("mag", name)
        err = np.abs(p.value - np.asarray(truth[name]["value"], float))
        assert np.all(err < 3 * p.sigma), (name, p.value, p.sigma)
