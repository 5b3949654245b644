"""The magnetometer factor: analytic Jacobians, rotations at reading times, ellipsoid fit, solve."""

from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import F, H, M, R, X

from roamcal import geometry as geo
from roamcal.models import magnetometer as mag

RNG = np.random.default_rng(7)


def _random_rot() -> gtsam.Rot3:
    return gtsam.Rot3.Expmap(RNG.normal(size=3))


def _setup(pose_keys: bool, robust_k: float | None = None):
    n_kf, per = 4, 5
    kf_index = np.repeat(np.arange(n_kf), per)
    n = len(kf_index)
    delta = np.array([gtsam.Rot3.Expmap(RNG.normal(scale=0.2, size=3)).matrix() for _ in range(n)])
    z = RNG.normal(scale=30.0, size=(n, 3))
    r_bs = gtsam.Rot3.Ypr(0.3, -0.2, 0.1).matrix()
    keys = [X(k) if pose_keys else R(k) for k in range(n_kf)]
    params = mag.MagParams(hard_iron_key=H(0), soft_iron_key=M(0), field_key=F(0))
    graph = gtsam.NonlinearFactorGraph()
    chunks = mag.add_magnetometer_factors(graph, keys, kf_index, delta, z, 0.5, params=params,
                                          R_BS=r_bs, pose_keys=pose_keys, chunk=12,
                                          robust_k=robust_k)
    values = gtsam.Values()
    for k in keys:
        rot = _random_rot()
        if pose_keys:
            values.insert(k, gtsam.Pose3(rot, RNG.normal(size=3)))
        else:
            values.insert(k, rot)
    values.insert(H(0), RNG.normal(scale=10, size=3))
    values.insert(M(0), (np.eye(3) + RNG.normal(scale=0.1, size=(3, 3))).reshape(9))
    values.insert(F(0), np.array([0.0, 20.0, -40.0]))
    return graph, values, chunks


def _key_dim(values: gtsam.Values, key: int) -> int:
    for reader, dim in ((values.atRot3, 3), (values.atPose3, 6)):
        try:
            reader(key)
            return dim
        except RuntimeError:
            pass
    return len(values.atVector(key))


def _numeric_jacobian(factor: gtsam.NonlinearFactor, values: gtsam.Values, key: int,
                      eps: float = 1e-6) -> np.ndarray:
    cols = []
    d = _key_dim(values, key)
    for i in range(d):
        errs = []
        for sign in (1.0, -1.0):
            delta = np.zeros(d)
            delta[i] = sign * eps
            probe = gtsam.VectorValues()
            probe.insert(key, delta)
            errs.append(factor.unwhitenedError(values.retract(probe)))
        cols.append((errs[0] - errs[1]) / (2 * eps))
    return np.column_stack(cols)


@pytest.mark.parametrize("pose_keys", [False, True])
@pytest.mark.parametrize("robust_k", [None, 1.0])
def test_jacobians_match_numerical_derivatives(pose_keys: bool, robust_k: float | None) -> None:
    graph, values, _ = _setup(pose_keys, robust_k)
    assert graph.size() >= 2  # chunked: 20 readings, at most 12 per factor
    for i in range(graph.size()):
        factor = graph.at(i)
        lin = factor.linearize(values)
        a_full, _ = lin.jacobian()
        col = 0
        for key in list(factor.keys()):
            numeric = _numeric_jacobian(factor, values, key)
            width = numeric.shape[1]
            analytic = a_full[:, col:col + width]
            col += width
            if robust_k is None:
                np.testing.assert_allclose(analytic, numeric, atol=1e-5, rtol=1e-5)
            else:  # reweighted Jacobian: same direction as the true one, smaller where kernel bites
                norms_a = np.linalg.norm(analytic)
                assert norms_a <= np.linalg.norm(numeric) * 1.5 + 1e-9


