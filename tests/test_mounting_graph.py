"""The IMU mounting as a graph node: the mounted factor's Jacobians, its exactness, the solve.

The mounting M enters the IMU factor through the poses X(k)·(M·R0ᵀ, 0) (roamcal.models.imu):
checked against numerical differences, against GTSAM's own factor preintegrated at M, and on
simulated drives whose IMU is turned a few degrees from its configured rotation.
"""

from __future__ import annotations

import copy
import math

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, V, X

from roamcal import geometry as geo
from roamcal.config import parse_config
from roamcal.models import imu as imu_model
from roamcal.sim import SimOptions, simulate
from roamcal.solution import Solution
from roamcal.vehicle.calibrate import calibrate

R0_RPY = (0.3, -0.2, 1.0)
LEVER = (1.0, -0.03, 0.9)  # the seed's ATV: about a metre ahead of the rear axle, 0.9 m up
TRUE_RPY = np.array([0.02, -0.03, 0.05])  # the IMU turned 1–3° from its configured (0, 0, 0)
KEYS = [X(0), V(0), X(1), V(1), B(0), B(1), imu_model.MOUNT_KEY]


def _pim(r_bs: np.ndarray) -> gtsam.PreintegratedCombinedMeasurements:
    """Return 0.1 s of rotating, accelerating samples preintegrated at that mounting."""
    noise = dict(imu_model.SPEC.noise_defaults)
    params = imu_model.preintegration_params(noise, r_bs)
    bias = gtsam.imuBias.ConstantBias(np.array([0.02, -0.01, 0.03]),
                                      np.array([1e-3, -2e-3, 5e-4]))
    t = np.arange(0.0, 0.11, 0.01)
    gyro = np.column_stack([0.3 * np.sin(3 * t), 0.2 + 0 * t, 0.5 * np.cos(2 * t)])
    accel = np.column_stack([1.0 + t, -0.5 + 0 * t, 9.6 + 0.2 * t])
    return imu_model.preintegrate(t, gyro, accel, np.array([0.0, 0.1]), params, bias)[0]


def _values(m: np.ndarray) -> gtsam.Values:
    """Return values near a consistent motion, every key off by something."""
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose3(gtsam.Rot3.RzRyRx(0.1, -0.05, 0.7), np.array([1.0, 2.0, 0.3])))
    v.insert(X(1), gtsam.Pose3(gtsam.Rot3.RzRyRx(0.12, -0.04, 0.75), np.array([1.3, 2.1, 0.31])))
    v.insert(V(0), np.array([2.9, 1.1, 0.05]))
    v.insert(V(1), np.array([3.0, 1.2, 0.02]))
    v.insert(B(0), gtsam.imuBias.ConstantBias(np.array([0.03, -0.02, 0.02]),
                                              np.array([2e-3, -1e-3, 1e-3])))
    v.insert(B(1), gtsam.imuBias.ConstantBias(np.array([0.031, -0.021, 0.02]),
                                              np.array([2e-3, -1e-3, 1.1e-3])))
    v.insert(imu_model.MOUNT_KEY, gtsam.Rot3(m))
    return v


def _error(factor: gtsam.CustomFactor, values: gtsam.Values) -> np.ndarray:
    """Return a factor's unwhitened error."""
    return factor.unwhitenedError(values)


def test_mounted_factor_jacobians_match_numerical_differences() -> None:
    r0 = geo.rpy_to_matrix(R0_RPY)
    m = geo.so3_exp(np.array([0.02, -0.03, 0.04])) @ r0  # M ≠ R0: the Ad(R_δ⁻¹) terms count
    pim = _pim(r0)
    inner = gtsam.CombinedImuFactor(*KEYS[:6], pim)
    values = _values(m)
    jac: list = [None] * 7
    imu_model.mounted_imu_error(inner, gtsam.Rot3(r0), KEYS, None, values, jac)
    factor = imu_model.mounted_imu_factor(pim, 0, r0)
    h = 1e-6
    for key, analytic in zip(KEYS, jac, strict=True):
        dim = analytic.shape[1]
        numeric = np.empty_like(analytic)
        for i in range(dim):
            cols = []
            for sgn in (1.0, -1.0):
                d = gtsam.VectorValues()
                d.insert(key, sgn * h * np.eye(dim)[i])
                cols.append(_error(factor, values.retract(d)))
            numeric[:, i] = (cols[0] - cols[1]) / (2 * h)
        scale = max(1.0, float(np.abs(numeric).max()))
        assert np.allclose(analytic, numeric, atol=1e-6 * scale), gtsam.DefaultKeyFormatter(key)


