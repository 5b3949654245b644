"""Output writers: calibration.yaml (and reading it back into a config), trajectory.csv,
residuals.json, config.used.yaml."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from roamcal.config import Datum, load_calibration, load_config, merge_calibration, parse_config
from roamcal.errors import ConfigError
from roamcal.report import OUTPUT_FILES, write_outputs
from roamcal.report import calibration as cal
from roamcal.report import residuals as res
from roamcal.report import trajectory as traj
from roamcal.solution import ParamEstimate, SensorResiduals, Solution, SolverSummary

CONFIG_DOC = {
    "datum": {"lat": 45.0, "lon": 9.0, "alt": 100.0},
    "sensors": {
        "imu": {"kind": "imu", "topic": "/imu/data", "estimate": ["gyro_bias"]},
        "mag": {"kind": "magnetometer", "topic": "/imu/mag",
                "estimate": ["hard_iron", "soft_iron"]},
        "wheels": {"kind": "ackermann", "topic": "/wheels", "estimate": ["k_speed"]},
    },
}
T0_NS = 1_717_171_717_123_456_789
CORE_FILES = ("calibration.yaml", "trajectory.csv", "residuals.json", "config.used.yaml")


def _solution() -> Solution:
    soft = np.array([[1.01, 0.02, 0.0], [0.02, 0.98, -0.01], [0.0, -0.01, 1.0]])
    params = [
        ParamEstimate("imu", "gyro_bias", np.array([1e-3, -2e-3, 5e-4]),
                      np.array([1e-5, 1e-5, 2e-5]), "rad/s", True,
                      prior_sigma=np.full(3, 0.01), observable=True),
        ParamEstimate("imu", "accel_bias", np.zeros(3), None, "m/s^2", False),
        ParamEstimate("mag", "hard_iron", np.array([3e-6, -2e-6, 1e-6]),
                      np.array([1e-8, 1e-8, 2e-8]), "T", True, observable=True),
        ParamEstimate("mag", "soft_iron", soft, np.full((3, 3), 1e-3), "1", True,
                      observable=np.bool_(True)),
        ParamEstimate("wheels", "k_speed", np.float64(0.0584), np.float64(2e-5),
                      "m/s per raw unit", True, prior_sigma=np.float64(0.5), observable=False,
                      note="barely observable"),
        ParamEstimate("imu", "temperature_coeff", np.ones(3), np.full(3, 1e-3), "1", True),
    ]
    t_ns = T0_NS + np.arange(5, dtype=np.int64) * 100_000_000
    trajectory = pd.DataFrame({"t": t_ns * 1e-9, "t_ns": t_ns, "x": np.arange(5.0),
                               "y": [0.1] * 5, "z": [np.nan] * 5, "qw": [1.0] * 5,
                               "qx": [0.0] * 5, "qy": [0.0] * 5, "qz": [0.0] * 5,
                               "extra": [7] * 5})
    table = pd.DataFrame({"t_ns": t_ns, "e": [0.1, -0.1, 0.2, -0.2, 9.0],
                          "w_e": [1.0, -1.0, 2.0, -2.0, 90.0],
                          "downweighted": [False, False, True, False, False],
                          "outlier": [False, False, False, False, True]})
    residuals = {"gnss": SensorResiduals("gnss", "gnss", ("e",), ("m",), table, 1)}
    solver = SolverSummary(iterations=7, initial_error=100.0, final_error=1.5, seconds=0.2,
                           converged=True, n_keyframes=5, n_factors=20)
    return Solution(params=params, trajectory=trajectory, residuals=residuals, solver=solver,
                    datum=Datum(45.0, 9.0, 100.0), notes=["a note"],
                    correlations=[("imu.gyro_bias[0]", "mag.hard_iron[1]", 0.93)],
                    extras={"spread": np.float64(0.01), "nested": {"a": np.arange(2)}})


def test_trajectory_keeps_nanoseconds_at_epoch_scale(tmp_path: Path) -> None:
    path = traj.write_trajectory(tmp_path / "trajectory.csv", _solution().trajectory)
    text = path.read_text().splitlines()
    assert text[0] == "t,x,y,z,qw,qx,qy,qz"  # contract order, unknown columns left out
    assert text[1].startswith("1717171717.123456789,0,0.1,,1,")  # unknown z is empty
    back = traj.read_trajectory(path)
    assert back["t_ns"].tolist() == _solution().trajectory["t_ns"].tolist()


def test_format_seconds_handles_negative_and_zero() -> None:
    assert traj.format_seconds(np.array([0, -1, 1_500_000_000])).tolist() == [
        "0.000000000", "-0.000000001", "1.500000000"]


def test_residuals_json_statistics_leave_outliers_out(tmp_path: Path) -> None:
    doc = json.loads(res.write_residuals(tmp_path / "r.json", _solution()).read_text())
    g = doc["sensors"]["gnss"]
    assert g["count"] == 4 and g["outliers"] == 1 and g["downweighted"] == 1
    assert g["rms"] == pytest.approx(np.sqrt(np.mean([0.01, 0.01, 0.04, 0.04])))
    assert g["whitened_rms"] == pytest.approx(np.sqrt(np.mean([1, 1, 4, 4])))
    assert g["max"] == pytest.approx(2.0)
    comp = g["components"]["e"]
    assert comp["unit"] == "m" and comp["mean"] == pytest.approx(0.0)
    assert comp["p95"] == pytest.approx(np.percentile([0.1, 0.1, 0.2, 0.2], 95))


def test_calibration_yaml_schema(tmp_path: Path) -> None:
    log = tmp_path / "drive.mcap"
    log.write_bytes(b"\x89MCAP0\r\n" + b"x" * 100)
    config = parse_config(CONFIG_DOC, "cfg.yaml", "abc")
    path = cal.write_calibration(tmp_path / "calibration.yaml", _solution(), config=config,
                                 logs=[log])
    doc = yaml.safe_load(path.read_text())
    assert doc["roamcal_version"]
    gyro = doc["sensors"]["imu"]["gyro_bias"]
    assert gyro["value"] == [1e-3, -2e-3, 5e-4] and gyro["sigma"] == [1e-5, 1e-5, 2e-5]
    assert gyro["unit"] == "rad/s" and gyro["estimated"] is True and gyro["fixed"] is False
    accel = doc["sensors"]["imu"]["accel_bias"]
    assert accel["sigma"] is None and accel["fixed"] is True
    assert np.array(doc["sensors"]["mag"]["soft_iron"]["value"]).shape == (3, 3)
    assert doc["sensors"]["mag"]["hard_iron"]["unit"] == "T"
    assert doc["sensors"]["wheels"]["k_speed"]["value"] == pytest.approx(0.0584)
    assert doc["sensors"]["wheels"]["k_speed"]["observable"] is False
    assert doc["sensors"]["imu"]["kind"] == "imu"
    import hashlib
    assert doc["log"]["files"][0]["sha256"] == hashlib.sha256(log.read_bytes()).hexdigest()
    assert doc["datum"] == {"lat": 45.0, "lon": 9.0, "alt": 100.0}
    assert doc["solver"]["iterations"] == 7 and doc["solver"]["converged"] is True
    assert doc["config"] == {"path": "cfg.yaml", "sha256": "abc"}
    assert doc["notes"] == ["a note"]
    assert doc["correlations"][0]["rho"] == pytest.approx(0.93)
    assert doc["extras"]["nested"]["a"] == [0, 1]


def test_calibration_round_trips_into_a_config(tmp_path: Path) -> None:
    config = parse_config(CONFIG_DOC)
    path = cal.write_calibration(tmp_path / "calibration.yaml", _solution(), config=config)
    merged, skipped = merge_calibration(config, path)
    assert merged.sensors["imu"].param("gyro_bias") == [1e-3, -2e-3, 5e-4]
    assert np.allclose(merged.sensors["mag"].param("soft_iron"),
                       _solution().param("mag", "soft_iron").value)
    assert merged.sensors["wheels"].param("k_speed") == pytest.approx(0.0584)
    assert merged.sensors["imu"].estimate == ("gyro_bias",)  # only values change
    assert skipped == ["imu.temperature_coeff"]  # not a parameter the imu kind knows
    # the file's entries are also valid config params: {value, sigma, ...} mappings
    doc = yaml.safe_load(path.read_text())
    cfg_doc = {"sensors": {name: {**CONFIG_DOC["sensors"][name],
                                  "params": {k: v for k, v in entries.items()
                                             if isinstance(v, dict) and k != "temperature_coeff"}}
                           for name, entries in doc["sensors"].items()}}
    again = parse_config(cfg_doc)
    assert again.sensors["mag"].param("hard_iron") == [3e-6, -2e-6, 1e-6]


def test_merge_rejects_a_malformed_calibration(tmp_path: Path) -> None:
    config = parse_config(CONFIG_DOC)
    bad = tmp_path / "bad.yaml"
    bad.write_text("sensors:\n  imu:\n    gyro_bias: {value: [1, 2]}\n")
    with pytest.raises(ConfigError, match=r"sensors\.imu\.gyro_bias"):
        merge_calibration(config, bad)
    (tmp_path / "not.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="not a calibration file"):
        load_calibration(tmp_path / "not.yaml")


def test_write_outputs_writes_all_four_atomically(tmp_path: Path) -> None:
    config = parse_config(CONFIG_DOC)
    out = tmp_path / "run"
    files = write_outputs(out, _solution(), config)
    names = {p.name for p in out.iterdir()}
    assert set(CORE_FILES) <= names and names <= set(OUTPUT_FILES)
    assert {p.name for p in files} == names
    assert files[-1].name == "calibration.yaml"  # written last: it marks a finished run
    used = load_config(out / "config.used.yaml")
    assert set(used.sensors) == set(config.sensors)
    write_outputs(out, _solution(), config)  # replacing is fine at this level
    assert {p.name for p in out.iterdir()} == names  # no temporaries or staging left