def test_integrate_gyro_matches_sequential_rot3() -> None:
    t = np.cumsum(RNG.uniform(0.008, 0.012, size=500))
    w = RNG.normal(scale=1.0, size=(500, 3))
    bias = np.array([0.01, -0.02, 0.03])
    q = geo.integrate_gyro(t, w, bias, t)
    rot = gtsam.Rot3()
    for j in range(499):
        rot = rot.compose(gtsam.Rot3.Expmap((w[j] - bias) * (t[j + 1] - t[j])))
    np.testing.assert_allclose(geo.quat_to_matrix(q[-1]), rot.matrix(), atol=1e-9)


def test_gyro_delta_rotations_are_relative_to_the_keyframe() -> None:
    t = np.arange(0, 2, 0.01)
    w = np.tile([0.0, 0.0, 1.0], (len(t), 1))  # 1 rad/s about z
    idx, d_r = mag.gyro_delta_rotations(np.array([0.0, 1.0]), t, w, np.zeros(3),
                                        np.array([0.5, 1.25]))
    assert idx.tolist() == [0, 1]
    np.testing.assert_allclose(d_r[0], gtsam.Rot3.Rz(0.5).matrix(), atol=1e-9)
    np.testing.assert_allclose(d_r[1], gtsam.Rot3.Rz(0.25).matrix(), atol=1e-9)


