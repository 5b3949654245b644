"""Sensor-model rows: analytic Jacobians against numerical derivatives, twist integration."""

from __future__ import annotations

import numpy as np
import pytest
from posediff import numeric_pose_jac, random_poses

from roamcal import geometry as geo
from roamcal.models import ackermann, diff_drive, odometry
from roamcal.models import factors as fx

RNG = np.random.default_rng(3)


def test_relative_sensor_motion_jacobians_match_numerical() -> None:
    rot, pos = random_poses(RNG, 4)
    r_bs = geo.rpy_to_matrix(np.array([0.1, -0.2, 0.3]))
    t_bs = np.array([0.4, -0.2, 0.7])

    def f(r, p):
        t, phi, *_ = fx.relative_sensor_motion(r, p, r_bs, t_bs)
        return np.concatenate([t, phi], axis=1)

    _, _, jt0, jt1, jp0, jp1 = fx.relative_sensor_motion(rot, pos, r_bs, t_bs)
    for k in range(1, 3):
        num = numeric_pose_jac(f, rot, pos, k)
        assert np.allclose(jt0[k], num[k, :3], atol=1e-6)
        assert np.allclose(jp0[k], num[k, 3:], atol=1e-6)
        assert np.allclose(jt1[k - 1], num[k - 1, :3], atol=1e-6)
        assert np.allclose(jp1[k - 1], num[k - 1, 3:], atol=1e-6)


def _assert_interpolation_jacobians(rot, pos, k, s, v, *turns) -> None:
    """d(R(t)ᵀv)/dθ_k, dθ_k+1 of interpolate_rotation against numerical differences."""
    rt, d0, d1 = fx.interpolate_rotation(rot, k, s, *turns)

    def f(r, p):
        return np.einsum("nji,j->ni", fx.interpolate_rotation(r, k, s, *turns)[0], v)

    # analytic: d(R(t)ᵀv)/dε = [R(t)ᵀv]×
    base = geo.hat(np.einsum("nji,j->ni", rt, v))
    for key in range(3):
        num = numeric_pose_jac(f, rot, pos, key)[:, :, :3]
        ana = np.where((k == key)[:, None, None], base @ d0, 0.0) + \
            np.where((k + 1 == key)[:, None, None], base @ d1, 0.0)
        assert np.allclose(ana, num, atol=1e-6)


def test_interpolated_rotation_jacobians_match_numerical() -> None:
    rot, pos = random_poses(RNG, 3)
    k = np.array([0, 0, 1, 1])
    s = np.array([0.0, 0.3, 0.6, 1.0])
    v = RNG.normal(size=3)
    _assert_interpolation_jacobians(rot, pos, k, s, v)


def test_gyro_interpolated_rotation_jacobians_match_numerical() -> None:
    rot, pos = random_poses(RNG, 3)
    k = np.array([0, 0, 1, 1])
    s = np.array([0.0, 0.3, 0.6, 1.0])
    turn_end = geo.so3_exp(RNG.normal(scale=0.3, size=(4, 3)))
    turn = geo.so3_exp(RNG.normal(scale=0.2, size=(4, 3)))
    turn[0] = np.eye(3)  # at the keyframe itself the gyro has not turned
    turn[3] = turn_end[3]  # ... and at the next one it has turned by the whole interval
    v = RNG.normal(size=3)
    rt = fx.interpolate_rotation(rot, k, s, turn, turn_end)[0]
    assert np.allclose(rt[0], rot[0]) and np.allclose(rt[3], rot[2])  # the ends are keyframes
    _assert_interpolation_jacobians(rot, pos, k, s, v, turn, turn_end)


def test_gyro_interpolation_follows_rocking_between_keyframes() -> None:
    """A body rocking at 1 Hz, keyframes 10 Hz: the chord cuts the arcs, the gyro does not."""
    from roamcal.models.sensor import Frame

    t_imu = np.arange(0.0, 2.0, 0.005)
    amp, f_hz = np.radians(4.0), 1.0
    rate = np.zeros((len(t_imu), 3))
    rate[:, 0] = amp * 2 * np.pi * f_hz * np.cos(2 * np.pi * f_hz * (t_imu + 0.0025))  # midpoint
    t_key = np.arange(0.0, 2.01, 0.1)
    rot = geo.rpy_to_matrix(np.column_stack([amp * np.sin(2 * np.pi * f_hz * t_key),
                                             np.zeros((len(t_key), 2))]))
    frame = Frame(0, t_key, rot, t_imu, rate)
    t = np.arange(0.01, 1.99, 0.02)
    truth = amp * np.sin(2 * np.pi * f_hz * t)
    k, frac = frame.interval_of(t)
    chord = geo.matrix_to_rpy(fx.interpolate_rotation(rot, k, frac)[0])[:, 0]
    gyro = geo.matrix_to_rpy(fx.interpolate_rotation(rot, k, frac, *frame.turns(t, k))[0])[:, 0]
    assert np.max(np.abs(chord - truth)) > 5e-4  # rad: the chord's sag on these arcs
    assert np.max(np.abs(gyro - truth)) < 0.05 * np.max(np.abs(chord - truth))


