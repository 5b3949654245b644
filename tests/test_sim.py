"""The simulator: deterministic, right rates, and physically consistent with its own truth."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pymap3d
import pytest
import yaml

from roamcal import geometry as geo
from roamcal import sim
from roamcal.config import parse_config
from roamcal.errors import RoamcalError
from roamcal.units import G0

LEVER = (0.9, -0.05, 0.8)
RPY = (0.02, -0.03, 0.1)


@pytest.fixture(scope="module")
def clean() -> sim.SimResult:
    """A noiseless 40 s drive with the IMU away from the base origin and rotated."""
    return sim.simulate(sim.SimOptions(duration_s=40.0, seed=3, noiseless=True, diff_drive=True,
                                       imu_position=LEVER, imu_rotation_rpy=RPY))


@pytest.fixture(scope="module")
def noisy() -> sim.SimResult:
    return sim.simulate(sim.SimOptions(duration_s=200.0, seed=5, diff_drive=True))


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def exp_so3(v: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(v))
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    if th < 1e-12:
        return np.eye(3) + k
    return np.eye(3) + np.sin(th) / th * k + (1 - np.cos(th)) / th**2 * k @ k


def truth_at(result: sim.SimResult, t_ns: np.ndarray, cols: list[str],
             lag_s: float = 0.0) -> np.ndarray:
    """Linearly interpolate truth columns at other stamps (sensors are offset by a few ms), for
    readings stamped ``lag_s`` late (the truth at stamp − lag)."""
    tt = (result.truth["t_ns"].to_numpy() - result.truth["t_ns"].iloc[0]) * 1e-9
    ts = (t_ns - result.truth["t_ns"].iloc[0]) * 1e-9 - lag_s
    return np.stack([np.interp(ts, tt, result.truth[c].to_numpy()) for c in cols], axis=1)


# ---------------------------------------------------------------- determinism


def test_same_seed_gives_identical_measurements_and_truth() -> None:
    a = sim.simulate(sim.SimOptions(duration_s=20.0, seed=11))
    b = sim.simulate(sim.SimOptions(duration_s=20.0, seed=11))
    for name in a.stream:
        pd.testing.assert_frame_equal(a.stream[name].table, b.stream[name].table)
    pd.testing.assert_frame_equal(a.truth, b.truth)
    assert a.calibration == b.calibration and a.config == b.config


def test_other_seed_changes_noise_but_not_the_path() -> None:
    a = sim.simulate(sim.SimOptions(duration_s=20.0, seed=1))
    b = sim.simulate(sim.SimOptions(duration_s=20.0, seed=2))
    assert not np.allclose(a.stream["imu"].values("gyro_x"), b.stream["imu"].values("gyro_x"))
    np.testing.assert_array_equal(a.truth[["x", "y", "z"]], b.truth[["x", "y", "z"]])


def test_simulate_to_dir_is_byte_identical_for_the_same_seed(tmp_path: Path) -> None:
    opts = sim.SimOptions(duration_s=15.0, seed=4, diff_drive=True)
    first = sim.simulate_to_dir(tmp_path / "a", opts, formats=("csv", "mcap"), name="run")
    second = sim.simulate_to_dir(tmp_path / "b", opts, formats=("csv", "mcap"), name="run")
    assert [p.name for p in first] == [p.name for p in second]
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*")
                   if p.is_file())
    assert {str(f) for f in files} >= {"truth.csv", "truth.yaml", "config.yaml", "run.mcap",
                                      "run_csv/imu.csv", "run_csv/diff.csv",
                                      "run_csv/config.yaml"}
    for rel in files:
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel
    assert not [p for p in (tmp_path / "a").rglob(".*")], "temporary files left behind"


# ---------------------------------------------------------------- rates, counts, options


def test_rates_counts_and_outage() -> None:
    res = sim.simulate(sim.SimOptions(duration_s=30.0, seed=0, diff_drive=True,
                                      gnss_outage_s=(10.0, 15.0), late_start_s=(),
                                      early_stop_s=(), gnss_lag_s=0.0, wheel_lag_s=0.0))
    s = res.stream
    assert {n: len(d) for n, d in s.items()} == {"imu": 3000, "gnss": 150 - 25, "mag": 1500,
                                                  "wheels": 1500, "diff": 1500}
    assert s["imu"].rate_hz == pytest.approx(100.0)
    assert s["mag"].rate_hz == pytest.approx(50.0)
    tau = (s["gnss"].t_ns - s.t0_ns) * 1e-9
    assert not np.any((tau >= 10.0) & (tau <= 15.0))
    assert np.diff(tau[tau < 10]).max() == pytest.approx(0.2)
    assert len(res.truth) == 3000
    assert res.stream["mag"].units == {"mag": "T"}


def test_sensors_start_and_stop_apart_by_default() -> None:
    """By default the GNSS gets its first fix 1.2 s after the IMU starts and loses it 0.7 s
    before the IMU stops; each sensor stays on its own sample grid."""
    o = sim.SimOptions(duration_s=30.0, seed=0, diff_drive=True)
    s = sim.simulate(o).stream
    imu = (s["imu"].t_ns - s.t0_ns) * 1e-9
    assert imu[0] == 0.0 and imu[-1] == pytest.approx(30.0 - 0.01)
    lags = {"gnss": o.gnss_lag_s, "wheels": o.wheel_lag_s, "diff": o.wheel_lag_s, "mag": 0.0}
    late, early = dict(o.late_start_s), dict(o.early_stop_s)
    assert late["gnss"] >= 1.0 and early["gnss"] >= 0.5
    for name, lag in lags.items():
        tau = (s[name].t_ns - s.t0_ns) * 1e-9 - lag  # when each reading was taken
        period = 1.0 / s[name].rate_hz
        assert late[name] <= tau[0] < late[name] + period, name
        assert 30.0 - early[name] - period <= tau[-1] < 30.0 - early[name], name


def test_stands_still_at_the_start_then_drives_2_to_8_ms_with_turns_both_ways(
        noisy: sim.SimResult) -> None:
    tr = noisy.truth
    tau = (tr["t_ns"] - tr["t_ns"].iloc[0]).to_numpy() * 1e-9
    speed = np.linalg.norm(tr[["vx", "vy", "vz"]].to_numpy(), axis=1)
    assert np.all(speed[tau < 5.0] == 0.0)
    cruising = speed[(tau > 12.0) & (tau < 140.0)]
    assert cruising.min() > 1.5 and cruising.max() < 8.5
    assert speed.max() > 7.0 and np.percentile(cruising, 10) < 3.5
    wz = tr["wz"].to_numpy()
    assert wz.max() > 0.3 and wz.min() < -0.3, "turns both ways"
    rot = quat_to_matrix(tr[["qw", "qx", "qy", "qz"]].to_numpy())
    pitch = np.degrees(np.arcsin(-rot[:, 2, 0]))
    roll = np.degrees(np.arctan2(rot[:, 2, 1], rot[:, 2, 2]))
    assert 3.0 < np.abs(pitch).max() < 12.0 and 3.0 < np.abs(roll).max() < 12.0
    # stop after 150 s (not at the start)
    stopped = tau[(speed == 0.0) & (tau > 5.0)]
    assert len(stopped) and 140.0 < stopped.min() < 160.0


def test_bad_options_raise_roamcal_errors() -> None:
    with pytest.raises(RoamcalError, match="T0:T1"):
        sim.parse_window("60")
    with pytest.raises(RoamcalError, match="T0 < T1"):
        sim.parse_window("90:60")
    assert sim.parse_window("60:90.5") == (60.0, 90.5)
    with pytest.raises(RoamcalError, match="duration"):
        sim.SimOptions(duration_s=3.0)
    with pytest.raises(RoamcalError, match="whole number of ms"):
        sim.SimOptions(imu_rate_hz=300.0)


def test_cli_simulate_bad_window_exits_2_with_one_line(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-c", "from roamcal.cli import main; main()", "simulate", "--out",
         str(tmp_path / "o"), "--duration", "10", "--gnss-outage", "abc"],
        capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "--gnss-outage" in proc.stderr and "Traceback" not in proc.stderr


# ---------------------------------------------------------------- physical consistency


def test_integrating_the_imu_reproduces_the_truth(clean: sim.SimResult) -> None:
    """Strapdown integration of 10 s of driving (IMU at a lever arm, rotated) tracks the truth."""
    o = clean.options
    tr, imu = clean.truth, clean.stream["imu"]
    r_bs, lever = geo.rpy_to_matrix(o.imu_rotation_rpy), np.array(o.imu_position)
    rot = quat_to_matrix(tr[["qw", "qx", "qy", "qz"]].to_numpy())
    p, v, w = (tr[c].to_numpy() for c in (["x", "y", "z"], ["vx", "vy", "vz"], ["wx", "wy", "wz"]))
    gyro = imu.values("gyro_x", "gyro_y", "gyro_z") - np.array(o.gyro_bias)
    acc = imu.values("accel_x", "accel_y", "accel_z") - np.array(o.accel_bias)
    g, dt, k0, n = np.array([0.0, 0.0, -G0]), 0.01, 1500, 1000
    rs = rot[k0] @ r_bs
    ps = p[k0] + rot[k0] @ lever
    vs = v[k0] + rot[k0] @ np.cross(w[k0], lever)
    for k in range(k0, k0 + n):
        a0 = rs @ acc[k] + g
        rn = rs @ exp_so3(0.5 * (gyro[k] + gyro[k + 1]) * dt)
        a1 = rn @ acc[k + 1] + g
        ps = ps + vs * dt + (a0 / 3 + a1 / 6) * dt * dt
        vs = vs + 0.5 * (a0 + a1) * dt
        rs = rn
    k = k0 + n
    travelled = np.linalg.norm(np.diff(p[k0:k + 1], axis=0), axis=1).sum()
    assert travelled > 30.0
    assert np.linalg.norm(ps - (p[k] + rot[k] @ lever)) < 0.005
    err = (rot[k] @ r_bs).T @ rs
    assert np.degrees(np.arccos(np.clip((np.trace(err) - 1) / 2, -1, 1))) < 0.01


def test_standing_imu_reads_gravity_and_biases(clean: sim.SimResult) -> None:
    o = clean.options
    imu = clean.stream["imu"]
    still = (imu.t_ns - imu.t_ns[0]) * 1e-9 < 4.0
    np.testing.assert_allclose(imu.values("gyro_x", "gyro_y", "gyro_z")[still],
                               np.tile(o.gyro_bias, (still.sum(), 1)), atol=1e-12)
    f = imu.values("accel_x", "accel_y", "accel_z")[still] - np.array(o.accel_bias)
    np.testing.assert_allclose(np.linalg.norm(f, axis=1), G0, rtol=1e-9)


def test_velocity_is_along_body_x(clean: sim.SimResult) -> None:
    tr = clean.truth
    rot = quat_to_matrix(tr[["qw", "qx", "qy", "qz"]].to_numpy())
    v_body = np.einsum("nji,nj->ni", rot, tr[["vx", "vy", "vz"]].to_numpy())
    assert np.abs(v_body[:, 1:]).max() < 1e-9
    assert v_body[:, 0].min() >= -1e-12


def test_ackermann_readings_give_the_true_speed_and_yaw_rate(clean: sim.SimResult) -> None:
    o = clean.options
    wh = clean.stream["wheels"]
    v = o.k_speed * wh.values("speed")[:, 0]
    omega = v * np.tan(o.k_steer * wh.values("steer")[:, 0] + o.steer_offset) / o.wheelbase
    assert o.wheel_lag_s > 0.0
    truth = truth_at(clean, wh.t_ns, ["vx", "vy", "vz", "wz"], lag_s=o.wheel_lag_s)
    np.testing.assert_allclose(v, np.linalg.norm(truth[:, :3], axis=1), atol=2e-4)
    np.testing.assert_allclose(omega, truth[:, 3], atol=2e-4)
    assert np.abs(wh.values("steer")).max() > 0.15, "steering exercised"


def test_diff_drive_readings_give_the_true_speed_and_yaw_rate(clean: sim.SimResult) -> None:
    o = clean.options
    d = clean.stream["diff"]
    rl, rr = o.wheel_radius_left * d.values("wheel_left")[:, 0], \
        o.wheel_radius_right * d.values("wheel_right")[:, 0]
    truth = truth_at(clean, d.t_ns, ["vx", "vy", "vz", "wz"], lag_s=o.wheel_lag_s)
    np.testing.assert_allclose((rl + rr) / 2, np.linalg.norm(truth[:, :3], axis=1), atol=2e-4)
    np.testing.assert_allclose((rr - rl) / o.track_width, truth[:, 3], atol=2e-4)


def test_magnetometer_follows_the_vector_field_model(clean: sim.SimResult) -> None:
    o = clean.options
    m = clean.stream["mag"]
    h = np.array(o.mag_field_t)
    h_s = np.linalg.solve(np.array(o.soft_iron),
                          (m.values("mag_x", "mag_y", "mag_z") - np.array(o.hard_iron_t)).T).T
    np.testing.assert_allclose(np.linalg.norm(h_s, axis=1), np.linalg.norm(h), rtol=1e-12)
    q = truth_at(clean, m.t_ns, ["qw", "qx", "qy", "qz"])
    # the magnetometer shares the IMU's chip, so its mounting by default
    assert o.mag_rpy == pytest.approx(o.imu_rotation_rpy)
    rot = quat_to_matrix(q / np.linalg.norm(q, axis=1, keepdims=True)) \
        @ geo.rpy_to_matrix(o.mag_rpy)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", rot, h_s), np.tile(h, (len(q), 1)),
                               atol=1e-3 * np.linalg.norm(h))
    raw_norm = np.linalg.norm(m.values("mag_x", "mag_y", "mag_z"), axis=1)
    assert raw_norm.std() / raw_norm.mean() > 0.01, "distortion visible in the raw norm"


def test_gnss_fixes_are_the_antenna_position_around_the_datum(clean: sim.SimResult,
                                                              noisy: sim.SimResult) -> None:
    for res, tol in ((clean, 1e-3), (noisy, None)):
        o = res.options
        g = res.stream["gnss"]
        e, n, u = pymap3d.geodetic2enu(*g.values("lat", "lon", "alt").T, *o.datum)
        meas = np.stack([e, n, u], axis=1)
        tr = truth_at(res, g.t_ns, ["x", "y", "z", "qw", "qx", "qy", "qz"], lag_s=o.gnss_lag_s)
        rot = quat_to_matrix(tr[:, 3:] / np.linalg.norm(tr[:, 3:], axis=1, keepdims=True))
        antenna = tr[:, :3] + rot @ np.array(o.lever_arm)
        err = meas - antenna
        if tol is not None:
            assert np.abs(err).max() < tol
        else:
            sig = o.gnss_sigma_m
            np.testing.assert_allclose(err.std(axis=0), [sig, sig, 1.5 * sig], rtol=0.15)
            np.testing.assert_allclose(g.values("var_e", "var_n", "var_u")[0],
                                       [sig**2, sig**2, (1.5 * sig) ** 2])


def test_noise_levels_match_the_config(noisy: sim.SimResult) -> None:
    o = noisy.options
    clean_run = sim.simulate(sim.SimOptions(duration_s=200.0, seed=5, diff_drive=True,
                                            noiseless=True))
    d = noisy.stream["imu"].values("gyro_x") - clean_run.stream["imu"].values("gyro_x")
    bias_drift = noisy.truth["bg_x"].to_numpy() - o.gyro_bias[0]
    assert np.std(d[:, 0] - bias_drift) == pytest.approx(o.gyro_noise * 10.0, rel=0.05)
    cfg = noisy.config["sensors"]["imu"]["noise"]
    assert cfg["gyro"] == o.gyro_noise and cfg["accel_bias_walk"] == o.accel_bias_walk


# ---------------------------------------------------------------- truth and config


def test_config_validates_and_starts_ten_percent_off(noisy: sim.SimResult) -> None:
    cfg = parse_config(noisy.config, "sim")
    assert set(cfg.sensors) == {"imu", "gnss", "mag", "wheels", "diff"}
    assert cfg.sensors["wheels"].fields == {"speed": "speed", "steer": "steer"}
    assert cfg.sensors["diff"].fields == {"wheel_left": "velocity[0]",
                                          "wheel_right": "velocity[1]"}
    truth = noisy.calibration["sensors"]
    for name, s in cfg.sensors.items():
        assert s.topic == sim._TOPICS[name]
        assert s.estimate
        if name in ("gnss", "wheels", "diff"):  # the stamp lag is what is unknown: starts at 0
            assert "time_offset" in s.estimate and s.param("time_offset") == 0.0
        for p in (p for p in s.estimate if p != "time_offset"):
            init = np.asarray(s.param(p), dtype=float)
            true = np.asarray(truth[name][p]["value"], dtype=float)
            np.testing.assert_allclose(np.abs(init - true), 0.1 * np.abs(true), rtol=1e-6,
                                       atol=1e-15)
    assert cfg.datum is not None and (cfg.datum.lat, cfg.datum.lon) == (45.47, 9.23)


def test_truth_init_config_holds_the_truth() -> None:
    res = sim.simulate(sim.SimOptions(duration_s=10.0, truth_init=True))
    cfg = parse_config(res.config, "sim")
    truth = res.calibration["sensors"]
    for name, s in cfg.sensors.items():
        for p in s.params:
            np.testing.assert_allclose(s.param(p), truth[name][p]["value"], rtol=1e-9)


def test_truth_yaml_is_the_calibration_schema(tmp_path: Path) -> None:
    sim.simulate_to_dir(tmp_path, sim.SimOptions(duration_s=10.0, seed=1), formats=("mcap",))
    doc = yaml.safe_load((tmp_path / "truth.yaml").read_text())
    assert doc["datum"] == {"lat": 45.47, "lon": 9.23, "alt": 120.0}
    s = doc["sensors"]
    assert s["wheels"]["k_speed"] == {"value": 0.0584, "sigma": 0.0, "unit": "m/s per raw unit"}
    assert s["gnss"]["lever_arm"]["value"] == [0.7, -0.46, 0.88]
    assert s["gnss"]["time_offset"]["value"] == 0.1 and s["imu"]["rotation_rpy"]["value"][0] > 3
    assert np.asarray(s["mag"]["soft_iron"]["value"]).shape == (3, 3)
    truth = pd.read_csv(tmp_path / "truth.csv")
    assert list(truth.columns[:8]) == ["t_ns", "x", "y", "z", "qw", "qx", "qy", "qz"]
    assert truth["t_ns"].dtype == np.int64
    np.testing.assert_allclose(truth[["bg_x", "bg_y", "bg_z"]].mean(),
                               s["imu"]["gyro_bias"]["value"], atol=1e-9)
    cfg = yaml.safe_load((tmp_path / "config.yaml").read_text())
    parse_config(cfg, "config.yaml")


def test_gnss_outliers_jump_far_and_leave_the_rest_alone() -> None:
    base = sim.simulate(sim.SimOptions(duration_s=30.0, seed=9))
    jumpy = sim.simulate(sim.SimOptions(duration_s=30.0, seed=9, gnss_outliers=4,
                                        gnss_outlier_m=2000.0))
    datum = base.options.datum
    a = np.stack(pymap3d.geodetic2enu(*base.stream["gnss"].values("lat", "lon", "alt").T,
                                      *datum), axis=1)
    b = np.stack(pymap3d.geodetic2enu(*jumpy.stream["gnss"].values("lat", "lon", "alt").T,
                                      *datum), axis=1)
    jump = np.linalg.norm(b - a, axis=1)
    assert np.sum(jump > 1900.0) == 4 and np.sum(jump > 1e-6) == 4
    tau = (jumpy.stream["gnss"].t_ns - jumpy.stream.t0_ns) * 1e-9
    assert tau[jump > 1.0].min() > jumpy.options.still_s
    pd.testing.assert_frame_equal(base.stream["imu"].table, jumpy.stream["imu"].table)


SAMPLES = Path(__file__).resolve().parents[1] / "sample_logs"


def test_sample_logs_are_what_their_readme_commands_make() -> None:
    """sample_logs/drive_60s is `roamcal simulate --duration 60 --seed 0`, and small."""
    from roamcal.config import load_config
    from roamcal.io import load_stream

    folder = SAMPLES / "drive_60s"
    if not folder.exists():
        pytest.skip("sample_logs/drive_60s not present")
    assert "--out sample_logs/drive_60s --duration 60 --seed 0`" in \
        (SAMPLES / "README.md").read_text()
    res = sim.simulate(sim.SimOptions(duration_s=60.0, seed=0))
    cfg = load_config(folder / "config.yaml")
    got = load_stream([folder / "drive.mcap"], cfg)
    for name, data in res.stream.items():
        # stamps exactly; values to the last bits (numpy releases differ there in sin/cos)
        np.testing.assert_array_equal(got[name].table["t_ns"], data.table["t_ns"])
        pd.testing.assert_frame_equal(got[name].table.loc[:, list(data.table.columns)],
                                      data.table, check_exact=False, rtol=1e-12, atol=1e-12,
                                      obj=name)
    truth = pd.read_csv(folder / "truth.csv")
    np.testing.assert_array_equal(truth["t_ns"], res.truth["t_ns"])
    np.testing.assert_allclose(truth.drop(columns="t_ns"), res.truth.drop(columns="t_ns"),
                               rtol=1e-9, atol=1e-12)
    assert yaml.safe_load((folder / "config.yaml").read_text()) == res.config
    big = [p for p in SAMPLES.rglob("*") if p.is_file() and p.stat().st_size >= 2_000_000]
    assert not big, f"sample files of 2 MB or more: {big}"