def test_ellipsoid_fit_recovers_symmetric_soft_iron_and_hard_iron() -> None:
    m_true = np.array([[1.05, 0.03, -0.02], [0.03, 0.97, 0.04], [-0.02, 0.04, 1.01]])
    s_true = np.array([12.0, -5.0, 30.0])
    dirs = RNG.normal(size=(3000, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    z = (m_true @ (45.0 * dirs).T).T + s_true + RNG.normal(scale=0.05, size=(3000, 3))
    fit = mag.fit_ellipsoid(z)
    np.testing.assert_allclose(fit.hard_iron, s_true, atol=0.05)
    # M·|h| is the gauge-free product
    np.testing.assert_allclose(fit.soft_iron * fit.field_norm, m_true * 45.0, atol=0.1)
    assert mag.norm_spread(mag.corrected_field(z, fit.hard_iron, fit.soft_iron)) < 0.002
    assert mag.norm_spread(z) > 0.05


def test_solve_with_known_rotations_recovers_calibration() -> None:
    """Rotations pinned by priors: s, M and h come back from readings alone."""
    n_kf, per = 60, 10
    rots = [gtsam.Rot3.Expmap(RNG.normal(scale=2.0, size=3)) for _ in range(n_kf)]
    kf_index = np.repeat(np.arange(n_kf), per)
    delta = np.array([gtsam.Rot3.Expmap(RNG.normal(scale=0.1, size=3)).matrix()
                      for _ in kf_index])
    m_true = np.array([[1.1, 0.05, 0.0], [-0.03, 0.95, 0.02], [0.01, 0.0, 1.02]])
    s_true = np.array([3e-6, -2e-6, 1e-5])
    h_true = np.array([0.0, 2.2e-5, -4.1e-5])  # tesla
    z = np.array([m_true @ (rots[k].matrix() @ d).T @ h_true + s_true
                  for k, d in zip(kf_index, delta, strict=True)])
    sigma = mag.default_sigma("T")
    assert sigma == pytest.approx(1e-7)
    z += RNG.normal(scale=sigma, size=z.shape)
    graph = gtsam.NonlinearFactorGraph()
    params = mag.MagParams(hard_iron_key=H(0), soft_iron_key=M(0), field=h_true)
    mag.add_magnetometer_factors(graph, [R(k) for k in range(n_kf)], kf_index, delta, z, sigma,
                                 params=params)
    values = gtsam.Values()
    for k, rot in enumerate(rots):
        values.insert(R(k), rot)
        graph.add(gtsam.PriorFactorRot3(R(k), rot, gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
    values.insert(H(0), np.zeros(3))
    values.insert(M(0), np.eye(3).reshape(9))
    result = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    np.testing.assert_allclose(result.atVector(H(0)), s_true, atol=5e-8)
    np.testing.assert_allclose(result.atVector(M(0)).reshape(3, 3), m_true, atol=5e-3)


def test_default_sigma_follows_the_reading_unit() -> None:
    assert mag.default_sigma("uT") == pytest.approx(0.1)
    assert mag.default_sigma("gauss") == pytest.approx(1e-3)
    assert mag.default_sigma("uT", configured=0.4) == 0.4


@pytest.mark.parametrize("east, norm", [(True, None), (True, 45.0), (False, 45.0)])
def test_field_gauge_factor_pins_east_and_norm(east: bool, norm: float | None) -> None:
    factor = mag.field_gauge_factor(F(0), norm, 0.01, east=east)
    values = gtsam.Values()
    values.insert(F(0), np.array([0.3, 20.0, -40.0]))
    a, _ = factor.linearize(values).jacobian()
    np.testing.assert_allclose(a, _numeric_jacobian(factor, values, F(0)), atol=1e-6)
    err = factor.unwhitenedError(values)
    expected = ([0.3] if east else []) + ([np.linalg.norm([0.3, 20, -40]) - 45.0] if norm else [])
    np.testing.assert_allclose(err * 0.01, expected, atol=1e-12)


def test_huber_scale_keeps_inliers_and_shrinks_outliers() -> None:
    white = np.array([[0.5, 0.0, 0.0], [10.0, 0.0, 0.0]])
    err, jac = mag.huber_scale(white, 2.0)
    assert err[0] == 1.0 and jac[0] == 1.0
    # 0.5·|scaled error|² equals the Huber cost k·|e| − k²/2
    assert 0.5 * (err[1] * 10.0) ** 2 == pytest.approx(2.0 * 10.0 - 2.0)
    assert jac[1] == pytest.approx(np.sqrt(0.2))


def test_fresh_mask_drops_held_repeats() -> None:
    z = np.array([[1.0, 2, 3], [1, 2, 3], [1, 2, 3], [4, 5, 6], [4, 5, 6], [1, 2, 3]])
    assert mag.fresh_mask(z).tolist() == [True, False, False, True, False, True]


# --- physical soft iron: WMM gauge, det > 0, one-axis fallback --------------------------------

PHIDGETS = Path(__file__).resolve().parents[2] / "shared/data/real/phidgets_imu_mag_nan.bag"


def _mag_params(sol) -> dict[str, object]:
    return {p.name: p for p in sol.params if p.sensor == "mag"}


def test_excitation_tells_one_axis_from_full_rotations() -> None:
    """Turning about z only leaves z unexcited; random rotations excite every direction."""
    yaw = np.array([geo.rpy_to_matrix([0.0, 0.0, a]) for a in np.linspace(0, 6, 300)])
    one = mag.excitation(yaw)
    assert one.one_axis and one.axis_name() == "z"
    assert one.held()[2, 2] and one.held()[0, 1] and not one.held()[0, 0]
    full = mag.excitation(np.array([_random_rot().matrix() for _ in range(300)]))
    assert not full.one_axis and full.values[0] > 0.5


def test_a_reflection_is_flipped_to_the_equal_physical_solution() -> None:
    """(−M, −h) predicts the same readings as (M, h); det > 0 is kept, a fixed h is not flipped."""
    m = np.diag([1.0, 1.1, -0.9])
    h = np.array([0.0, 20.0, -40.0])
    r = _random_rot().matrix()
    m2, h2, flipped = mag.physical_soft_iron(m, h)
    assert flipped and np.linalg.det(m2) > 0
    assert m2 @ r.T @ h2 == pytest.approx(m @ r.T @ h)
    assert not mag.physical_soft_iron(m, None)[2]


def test_wmm_fixes_the_field_norm_when_soft_iron_is_estimated(sim_drive) -> None:
    """Field unset, soft iron estimated: |h| lands within 3 % of the WMM (not the M·|h| drift).

    The simulator's field (45.7 uT) is not the WMM's at its datum (47.8 uT): the gauge follows
    the model, the readings' fit (hard iron) does not suffer.
    """
    from roamcal.config import parse_config
    from roamcal.vehicle.calibrate import calibrate

    sim = sim_drive(duration_s=60.0, seed=3)
    config = dict(sim.config)
    config["sensors"] = {**config["sensors"], "mag": dict(config["sensors"]["mag"])}
    config["sensors"]["mag"]["params"] = {k: v for k, v in
                                          config["sensors"]["mag"]["params"].items()
                                          if k != "field"}
    sol = calibrate(sim.stream, parse_config(config))
    p = _mag_params(sol)
    assert p["field"].estimated and "WMM-2020" in p["field"].note
    assert np.linalg.norm(p["field"].value) == pytest.approx(47.76e-6, rel=0.03)
    assert np.linalg.det(p["soft_iron"].value) > 0
    assert p["hard_iron"].value == pytest.approx(sim.options.hard_iron_t, abs=0.5e-6)


def test_one_axis_drive_falls_back_to_hard_iron_and_diagonal_scale(sim_drive) -> None:
    """Flat ground, no bumps: the vehicle turns about z only.

    Hard iron and the x/y scales are estimated; the off-diagonals and the z scale are reported
    held (sigma 0) with the reason, and a note says so.
    """
    from roamcal.config import parse_config
    from roamcal.vehicle.calibrate import calibrate

    sim = sim_drive(duration_s=60.0, seed=3, terrain_scale=0.0, bump_scale=0.0)
    sol = calibrate(sim.stream, parse_config(sim.config))
    p = _mag_params(sol)
    soft = p["soft_iron"]
    sig = np.asarray(soft.sigma)
    assert soft.estimated and np.all(sig[[0, 1], [0, 1]] > 0)
    assert np.all(sig[~np.eye(3, dtype=bool)] == 0) and sig[2, 2] == 0
    assert "held fixed" in soft.note and "one axis only (z" in soft.note
    configured = np.asarray(sim.config["sensors"]["mag"]["params"]["soft_iron"])
    held = ~np.eye(3, dtype=bool)
    assert np.asarray(soft.value)[held] == pytest.approx(configured[held], abs=1e-5)
    true = np.asarray(sim.options.soft_iron)
    assert np.diag(soft.value)[:2] == pytest.approx(np.diag(true)[:2], abs=0.01)
    hard = p["hard_iron"]
    assert hard.estimated and hard.value[:2] == pytest.approx(sim.options.hard_iron_t[:2],
                                                              abs=0.3e-6)
    assert "soft_iron[2,2]" in hard.note
    assert any("diagonal soft iron" in n for n in sol.notes)
    assert np.linalg.det(soft.value) > 0


@pytest.mark.slow
@pytest.mark.skipif(not PHIDGETS.exists(), reason="real Phidgets bag absent")
def test_phidgets_bag_stays_physical() -> None:
    """The Phidgets bag (no config, turned about z only; was hard iron 335 uT, det −34.7)."""
    from roamcal.io import load_stream
    from roamcal.pipeline import config_from_stream, solve

    stream = load_stream([PHIDGETS])
    sol, _ = solve(stream, config_from_stream(stream))
    p = {x.name: x for x in sol.params if x.sensor == "imu_mag"}
    soft, hard, field = (np.asarray(p[n].value) for n in ("soft_iron", "hard_iron", "field"))
    assert np.linalg.det(soft) > 0
    assert np.linalg.norm(hard) < np.linalg.norm(field)
    assert 25e-6 < np.linalg.norm(field) < 65e-6  # an Earth field
    assert "one axis only (z" in p["soft_iron"].note
    assert any("no datum" in n for n in sol.notes)  # and no invented place