@pytest.mark.parametrize("model,args,params", [
    (ackermann.twist, 2, (0.0584, -0.5622, -0.006, 1.25)),
    (diff_drive.twist, 2, (0.165, 0.167, 0.55)),
    (odometry.twist, 2, (1.02, 0.97)),
])
def test_twist_model_parameter_jacobians(model, args, params) -> None:
    z = tuple(RNG.normal(0.5, 0.3, 8) for _ in range(args))
    _v, _w, dv, dw = model(*z, *params)
    h = 1e-7
    for i in range(len(params)):
        hi = list(params)
        lo = list(params)
        hi[i] += h
        lo[i] -= h
        vp, wp, _, _ = model(*z, *hi)
        vm, wm, _, _ = model(*z, *lo)
        assert np.allclose(dv[:, i], (vp - vm) / (2 * h), atol=1e-6)
        assert np.allclose(dw[:, i], (wp - wm) / (2 * h), atol=1e-6)


def test_twist_integration_of_a_circle() -> None:
    """Constant speed and yaw rate: the integrated chord matches the circle exactly."""
    t_read = np.arange(0, 2.0, 0.02)
    t_key = np.array([0.1, 0.5, 0.9, 1.3])
    pieces = fx.twist_pieces(t_read, t_key)
    assert pieces.covered.all()
    v, w = np.full(len(t_read), 3.0), np.full(len(t_read), 0.5)
    assert v.shape == w.shape
    delta, jac = fx.preintegrate_twist(pieces, v, w, np.ones((len(t_read), 1)),
                                       np.zeros((len(t_read), 1)))
    dt = 0.4
    radius = 3.0 / 0.5
    assert np.allclose(delta[:, 2], 0.5 * dt)
    assert np.allclose(delta[:, 0], radius * np.sin(0.5 * dt), atol=1e-5)
    assert np.allclose(delta[:, 1], radius * (1 - np.cos(0.5 * dt)), atol=1e-5)
    assert np.allclose(jac[:, 0, 0], delta[:, 0] / 3.0, atol=1e-9)


def test_twist_pieces_leave_gaps_uncovered() -> None:
    t_read = np.r_[np.arange(0, 1.0, 0.02), np.arange(3.0, 4.0, 0.02)]
    pieces = fx.twist_pieces(t_read, np.array([0.2, 0.6, 1.5, 2.5, 3.2, 3.6]))
    assert pieces.covered.tolist() == [True, False, False, False, True]


def test_twist_rows_jacobians_match_numerical() -> None:
    rot, pos = random_poses(RNG, 5)
    t_key = np.array([0.0, 0.1, 0.2, 0.3, 0.4])
    t_read = np.arange(-0.01, 0.45, 0.02)
    pieces = fx.twist_pieces(t_read, t_key)
    n = len(t_read)
    v, w = RNG.normal(3, 0.2, n), RNG.normal(0, 0.3, n)
    delta, jd = fx.preintegrate_twist(pieces, v, w, np.zeros((n, 1)), np.zeros((n, 1)))
    r_bs, t_bs = np.eye(3), np.array([0.3, 0.0, 0.2])
    sig = np.array([0.05, 0.05, 0.1, 0.02])
    rows = fx.twist_rows(rot, pos, r_bs, t_bs, pieces, delta, jd, sig)

    def f(r, p):
        return fx.twist_rows(r, p, r_bs, t_bs, pieces, delta, jd, sig).e

    for key in (1, 2):
        num = numeric_pose_jac(f, rot, pos, key)
        sel = rows.interval == key
        assert np.allclose(rows.jx0[sel], num[sel], atol=1e-5)
        sel1 = rows.interval == key - 1
        assert np.allclose(rows.jx1[sel1], num[sel1], atol=1e-5)


def test_specs_import_without_gtsam() -> None:
    import subprocess
    import sys

    code = "import roamcal.models, sys; assert 'gtsam' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)
