"""Calibration accuracy on a simulated 150 s drive (10 % off start) and on the real Husky log."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
from husky_log import HUSKY_CONFIG

from roamcal.config import parse_config
from roamcal.sim import SimOptions, simulate
from roamcal.vehicle.calibrate import calibrate

REAL = Path(__file__).resolve().parents[2] / "shared/data/real"


@pytest.fixture(scope="module")
def drive():
    sim = simulate(SimOptions(duration_s=150.0, seed=7))
    sol = calibrate(sim.stream, parse_config(sim.config))
    return sim, sol


def _truth(sim, sensor: str, name: str) -> np.ndarray:
    return np.asarray(sim.calibration["sensors"][sensor][name]["value"], float)


@pytest.mark.slow
@pytest.mark.parametrize("sensor,name,tol", [
    ("imu", "gyro_bias", 1e-4),
    ("imu", "accel_bias", 0.03),
    ("gnss", "lever_arm", np.array([0.05, 0.05, 0.4])),
    ("wheels", "k_speed", 0.002 * 0.0584),
    ("wheels", "k_steer", 0.005 * 0.5622),
    ("wheels", "steer_offset", np.radians(0.1)),
    ("mag", "hard_iron", 0.01 * 4.6e-5),
    ("mag", "soft_iron", 0.01),
])
def test_parameter_error_within_tolerance(drive, sensor, name, tol) -> None:
    sim, sol = drive
    p = sol.param(sensor, name)
    err = np.abs(p.value - _truth(sim, sensor, name))
    assert np.all(err < tol), f"{p.key}: error {err} >= {tol}"


@pytest.mark.slow
@pytest.mark.parametrize("sensor,name", [
    ("imu", "gyro_bias"), ("gnss", "lever_arm"), ("wheels", "k_speed"), ("wheels", "k_steer"),
    ("wheels", "steer_offset"), ("mag", "hard_iron"),
])
def test_error_within_three_reported_sigmas(drive, sensor, name) -> None:
    sim, sol = drive
    p = sol.param(sensor, name)
    err = np.abs(p.value - _truth(sim, sensor, name))
    assert np.all(err <= 3 * p.sigma + 1e-12), f"{p.key}: error {err} vs sigma {p.sigma}"


@pytest.mark.slow
def test_trajectory_ate_and_solver_summary(drive) -> None:
    sim, sol = drive
    t = sol.trajectory
    tr = sim.truth
    tt = tr.t_ns.to_numpy() * 1e-9
    err = np.column_stack([t[a] - np.interp(t.t, tt, tr[a]) for a in "xyz"])
    assert float(np.sqrt(np.mean(np.sum(err ** 2, axis=1)))) < 0.15
    sig = t[["sigma_x", "sigma_y", "sigma_z"]].to_numpy()
    assert np.all(sig > 0)
    assert float(np.mean(np.abs(err[:, :2]) < 3 * sig[:, :2])) > 0.95  # horizontal, 3 sigma
    assert sol.solver.converged
    assert sol.solver.final_error < sol.solver.initial_error
    assert sol.bias_series is not None and len(sol.bias_series) == len(t)
    w = sol.residuals["gnss"].table[["w_e", "w_n"]].to_numpy()
    assert 0.7 < float(np.sqrt(np.mean(w ** 2))) < 1.3  # whitened GNSS residuals look right


def test_steer_offset_without_turns_both_ways_is_flagged(sim_drive) -> None:
    """Holding wheelbase and k_steer both estimated makes them trade off: the note says so."""
    sim = sim_drive(duration_s=60.0, seed=3)
    cfg = dict(sim.config)
    cfg["sensors"] = {k: dict(v) for k, v in sim.config["sensors"].items() if k != "mag"}
    cfg["sensors"]["wheels"]["estimate"] = ["k_speed", "k_steer", "steer_offset", "wheelbase"]
    sol = calibrate(sim.stream, parse_config(cfg))
    assert any("wheels.wheelbase" in n or "wheels.k_steer" in n for n in sol.notes) or any(
        "wheelbase" in a + b for a, b, _ in sol.correlations)


@pytest.mark.slow
def test_diff_drive_and_gnss_outage() -> None:
    """Wheel radii and track calibrate; the trajectory bridges a 20 s GNSS outage."""
    sim = simulate(SimOptions(duration_s=120.0, seed=3, diff_drive=True,
                              gnss_outage_s=(60.0, 80.0)))
    sol = calibrate(sim.stream, parse_config(sim.config))
    for name, tol in (("wheel_radius_left", 5e-4), ("wheel_radius_right", 5e-4),
                      ("track_width", 3e-3)):
        p = sol.param("diff", name)
        err = abs(float(p.value) - float(_truth(sim, "diff", name)))
        assert err < tol and err <= 3 * float(p.sigma), f"{p.key}: {err} vs sigma {p.sigma}"
    t = sol.trajectory
    tr = sim.truth
    tt = tr.t_ns.to_numpy() * 1e-9
    rel = t.t - tt[0]
    out = (rel > 60.0) & (rel < 80.0)
    exy = np.hypot(t.x - np.interp(t.t, tt, tr.x), t.y - np.interp(t.t, tt, tr.y))
    assert float(np.sqrt(np.mean(exy[out] ** 2))) < 0.5


def test_pose_source_instead_of_gnss(sim_drive) -> None:
    """An absolute pose topic (e.g. a localiser) anchors the graph like GNSS does."""
    import pandas as pd

    from roamcal.stream import SensorData, SensorKind, Source

    sim = sim_drive(duration_s=60.0, seed=5)
    tr = sim.truth.iloc[::10].reset_index(drop=True)  # 10 Hz
    rng = np.random.default_rng(0)
    tab = pd.DataFrame({"t_ns": tr.t_ns + 3_000_000,
                        **{a: tr[a] + rng.normal(0, 0.05, len(tr)) for a in "xyz"},
                        **{a: tr[a] for a in ("qw", "qx", "qy", "qz")}})
    stream = type(sim.stream)()
    for name, d in sim.stream.items():
        if name != "gnss":
            stream.add(d)
    stream.add(SensorData("loc", SensorKind.POSE, tab, Source("test")))
    cfg = {k: v for k, v in sim.config.items() if k != "sensors"}
    cfg["datum"] = dict(zip(("lat", "lon", "alt"), sim.options.datum, strict=True))
    cfg["sensors"] = {k: v for k, v in sim.config["sensors"].items() if k in ("imu", "wheels")}
    cfg["sensors"]["loc"] = {"kind": "pose", "noise": {"position": 0.05, "rotation": 0.01}}
    sol = calibrate(stream, parse_config(cfg))
    t = sol.trajectory
    tt = sim.truth.t_ns.to_numpy() * 1e-9
    err = np.column_stack([t[a] - np.interp(t.t, tt, sim.truth[a]) for a in "xyz"])
    assert float(np.sqrt(np.mean(np.sum(err ** 2, axis=1)))) < 0.1
    k = sol.param("wheels", "k_speed")
    assert abs(float(k.value) - 0.0584) < 0.002 * 0.0584


def _husky_config(estimate_lever: bool = True):
    doc = copy.deepcopy(HUSKY_CONFIG)
    if not estimate_lever:
        doc["sensors"]["gps"]["estimate"] = []
    return parse_config(doc)


@pytest.fixture(scope="module")
def husky():
    """Solve the real Husky log once, with 60 s of fixes mid-run held out."""
    if not (REAL / "husky_gps_imu_odom.bag").exists():
        pytest.skip("real log absent")
    from roamcal.io import load_stream
    from roamcal.stream import SensorData

    cfg = _husky_config()
    stream = load_stream([REAL / "husky_gps_imu_odom.bag"], cfg)
    gps = stream["gps"]
    t = gps.t_s
    mid = t[0] + 0.5 * (t[-1] - t[0])
    hold = (t >= mid) & (t < mid + 60.0)
    stream.sensors["gps"] = SensorData("gps", gps.kind, gps.table[~hold].reset_index(drop=True),
                                       gps.source, units=gps.units)
    held = SensorData("gps", gps.kind, gps.table[hold].reset_index(drop=True), gps.source)
    return calibrate(stream, cfg), held


@pytest.mark.slow
def test_real_husky_log_calibrates_with_sane_values(husky) -> None:
    """The mounting contradiction is noticed and fixed; the odometry scales stay near 1."""
    sol, _ = husky
    assert any("gravity" in n for n in sol.notes)  # the configured mounting contradicts gravity
    assert 0.8 < float(sol.param("odom", "speed_scale").value) < 1.2
    assert 0.7 < float(sol.param("odom", "yaw_rate_scale").value) < 1.3
    assert np.all(np.abs(sol.param("imu", "gyro_bias").value) < 0.05)
    up = sol.param("imu", "rotation_rpy").value
    from roamcal.geometry import rpy_to_matrix

    # at rest the accelerometer reads +g on its own y axis: sensor y must map to base up
    assert (rpy_to_matrix(np.asarray(up)) @ np.array([0.0, 1.0, 0.0]))[2] > 0.99


@pytest.mark.slow
def test_real_husky_holdout_gnss_error_is_bounded(husky) -> None:
    """Hold out 60 s of fixes mid-run: the solved track stays within a few metres of them."""
    import gtsam

    from roamcal.models.gnss import gnss_enu

    sol, held = husky
    enu = gnss_enu(held, sol.datum)
    traj = sol.trajectory
    lever = sol.param("gps", "lever_arm").value
    pos = np.column_stack([np.interp(held.t_s, traj.t, traj[a]) for a in "xyz"])
    quat = np.column_stack([np.interp(held.t_s, traj.t, traj[a]) for a in ("qw", "qx", "qy", "qz")])
    ant = np.array([p + gtsam.Rot3.Quaternion(*(q / np.linalg.norm(q))).matrix() @ lever
                    for p, q in zip(pos, quat, strict=True)])
    horiz = np.hypot(*(ant[:, :2] - enu[:, :2]).T)
    assert float(np.sqrt(np.mean(horiz ** 2))) < 3.0  # fixes are ~1 m (1 sigma) SBAS


@pytest.mark.slow
def test_imu_mounting_contradicting_gravity_is_noticed_and_estimated() -> None:
    """An upside-down configured IMU rotation is replaced and then estimated from the drive."""
    import copy

    rpy = np.array([0.05, -0.03, 0.1])
    sim = simulate(SimOptions(duration_s=120.0, seed=2, imu_rotation_rpy=tuple(rpy)))
    cfg = copy.deepcopy(sim.config)
    cfg["sensors"].pop("mag")
    cfg["sensors"]["imu"]["rotation_rpy"] = [np.pi, 0.0, 0.0]
    cfg["sensors"]["imu"]["estimate"] = [*cfg["sensors"]["imu"]["estimate"], "rotation_rpy"]
    sol = calibrate(sim.stream, parse_config(cfg))
    assert any("gravity" in n and "rotation_rpy" in n for n in sol.notes)
    est = sol.param("imu", "rotation_rpy")
    from roamcal.geometry import rpy_to_matrix, so3_log

    err = np.degrees(so3_log(rpy_to_matrix(est.value) @ rpy_to_matrix(rpy).T))
    assert np.all(np.abs(err[1:]) < 0.2), err  # pitch and yaw: seen by the drive
    assert abs(err[0]) < 2.0, err  # roll: only as well as the vehicle stays level on average
    gyro = sol.param("imu", "gyro_bias").value - _truth(sim, "imu", "gyro_bias")
    assert np.all(np.abs(gyro) < 5e-5), gyro


def test_configured_gyro_scale_is_applied_by_the_vehicle_graph(sim_drive) -> None:
    """A gyro reading 2 % low is corrected by gyro_scale; the bias comes out in reading units."""
    scale = np.array([1.02, 0.98, 1.02])
    sim = sim_drive(duration_s=60.0, seed=5)
    imu = sim.stream["imu"]
    cols = ["gyro_x", "gyro_y", "gyro_z"]
    imu.table[cols] = imu.table[cols].to_numpy() / scale  # true rate = scale ∘ (z − b/scale)
    doc = sim.config
    doc["sensors"]["imu"].setdefault("params", {})["gyro_scale"] = scale.tolist()
    sol = calibrate(sim.stream, parse_config(doc))
    p = sol.param("imu", "gyro_bias")
    want = _truth(sim, "imu", "gyro_bias") / scale
    assert np.all(np.abs(p.value - want) < 1e-4), (p.value, want)
    assert np.allclose(sol.param("imu", "gyro_scale").value, scale)
    assert sol.param("imu", "gyro_scale").estimated is False