def test_mounted_factor_is_gtsams_factor_preintegrated_at_the_mounting() -> None:
    """At M = R0 it is GTSAM's factor; at M ≠ R0 it is GTSAM's factor preintegrated at M."""
    r0 = geo.rpy_to_matrix(R0_RPY)
    m = geo.so3_exp(np.array([0.03, 0.02, -0.05])) @ r0
    mounted = imu_model.mounted_imu_factor(_pim(r0), 0, r0)
    at_r0 = gtsam.CombinedImuFactor(*KEYS[:6], _pim(r0))
    at_m = gtsam.CombinedImuFactor(*KEYS[:6], _pim(m))
    assert mounted.error(_values(r0)) == pytest.approx(at_r0.error(_values(r0)), rel=1e-12)
    # the same residual, written in the frame turned by R_δ (rotation, position, velocity)
    turn = np.kron(np.eye(5), np.eye(3))
    turn[:9, :9] = np.kron(np.eye(3), m @ r0.T)
    assert np.allclose(turn @ _error(mounted, _values(m)), at_m.unwhitenedError(_values(m)),
                       atol=1e-9)
    assert mounted.error(_values(m)) == pytest.approx(at_m.error(_values(m)), rel=1e-6)


def _drive(duration_s: float, *, seed: int = 4, estimate: bool = True,
           lever: tuple[float, float, float] = LEVER) -> tuple[Solution, dict]:
    """Calibrate a drive whose IMU is turned TRUE_RPY; the config says (0, 0, 0) if estimated."""
    sim = simulate(SimOptions(duration_s=duration_s, seed=seed, imu_position=lever,
                              imu_rotation_rpy=tuple(TRUE_RPY),
                              mag_rotation_rpy=tuple(TRUE_RPY)))
    cfg = copy.deepcopy(sim.config)
    imu = cfg["sensors"]["imu"]
    if estimate:
        imu["rotation_rpy"] = [0.0, 0.0, 0.0]
        imu["estimate"] = [*imu["estimate"], "rotation_rpy"]
    return calibrate(sim.stream, parse_config(cfg)), sim.calibration["sensors"]


@pytest.fixture(scope="module")
def two_minutes() -> tuple[Solution, dict]:
    return _drive(120.0)


def _errors_over_sigma(sol: Solution, truth: dict) -> dict[str, np.ndarray]:
    out = {}
    for p in sol.params:
        if p.estimated and p.name in truth.get(p.sensor, {}):
            err = np.ravel(np.asarray(p.value) - np.asarray(truth[p.sensor][p.name]["value"]))
            out[p.key] = err / np.ravel(p.sigma)
    return out


@pytest.mark.slow
def test_turned_imu_mounting_is_estimated_within_its_sigma(two_minutes) -> None:
    sol, truth = two_minutes
    est = sol.param("imu", "rotation_rpy")
    assert est.estimated and est.sigma is not None
    err = np.asarray(est.value) - TRUE_RPY
    assert np.all(np.abs(err) < 3.0 * np.asarray(est.sigma)), (err, est.sigma)
    assert np.all(np.abs(np.degrees(err[1:])) < 0.1)  # pitch and yaw: the target
    assert np.all(np.asarray(est.sigma) < 0.5 * np.asarray(est.prior_sigma))
    for key, z in _errors_over_sigma(sol, truth).items():
        assert np.all(np.abs(z) < 3.0), (key, z)
    assert any("estimated in the graph" in n and "renewed" in n for n in sol.notes)


