"""Pose sources: message covariance, the estimated frame offset, the planar switch, inspect."""

from __future__ import annotations

import numpy as np

from roamcal.config import parse_config
from roamcal.inspect import motion_lines, readiness_warnings
from roamcal.kinds import SensorKind
from roamcal.models.pose import prepare_input
from roamcal.sim import SimOptions, simulate
from roamcal.vehicle.calibrate import calibrate

NO_IMU = ("imu", "gnss", "mag", "wheels")


def robot(**kw: object) -> SimOptions:
    """A differential-drive robot with odometry and 5 Hz poses, no IMU (60 s)."""
    base: dict[str, object] = {"duration_s": 60.0, "seed": 4, "diff_drive": True,
                               "pose_rate_hz": 5.0, "leave_out": NO_IMU, "terrain_scale": 0.0,
                               "bump_scale": 0.0}
    return SimOptions(**{**base, **kw})  # type: ignore[arg-type]


def test_message_covariance_is_used_over_the_config_noise() -> None:
    sim = simulate(robot(pose_sigma_m=0.03, pose_sigma_rad=0.01))
    cfg = parse_config({**sim.config, "sensors": {**sim.config["sensors"], "pose": {
        **sim.config["sensors"]["pose"], "noise": {"position": 0.5, "rotation": 0.3}}}}, "<x>")
    d = sim.stream["pose"]
    inp = prepare_input(d, cfg.sensors["pose"], int(d.t_ns[0]), np.array([0.0, 1e9]))
    assert np.allclose(inp.sigma[:, :3], 0.01) and np.allclose(inp.sigma[:, 3:], 0.03)


def test_frame_offset_is_estimated() -> None:
    sim = simulate(robot(pose_position=(0.30, -0.10, 0.0), pose_yaw_rad=0.05))
    doc = sim.config
    doc["sensors"]["pose"]["estimate"] = ["lever_arm", "yaw_offset"]
    doc["sensors"]["pose"]["position"] = [0.0, 0.0, 0.0]
    doc["sensors"]["pose"]["params"] = {"lever_arm": [0.0, 0.0, 0.0], "yaw_offset": 0.0}
    doc["sensors"]["pose"]["planar"] = True
    sol = calibrate(sim.stream, parse_config(doc, "<sim>"))
    assert sol.solver.converged
    lev, yaw = sol.param("pose", "lever_arm"), sol.param("pose", "yaw_offset")
    err = np.asarray(lev.value)[:2] - np.array([0.30, -0.10])
    assert np.all(np.abs(err) < 3 * np.asarray(lev.sigma)[:2] + 1e-3), (lev.value, lev.sigma)
    assert np.all(np.abs(err) < 0.02)
    assert abs(float(yaw.value) - 0.05) < max(3 * float(yaw.sigma), 2e-3)


def test_planar_switch_ignores_z_roll_and_pitch() -> None:
    sim = simulate(robot())
    pose = sim.stream["pose"].table
    pose["z"] = pose["z"] + 5.0  # a 2-D SLAM map's height says nothing: planar ignores it
    doc = sim.config
    doc["sensors"]["pose"]["planar"] = True
    sol = calibrate(sim.stream, parse_config(doc, "<sim>"))
    assert sol.solver.converged
    z = sol.trajectory["z"].to_numpy()
    assert np.all(np.isfinite(z)) and np.max(np.abs(z)) < 0.5, np.max(np.abs(z))  # not the 5 m
    w = sol.residuals["pose"].table
    assert w["w_z"].isna().all() and w["w_x"].notna().all()


def test_planar_source_calibrates_the_track_width() -> None:
    """It crept to 100 iterations and 1.2 % off while the c0 stage ran from configured gains."""
    sim = simulate(robot())
    doc = sim.config
    doc["sensors"]["pose"]["planar"] = True
    sol = calibrate(sim.stream, parse_config(doc, "<sim>"))
    assert sol.solver.converged
    assert abs(float(sol.param("diff", "track_width").value) / 0.55 - 1) < 3e-3


def test_inspect_picks_the_motion_model() -> None:
    odo_pose = {SensorKind.ODOMETRY, SensorKind.POSE}
    assert any("wheel odometry (no IMU)" in m for m in motion_lines(odo_pose))
    assert not readiness_warnings(odo_pose, [])
    assert any("the IMU" in m for m in motion_lines({SensorKind.IMU, SensorKind.GNSS}))
    assert any("no IMU" in w for w in readiness_warnings({SensorKind.POSE}, []))
