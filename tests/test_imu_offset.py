"""An IMU away from the base origin and turned: the simulator, α, the compensation, the solve.

The IMU sits at r = (1.0, 0.0, 0.9) m with roll 180° and yaw 90°. The simulator is checked
against finite differences of its own true trajectory at the IMU point (not against its formula);
the model's α and lever-arm compensation are checked against the simulator's truth.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from roamcal import geometry as geo
from roamcal.config import parse_config
from roamcal.models import imu as imu_model
from roamcal.sim import SimOptions, SimResult, simulate
from roamcal.units import G0
from roamcal.vehicle.calibrate import calibrate

LEVER = (1.0, 0.0, 0.9)
TURNED = (math.pi, 0.0, math.pi / 2)
D1 = np.array([1.0, -8.0, 0.0, 8.0, -1.0]) / 12.0  # 5-point first derivative (times 1/h)
D2 = np.array([-1.0, 16.0, -30.0, 16.0, -1.0]) / 12.0  # 5-point second derivative (1/h^2)
G_W = np.array([0.0, 0.0, -G0])


def _stencil(x: np.ndarray, coef: np.ndarray, h: float, order: int) -> np.ndarray:
    """Return a 5-point derivative of rows x (NaN at the two rows of each end)."""
    out = np.full_like(x, np.nan)
    out[2:-2] = sum(c * x[k:len(x) - 4 + k] for k, c in enumerate(coef)) / h ** order
    return out


def _imu_input(res: SimResult) -> imu_model.ImuInput:
    """Return the IMU's input record as the vehicle graph prepares it."""
    d = res.stream["imu"]
    t = (d.t_ns - d.t_ns[0]).astype(np.float64) * 1e-9
    im, _ = imu_model.prepare_input(d, parse_config(res.config).sensors["imu"], t)
    return im


@pytest.fixture(scope="module")
def fine() -> SimResult:
    """A noiseless 30 s drive with a 1 kHz IMU and truth rows at every IMU sample."""
    return simulate(SimOptions(duration_s=30.0, imu_rate_hz=1000.0, truth_rate_hz=1000.0,
                               noiseless=True, imu_position=LEVER, imu_rotation_rpy=TURNED))


@pytest.fixture(scope="module")
def true_alpha(fine: SimResult) -> tuple[np.ndarray, float]:
    """Return the true body angular acceleration at 1 kHz and the largest |d²α/dt²|.

    α = dω_B/dt of the truth's body rates (for body rates the body-frame derivative is the
    angular acceleration, ω×ω = 0); its second derivative is taken over 10 ms steps.
    """
    w = fine.truth[["wx", "wy", "wz"]].to_numpy()
    alpha = _stencil(w, D1, 1e-3, 1)
    step = 10
    a2 = (alpha[2 * step:] - 2 * alpha[step:-step] + alpha[:-2 * step]) / (step * 1e-3) ** 2
    return alpha, float(np.nanmax(np.abs(a2)))


def test_simulator_accelerometer_is_the_rigid_body_motion_of_the_imu_point(fine) -> None:
    """Specific force of p + R·r by finite differences of the truth = the simulated readings.

    Tolerance: the 5-point second difference at h = 1 ms rounds off about 5·eps·|p|/h²
    (4e-7 m/s² at |p| ≈ 40 m) and truncates h⁴/90·|p⁽⁶⁾| (negligible); the positions are the
    simulator's trapezoid integral of its velocity, which adds h²/6·|v'''| (< 1e-7 m/s²).
    """
    o, tr = fine.options, fine.truth
    rot = geo.quat_to_matrix(tr[["qw", "qx", "qy", "qz"]].to_numpy())
    p_imu = tr[["x", "y", "z"]].to_numpy() + rot @ np.array(LEVER)
    a_imu = _stencil(p_imu, D2, 1e-3, 2)
    r_ws = rot @ geo.rpy_to_matrix(TURNED)
    f_s = np.einsum("nji,nj->ni", r_ws, a_imu - G_W)
    read = fine.stream["imu"].values("accel_x", "accel_y", "accel_z") - np.array(o.accel_bias)
    err = np.abs(f_s - read)[2:-2]
    assert err.max() < 5e-6
    # the angular-acceleration term is really in there: α×r is far above that tolerance
    w = tr[["wx", "wy", "wz"]].to_numpy()
    alpha = _stencil(w, D1, 1e-3, 1)[2:-2]
    assert np.linalg.norm(np.cross(alpha, LEVER), axis=1).max() > 0.1