@pytest.mark.slow
def test_mounting_has_correlations_and_its_uncertainty_reaches_the_other_sigmas(
        two_minutes) -> None:
    """Held at its true value the mounting hides its uncertainty; estimated it widens others."""
    sol, _ = two_minutes
    held, _ = _drive(120.0, estimate=False)
    assert held.param("imu", "rotation_rpy").sigma is None
    assert any(n.startswith("imu.rotation_rpy[") for pair in sol.correlations
               for n in pair[:2])
    ratio = {}
    for p in sol.params:
        other = held.param(p.sensor, p.name)
        if p.sigma is not None and other.sigma is not None:
            ratio[p.key] = np.ravel(p.sigma) / np.ravel(other.sigma)
    for key, r in ratio.items():
        assert np.all(r > 0.98), (key, r)  # a marginal over one more node (two solves apart)
    # the soft-iron terms that trade with the IMU's roll and pitch were overconfident when held
    # (the lever arm and steer offset widen by under 1 % now that the marginals come from the
    # undamped system)
    assert ratio["mag.soft_iron"].max() > 3.0


def test_configs_not_estimating_the_mounting_build_no_node() -> None:
    from roamcal.vehicle.calibrate import initial_graph

    sim = simulate(SimOptions(duration_s=30.0, seed=1))
    cfg = parse_config(sim.config)
    vg, _ = initial_graph(sim.stream, cfg, lambda stage, frac: None)
    assert vg.imu.mounting_key is None and not vg.values.exists(imu_model.MOUNT_KEY)
    facs = [vg.nonlinear.at(i) for i in vg.handles["imu"]["preintegration"]]
    assert all(isinstance(f, gtsam.CombinedImuFactor) for f in facs)


def test_fixed_lag_factors_hold_the_solved_mounting() -> None:
    """The replay gets GTSAM factors preintegrated at the graph's mounting value.

    The IMU sits at the base origin here: with a lever arm the replay's compensation is renewed
    at the new mounting, while the graph's factor holds the compensation of its start value.
    """
    from roamcal.vehicle.calibrate import initial_graph

    sim = simulate(SimOptions(duration_s=30.0, seed=1, imu_position=(0.0, 0.0, 0.0)))
    cfg = copy.deepcopy(sim.config)
    cfg["sensors"]["imu"]["estimate"] = [*cfg["sensors"]["imu"]["estimate"], "rotation_rpy"]
    vg, _ = initial_graph(sim.stream, parse_config(cfg), lambda stage, frac: None)
    values = gtsam.Values(vg.values)
    m = geo.so3_exp(np.array([0.0, 0.01, 0.02])) @ vg.inputs.imu.r_bs
    values.update(imu_model.MOUNT_KEY, gtsam.Rot3(m))
    lag = vg.imu.fixed_lag_factors(vg.state(values))
    mounted = vg.nonlinear.at(vg.handles["imu"]["preintegration"][5])
    assert isinstance(lag[6][0], gtsam.CombinedImuFactor)
    assert lag[6][0].error(values) == pytest.approx(mounted.error(values), rel=1e-6)


@pytest.mark.slow
def test_mounting_sigma_shrinks_with_a_longer_drive(two_minutes) -> None:
    """Ten minutes: a marginal that shrinks as data is added, the truth still within 3 sigma."""
    short, _ = two_minutes
    sol, truth = _drive(600.0)
    s_short = np.asarray(short.param("imu", "rotation_rpy").sigma)
    est = sol.param("imu", "rotation_rpy")
    assert np.all(np.asarray(est.sigma) < 0.7 * s_short)
    err = np.asarray(est.value) - TRUE_RPY
    assert np.all(np.abs(err) < 3.0 * np.asarray(est.sigma)), (err, est.sigma)
    assert np.all(np.abs(np.degrees(err[1:])) < 0.1)
    for key, z in _errors_over_sigma(sol, truth).items():
        assert np.all(np.abs(z) < 3.0), (key, z)
    assert math.degrees(float(est.sigma[2])) < 0.05
