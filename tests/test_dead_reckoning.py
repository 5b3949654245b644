"""IMU + wheel odometry without a position source (issue 14 item 2), and standstill (ZUPT/ZARU)."""

from __future__ import annotations

import copy
import itertools
from pathlib import Path

import numpy as np
import pytest

from roamcal import pipeline
from roamcal.attitude import calibrate_attitude
from roamcal.config import parse_config
from roamcal.sim import SimOptions, simulate
from roamcal.stream import MeasurementStream
from roamcal.vehicle import dead_reckoning
from roamcal.vehicle.calibrate import calibrate

JACKAL = Path("/work/shared/data/real/jackal_imu_odom.bag")


def imu_and_wheels(seed: int, duration_s: float, keep: tuple[str, ...] = ("imu", "diff"),
                   **kw: object):
    """Return a simulated diff-drive (truth, stream, config) with only the ``keep`` sensors."""
    sim = simulate(SimOptions(duration_s=duration_s, seed=seed, diff_drive=True, **kw))
    stream = MeasurementStream()
    for name, data in sim.stream.items():
        if name in keep:
            stream.add(data)
    doc = copy.deepcopy(sim.config)
    doc["sensors"] = {k: v for k, v in doc["sensors"].items() if k in keep}
    return sim, stream, parse_config(doc, "<sim without GNSS>")


def truth(sim, sensor: str, name: str) -> np.ndarray:
    """Return a true parameter of the simulation."""
    return np.asarray(sim.calibration["sensors"][sensor][name]["value"], float)


def test_imu_and_wheels_go_to_the_vehicle_graph() -> None:
    """IMU + wheels without GNSS: the vehicle graph; the IMU alone: attitude-only."""
    _, stream, _ = imu_and_wheels(0, 20.0)
    assert pipeline.choose_pipeline(stream) == "vehicle"
    imu_only = MeasurementStream()
    imu_only.add(stream["imu"])
    assert pipeline.choose_pipeline(imu_only) == "attitude-only"


@pytest.fixture(scope="module")
def drive():
    """A 60 s diff-drive with IMU and wheels only, calibrated."""
    sim, stream, config = imu_and_wheels(1, 60.0)
    return sim, stream, config, calibrate(stream, config)


def test_track_width_within_its_sigma(drive) -> None:
    """The gyro shows the track width: within 0.5 % and 3 sigma of the truth."""
    sim, _, _, sol = drive
    p = sol.param("diff", "track_width")
    err = abs(float(p.value) - float(truth(sim, "diff", "track_width")))
    assert err < 0.005 * 0.55 and err < 3 * float(p.sigma), (p.value, p.sigma)
    assert any("no position source" in n and "heading" in n for n in sol.notes)


def test_dead_reckoned_trajectory_with_growing_sigmas(drive) -> None:
    """x/y are filled and their sigmas grow from the gauge (mm) as the drive goes on."""
    sim, _, _, sol = drive
    t = sol.trajectory
    assert t.x.notna().all() and t.y.notna().all()
    sig = np.hypot(t.sigma_x.to_numpy(), t.sigma_y.to_numpy())
    assert sig[0] < 0.01
    quarters = [float(np.median(q)) for q in np.array_split(sig, 4)]
    assert all(b > a for a, b in itertools.pairwise(quarters)), quarters
    # the dead-reckoned path is the true one, up to the gauge (start and heading)
    tr = sim.truth
    tt = tr.t_ns.to_numpy() * 1e-9
    dist_true = np.hypot(np.interp(t.t.iloc[-1], tt, tr.x) - np.interp(t.t.iloc[0], tt, tr.x),
                         np.interp(t.t.iloc[-1], tt, tr.y) - np.interp(t.t.iloc[0], tt, tr.y))
    dist = float(np.hypot(t.x.iloc[-1] - t.x.iloc[0], t.y.iloc[-1] - t.y.iloc[0]))
    assert abs(dist - dist_true) < max(1.0, 3 * sig[-1])