def test_angular_acceleration_matches_the_truth_on_even_and_uneven_stamps(fine, true_alpha
                                                                         ) -> None:
    """α from the 100 Hz gyro (and from jittered stamps) = the truth's, within the fit's bias.

    A local quadratic fit over ±T (T = 50 ms) differentiates a cubic term wrongly by at most
    T²/6·|α''| (the least-squares slope of t³ is Σt⁴/Σt² ≤ T² times the cubic coefficient).
    """
    alpha, a2max = true_alpha
    o = fine.options
    r_bs = geo.rpy_to_matrix(TURNED)
    t = (fine.truth.t_ns.to_numpy() - fine.truth.t_ns.iloc[0]) * 1e-9
    gyro = fine.stream["imu"].values("gyro_x", "gyro_y", "gyro_z") - np.array(o.gyro_bias)
    half = 0.5 * imu_model.ALPHA_WINDOW_S
    tol = half ** 2 / 6 * a2max
    # the simulator's bumps make |α''| large (tens of rad/s⁴): the bound is then about
    # 0.01 rad/s², 0.013 m/s² at r = 1.35 m, zero-mean and below the 100 Hz accelerometer
    # noise of 0.02 m/s²
    assert tol < 0.015
    rng = np.random.default_rng(3)
    even = np.arange(0, len(t), 10)
    base = np.arange(10, len(t) - 10, 10)
    uneven = base + rng.integers(-3, 4, len(base))
    for idx in (even, uneven):
        est = imu_model.angular_acceleration(t[idx], gyro[idx]) @ r_bs.T
        inner = slice(6, -6)  # the window is shifted inward within 5 samples of the ends
        assert np.nanmax(np.abs(est - alpha[idx])[inner]) < tol
        assert np.nanmax(np.abs(est - alpha[idx])[-6:-1]) < 10 * tol


def test_angular_acceleration_noise_is_the_fit_slopes() -> None:
    """White gyro noise σ gives α noise σ·sqrt(12/(W(W²−1)))/h (W = 11 samples at 100 Hz)."""
    rng = np.random.default_rng(0)
    t = np.arange(100_000) / 100.0
    sigma = 2e-3
    est = imu_model.angular_acceleration(t, rng.standard_normal((len(t), 3)) * sigma)
    width = 11
    expect = sigma * math.sqrt(12.0 / (width * (width ** 2 - 1))) / 0.01
    np.testing.assert_allclose(est.std(axis=0), expect, rtol=0.03)


@pytest.fixture(scope="module")
def pair() -> tuple[SimResult, SimResult]:
    """The same noiseless 60 s drive, IMU turned, at the lever arm and at the base origin."""
    common = {"duration_s": 60.0, "noiseless": True, "imu_rotation_rpy": TURNED}
    return (simulate(SimOptions(imu_position=LEVER, **common)),
            simulate(SimOptions(imu_position=(0.0, 0.0, 0.0), **common)))


def test_compensated_force_is_what_an_accelerometer_at_the_origin_reads(pair, true_alpha
                                                                        ) -> None:
    """base_origin_force of the offset IMU = the readings of the same IMU at the base origin.

    Its only error is α's: |δα|·|r| ≤ T²/6·|α''|·|r| (the bound of the α test; |α''| from the
    30 s fine drive, the same path); the centripetal term is exact with noiseless rates.
    """
    off, origin = pair
    im = _imu_input(off)
    assert im.gyro_rate is not None and _imu_input(origin).gyro_rate is None
    comp = imu_model.base_origin_force(im, np.asarray(off.options.gyro_bias))
    ref = origin.stream["imu"].values("accel_x", "accel_y", "accel_z")
    tol = (0.5 * imu_model.ALPHA_WINDOW_S) ** 2 / 6 * true_alpha[1] * np.linalg.norm(LEVER)
    err = np.linalg.norm(comp - ref, axis=1)
    assert err[:-6].max() < tol
    # GTSAM's body_P_sensor alone (centripetal only) would be off by α×r, far beyond that
    r_bs = im.r_bs
    w_b = (im.gyro - off.options.gyro_bias) @ r_bs.T
    centripetal_only = im.accel - np.cross(w_b, np.cross(w_b, LEVER)) @ r_bs
    assert np.linalg.norm(centripetal_only - ref, axis=1).max() > 50 * tol


