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


def test_interpolated_rotation_jacobians_match_numerical() -> None:
    rot, pos = random_poses(RNG, 3)
    k = np.array([0, 0, 1, 1])
    s = np.array([0.0, 0.3, 0.6, 1.0])
    v = RNG.normal(size=3)
    rt, d0, d1 = fx.interpolate_rotation(rot, k, s)

    def f(r, p):
        return np.einsum("nji,j->ni", fx.interpolate_rotation(r, k, s)[0], v)

    # analytic: d(R(t)ᵀv)/dε = [R(t)ᵀv]×
    base = geo.hat(np.einsum("nji,j->ni", rt, v))
    for key in range(3):
        num = numeric_pose_jac(f, rot, pos, key)[:, :, :3]
        ana = np.where((k == key)[:, None, None], base @ d0, 0.0) + \
            np.where((k + 1 == key)[:, None, None], base @ d1, 0.0)
        assert np.allclose(ana, num, atol=1e-6)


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
