"""The vehicle graph without IMU: wheel odometry links the keyframes, poses anchor them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from roamcal.config import parse_config
from roamcal.pipeline import choose_pipeline, motion_model
from roamcal.sim import SimOptions, simulate
from roamcal.vehicle.calibrate import calibrate

NO_IMU = ("imu", "gnss", "mag", "wheels")
TURTLEBOT = Path("/work/shared/data/real/turtlebot_odom_ros2.mcap")


def robot(duration: float = 60.0, seed: int = 1, **kw: object) -> SimOptions:
    """A differential-drive robot on flat ground with odometry and 5 Hz poses, no IMU."""
    return SimOptions(duration_s=duration, seed=seed, diff_drive=True, pose_rate_hz=5.0,
                      leave_out=NO_IMU, terrain_scale=0.0, bump_scale=0.0, **kw)  # type: ignore[arg-type]


def test_diff_drive_without_imu_matches_the_truth_within_sigmas() -> None:
    sim = simulate(robot())
    assert motion_model(sim.stream) == "odometry"
    assert choose_pipeline(sim.stream) == "vehicle"
    sol = calibrate(sim.stream, parse_config(sim.config, "<sim>"))
    assert sol.solver.converged
    truth = sim.calibration["sensors"]["diff"]
    for name in ("wheel_radius_left", "wheel_radius_right", "track_width", "time_offset"):
        p = sol.param("diff", name)
        err = float(p.value) - truth[name]["value"]
        assert abs(err) < 3.0 * float(p.sigma), (name, err, p.sigma)
    for name in ("wheel_radius_left", "wheel_radius_right"):
        assert abs(float(sol.param("diff", name).value) / truth[name]["value"] - 1) < 1e-3
    assert abs(float(sol.param("diff", "track_width").value) / 0.55 - 1) < 3e-3
    assert any("no IMU" in n for n in sol.notes)
    traj = sol.trajectory
    t_ns = sim.truth["t_ns"].to_numpy()
    for ax in "xy":
        ref = np.interp(traj["t_ns"].to_numpy(), t_ns, sim.truth[ax].to_numpy())
        assert np.sqrt(np.mean((traj[ax].to_numpy() - ref) ** 2)) < 0.03
    z_true = np.interp(traj["t_ns"].to_numpy(), t_ns, sim.truth["z"].to_numpy())
    assert np.all(np.abs(traj["z"].to_numpy() - z_true) < 0.05)
    assert "pose" in sol.residuals


def test_ackermann_without_imu_calibrates_k_speed() -> None:
    opts = SimOptions(duration_s=60.0, seed=2, pose_rate_hz=5.0,
                      leave_out=("imu", "gnss", "mag"), terrain_scale=0.0, bump_scale=0.0)
    sim = simulate(opts)
    sol = calibrate(sim.stream, parse_config(sim.config, "<sim>"))
    assert sol.solver.converged
    p = sol.param("wheels", "k_speed")
    assert abs(float(p.value) - 0.0584) < max(3 * float(p.sigma), 1e-4)
    s = sol.param("wheels", "k_steer")
    assert abs(float(s.value) + 0.5622) < max(3 * float(s.sigma), 5e-3)


@pytest.mark.skipif(not TURTLEBOT.exists(), reason="turtlebot MCAP not present")
def test_turtlebot_odometry_and_amcl_calibrate(tmp_path: Path) -> None:
    from roamcal.pipeline import calibrate as run
    from roamcal.pipeline import summary_doc

    res = run([TURTLEBOT], None, tmp_path / "out")
    sol = res.solution
    assert res.pipeline == "vehicle" and sol.solver.converged
    assert not res.checks.blocking
    for name in ("speed_scale", "yaw_rate_scale"):
        p = sol.param("odom", name)
        assert p.sigma is not None and 0 < float(p.sigma) < 0.05
        assert abs(float(p.value) - 1.0) < 0.05
    tab = sol.residuals["amcl_pose"].table
    assert np.sqrt(np.mean(tab["x"] ** 2)) < 0.15 and np.sqrt(np.mean(tab["y"] ** 2)) < 0.15
    assert (tmp_path / "out" / "calibration.yaml").exists()
    assert res.config.sensors["amcl_pose"].planar  # the auto config, like inspect's, sees 2-D
    hints = {(h["sensor"], h["component"]) for h in summary_doc(res)["checks"]["noise_hints"]}
    assert ("odom", "vertical") not in hints  # held by construction: no "lower it"


def test_slip_noise_grows_with_the_distance_driven_and_not_at_standstill() -> None:
    from roamcal.models import factors as fx
    from roamcal.models.twist import slip_variance

    t = np.arange(0.0, 4.0, 0.02)  # 50 Hz readings, 1 s keyframes
    speed = np.where(t < 2.0, 0.0, 1.5)  # standing, then 1.5 m/s
    pieces = fx.twist_pieces(t, np.arange(0.0, 4.01, 1.0))
    var = slip_variance(pieces, speed, slip=0.1, slip_yaw=0.01)
    assert np.allclose(var[0], 0.0)  # standstill: no slip
    assert var[1, 0] < 0.02 * var[3, 0]  # only the first moving reading's half-period
    assert np.allclose(var[2:, 0], 0.1 ** 2 * 1.5, rtol=0.03)  # slip²·d, d = 1.5 m
    assert np.allclose(var[2:, 3], 0.01 ** 2 * 1.5, rtol=0.03)
    assert np.allclose(var[:, 2], 0.0)


@pytest.mark.parametrize("vehicle", ["diff", "wheels"])
def test_slip_distance_is_the_distance_driven(vehicle: str) -> None:
    """Each interval's slip variance is slip²·d, d from the readings at the configured
    parameters: summed, the simulated robot's (car's) path length from the truth (a diff
    drive's reversing-test speed is twice the speed: it must not stand in for it)."""
    from roamcal.models import SENSORS
    from roamcal.models.sensor import Frame

    sim = simulate(robot(duration=30.0, seed=4) if vehicle == "diff" else SimOptions(
        duration_s=30.0, seed=4, leave_out=("imu", "gnss", "mag"), pose_rate_hz=5.0))
    cfg = parse_config(sim.config, "<sim>")
    sc = cfg.sensors[vehicle]
    slipped = type(sc)(**{**sc.__dict__, "noise": {**sc.noise, "slip": 0.1}})
    data = sim.stream[vehicle]
    t0 = int(data.t_ns[0])
    frame = Frame(t0, np.arange(0.0, (data.t_ns[-1] - t0) * 1e-9, 0.1), np.empty((0, 3, 3)))
    sensor = SENSORS[sc.kind].create(data, slipped, frame)
    driven = float(sensor.slip_var[:, 0].sum()) / 0.1 ** 2
    tr = sim.truth
    m = (tr["t_ns"] >= data.t_ns[0]) & (tr["t_ns"] <= data.t_ns[-1])
    path = float(np.hypot(np.diff(tr["x"][m]), np.diff(tr["y"][m])).sum())
    if vehicle == "wheels":  # the config's k_speed starts 10 % off: so does its distance
        truth = sim.calibration["sensors"]["wheels"]["k_speed"]["value"]
        path *= float(sc.param("k_speed")) / truth
    assert abs(driven / path - 1.0) < 0.02, (driven, path)


def test_configured_slip_noise_widens_the_odometry_sigmas() -> None:
    sim = simulate(robot(duration=40.0, seed=3))
    base = calibrate(sim.stream, parse_config(sim.config, "<sim>"))
    cfg = {**sim.config, "sensors": {k: dict(v) for k, v in sim.config["sensors"].items()}}
    cfg["sensors"]["diff"]["noise"] = {**cfg["sensors"]["diff"].get("noise", {}),
                                       "slip": 0.02, "slip_yaw": 0.005}
    slipped = calibrate(sim.stream, parse_config(cfg, "<sim>"))
    assert slipped.solver.converged
    truth = sim.calibration["sensors"]["diff"]
    for name in ("wheel_radius_left", "track_width"):
        a, b = base.param("diff", name), slipped.param("diff", name)
        assert float(b.sigma) > 1.2 * float(a.sigma), name
        assert abs(float(b.value) - truth[name]["value"]) < 3 * float(b.sigma), name