def _preintegrate(im: imu_model.ImuInput, t_key: np.ndarray, bias_lin, bias_gyro_comp):
    """Return the pieces' preintegrations at bias_lin, the readings compensated at a gyro bias."""
    params = imu_model.preintegration_params(im.noise, im.r_bs)
    accel = imu_model.base_origin_force(im, bias_gyro_comp)
    return imu_model.preintegrate(im.t_s, im.gyro, accel, t_key, params, bias_lin)


def test_preintegrated_offset_imu_predicts_the_base_frame_truth(pair, true_alpha) -> None:
    """Between keyframes 0.1 s apart the preintegration carries the true base state to the next.

    The bias is the true one, in the sensor frame (the turned mounting makes any frame mix-up
    show as ~0.1 m/s² of error).
    """
    import gtsam

    off, _ = pair
    o, im, tr = off.options, _imu_input(off), off.truth
    bias = gtsam.imuBias.ConstantBias(np.array(o.accel_bias), np.array(o.gyro_bias))
    sel = np.arange(600, 5900, 10)  # moving part, every 10th truth row (the IMU stamps)
    t_key = im.t_s[sel]
    pims = _preintegrate(im, t_key, bias, np.array(o.gyro_bias))
    rot = geo.quat_to_matrix(tr[["qw", "qx", "qy", "qz"]].to_numpy()[sel])
    pos, vel = tr[["x", "y", "z"]].to_numpy()[sel], tr[["vx", "vy", "vz"]].to_numpy()[sel]
    dv, dp = [], []
    for k, pim in enumerate(pims):
        nav = pim.predict(gtsam.NavState(gtsam.Rot3(rot[k]), pos[k], vel[k]), bias)
        dv.append(np.linalg.norm(nav.velocity() - vel[k + 1]))
        dp.append(np.linalg.norm(nav.position() - pos[k + 1]))
    # the midpoint rule over 10 ms pieces (< 1e-4 m/s) and α's fit error (the bound of the α
    # test times |r|, over the 0.1 s interval) dominate
    tol_force = (0.5 * imu_model.ALPHA_WINDOW_S) ** 2 / 6 * true_alpha[1] * np.linalg.norm(LEVER)
    assert max(dv) < 1e-4 + tol_force * 0.1 and max(dp) < 1e-5 + tol_force * 0.1 ** 2


def test_bias_jacobians_stay_right_after_compensation(pair) -> None:
    """GTSAM's first-order bias correction matches re-preintegrating at the other bias.

    Accel bias: the compensation does not depend on it, Δv and Δp are linear in it, and it is
    subtracted in the sensor frame: the correction is exact (a sensor-frame shift of 0.05 m/s²,
    which the turned mounting would show as ~0.1 m/s² if the frames were mixed up). Gyro bias:
    GTSAM does not see the centripetal term's dependence on it (2|ω||r| per rad/s), so the
    correction misses at most 2·max|ω|·|r|·|δb|·Δt in Δv beyond GTSAM's own second-order error.
    """
    import gtsam

    off, _ = pair
    o, im = off.options, _imu_input(off)
    bg, ba = np.array(o.gyro_bias), np.array(o.accel_bias)
    t_key = im.t_s[np.arange(600, 5900, 10)]
    true = gtsam.imuBias.ConstantBias(ba, bg)
    ref = _preintegrate(im, t_key, true, bg)
    nav0 = gtsam.NavState(gtsam.Rot3(), np.zeros(3), np.array([5.0, 0.0, 0.0]))
    d_a = np.array([0.05, -0.03, 0.04])
    lin = _preintegrate(im, t_key, gtsam.imuBias.ConstantBias(ba + d_a, bg), bg)
    for a, b in zip(ref, lin, strict=True):
        pa, pb = a.predict(nav0, true), b.predict(nav0, true)
        assert np.linalg.norm(pa.velocity() - pb.velocity()) < 1e-9
        assert np.linalg.norm(pa.position() - pb.position()) < 1e-10
    d_g = np.array([1e-3, -1e-3, 1e-3])
    lin = _preintegrate(im, t_key, gtsam.imuBias.ConstantBias(ba, bg + d_g), bg + d_g)
    w_max = float(np.linalg.norm(im.gyro - bg, axis=1).max())
    bound = 2 * w_max * np.linalg.norm(LEVER) * np.linalg.norm(d_g) * 0.1
    gaps = [np.linalg.norm(a.predict(nav0, true).velocity() - b.predict(nav0, true).velocity())
            for a, b in zip(ref, lin, strict=True)]
    assert max(gaps) < bound + 1e-6