@pytest.mark.slow
def test_unobservable_speed_scale_is_held_with_the_reason(drive) -> None:
    """A speed scale the solve leaves unobservable is held at its config value, saying why."""
    _, stream, config, sol = drive
    sol.param("diff", "wheel_radius_left").observable = False  # as a log without speed changes
    out = dead_reckoning.review(sol, config, lambda c: calibrate(stream, c))
    p = out.param("diff", "wheel_radius_left")
    assert not p.estimated and p.sigma is None
    assert float(p.value) == float(config.sensors["diff"].param("wheel_radius_left"))
    msg = "diff.wheel_radius_left is not observable without a position source"
    assert msg in p.note and any(msg in n and "held at" in n for n in out.notes)


def test_zaru_recovers_gyro_bias_z_on_a_standstill() -> None:
    """55 s standing still, IMU only: ZARU gives the true gyro bias z (heading is free)."""
    sim = simulate(SimOptions(duration_s=60.0, seed=2, still_s=55.0))
    stream = MeasurementStream()
    stream.add(sim.stream["imu"])
    doc = copy.deepcopy(sim.config)
    doc["sensors"] = {"imu": doc["sensors"]["imu"]}
    doc["sensors"]["imu"]["estimate"] = ["gyro_bias"]
    sol = calibrate_attitude(stream, parse_config(doc, "<still sim>"))
    p = sol.param("imu", "gyro_bias")
    err = np.abs(np.asarray(p.value) - truth(sim, "imu", "gyro_bias"))
    assert err[2] < 2e-4 and err[2] < 3 * float(np.asarray(p.sigma)[2]) + 1e-5, (p.value, p.sigma)
    assert float(np.asarray(p.sigma)[2]) < 1e-4  # 6e-4 without ZARU


def test_standstill_adds_zupt_in_the_vehicle_graph(drive) -> None:
    """The standing start is found from the wheels and the IMU and noted."""
    *_, sol = drive
    assert any(n.startswith("standstill (wheels and IMU)") for n in sol.notes)


@pytest.mark.slow
@pytest.mark.skipif(not JACKAL.exists(), reason="the Jackal bag is not in ../shared/data/real")
def test_jackal_without_config(tmp_path: Path) -> None:
    """The Jackal's IMU + odometry: vehicle graph, dead-reckoned track, no position_source check."""
    res = pipeline.calibrate([JACKAL], None, tmp_path / "out", accept_checks=True)
    assert res.pipeline == "vehicle"
    t = res.solution.trajectory
    assert t.x.notna().all() and float(np.hypot(t.x, t.y).max()) > 2.0  # it moves (see the report)
    assert float(t.sigma_x.iloc[-1]) > float(t.sigma_x.iloc[0])
    assert not any(f.check.value == "position_source" for f in res.checks.failed)
    assert "position_source" not in res.checks.checked
    assert any("speed_scale" in n for n in res.solution.notes)
    # Its skid steer turns far less than its wheels say: the IMU's own orientation (a second
    # way, not in the graph) travels 10.2 rad of yaw where the odometry's pose claims 47.9.
    from roamcal import geometry as geo

    imu, odo = res.stream["imu_data"].table, res.stream["jackal_velocity_controller_odom"].table

    def yaw_travelled(table) -> float:
        q = table[["qw", "qx", "qy", "qz"]].to_numpy(float)
        yaw = np.unwrap(geo.matrix_to_rpy(geo.quat_to_matrix(q))[:, 2])
        return float(np.abs(np.diff(yaw)).sum())

    ratio = yaw_travelled(imu) / yaw_travelled(odo)
    p = res.solution.param("jackal_velocity_controller_odom", "yaw_rate_scale")
    assert abs(float(p.value) - ratio) < 0.03, (float(p.value), ratio)
    failed = [f for f in res.checks.failed if f.parameter == "yaw_rate_scale"]
    assert failed and "slip" in failed[0].message  # outside [0.5, 2], and says why it may be
    # the odometry's yaw-rate residuals are ~10x its sigma and correlated: the scale's sigma
    # takes that effective noise (its halves give 0.244 and 0.146; at the configured noise the
    # sigma was 0.0005)
    assert float(p.sigma) > 0.01
    assert any(n.startswith("jackal_velocity_controller_odom: calibration sigmas take")
               for n in res.solution.notes)