def _z_scores(res: SimResult, sol) -> dict[str, np.ndarray]:
    """Return |error| / sigma of every estimated parameter that has a true value."""
    truth = res.calibration["sensors"]
    return {p.key: np.abs(np.asarray(p.value) - np.asarray(truth[p.sensor][p.name]["value"],
                                                           float)) / p.sigma
            for p in sol.params if p.estimated and p.name in truth.get(p.sensor, {})}


@pytest.fixture(scope="module")
def solved() -> dict[str, tuple[SimResult, object]]:
    """A 120 s drive with the turned IMU a metre off, and at the origin; calibrated 10 % off."""
    out = {}
    for name, where in (("offset", LEVER), ("origin", (0.0, 0.0, 0.0))):
        res = simulate(SimOptions(duration_s=120.0, seed=1, imu_position=where,
                                  imu_rotation_rpy=TURNED))
        out[name] = res, calibrate(res.stream, parse_config(res.config))
    return out


@pytest.mark.slow
def test_offset_turned_imu_calibrates_every_parameter_within_three_sigma(solved) -> None:
    """Every estimated parameter within 3 sigma, and as close as with the IMU at the origin."""
    z_off, z_origin = (_z_scores(*solved[k]) for k in ("offset", "origin"))
    assert {"imu.gyro_bias", "imu.accel_bias", "gnss.lever_arm", "wheels.k_speed",
            "wheels.k_steer", "wheels.steer_offset", "mag.hard_iron",
            "mag.soft_iron"} <= set(z_off)
    for key, z in z_off.items():
        assert np.all(z <= 3.0), f"{key}: |error|/sigma {z}"
        assert np.all(np.abs(z - z_origin[key]) < 0.3), f"{key}: {z} vs {z_origin[key]} at origin"
    res, sol = solved["offset"]
    ab = sol.param("imu", "accel_bias")  # sensor frame, as the simulator's truth
    assert np.all(np.abs(ab.value - np.asarray(res.calibration["sensors"]["imu"]["accel_bias"]
                                               ["value"])) < 0.01)


def _truth_error(traj, truth) -> np.ndarray:
    tt = truth.t_ns.to_numpy() * 1e-9
    e = np.column_stack([traj[a] - np.interp(traj.t, tt, truth[a]) for a in "xyz"])
    return np.linalg.norm(e, axis=1)


@pytest.mark.slow
def test_track_through_a_gnss_cut_is_as_good_as_with_the_imu_at_the_origin() -> None:
    """Batch and fixed-lag track (true calibration) dead-reckon a 20 s cut as at the origin.

    Both use the batch graph's preintegration; with GTSAM's centripetal-only correction the
    offset IMU drifted 0.48 m in this cut (0.09 m at the origin).
    """
    from roamcal.track import TrackMode, TrackOptions, track_stream, tracking_config

    worst = {}
    for name, where in (("offset", LEVER), ("origin", (0.0, 0.0, 0.0))):
        sim = simulate(SimOptions(duration_s=90.0, seed=41, imu_position=where,
                                  imu_rotation_rpy=TURNED))
        cfg, _ = tracking_config(parse_config(sim.config), sim.calibration)
        res = track_stream(sim.stream, cfg, TrackOptions(mode=TrackMode.FIXED_LAG, lag_s=5.0,
                                                         drop_gnss=((50.0, 70.0),),
                                                         sigmas=False))
        t_rel = res.fixed_lag.causal.t.to_numpy() - sim.stream.t0_ns * 1e-9
        cut = (t_rel >= 50.0) & (t_rel <= 70.0)
        worst[name] = [float(_truth_error(tab, sim.truth)[cut].max())
                       for tab in (res.fixed_lag.causal, res.batch.trajectory)]
    assert max(worst["origin"]) < 0.15
    np.testing.assert_allclose(worst["offset"], worst["origin"], atol=0.02)
