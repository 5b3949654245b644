"""roamcal.geometry checked another way: against GTSAM, and by finite differences."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from roamcal import geometry as geo

RNG = np.random.default_rng(7)


def random_rpy(n: int) -> np.ndarray:
    """Return n roll/pitch/yaw triples, pitch kept away from ±90°."""
    return np.column_stack([RNG.uniform(-np.pi, np.pi, n), RNG.uniform(-1.4, 1.4, n),
                            RNG.uniform(-np.pi, np.pi, n)])


def test_rpy_matches_gtsam_and_round_trips() -> None:
    rpy = random_rpy(50)
    rot = geo.rpy_to_matrix(rpy)
    for k in range(len(rpy)):
        np.testing.assert_allclose(rot[k], gtsam.Rot3.RzRyRx(*rpy[k]).matrix(), atol=1e-12)
    np.testing.assert_allclose(geo.matrix_to_rpy(rot), rpy, atol=1e-10)
    np.testing.assert_allclose(geo.rpy_to_matrix(tuple(rpy[0])), rot[0])


@pytest.mark.parametrize("angle", [0.0, 1e-9, 0.3, np.pi - 1e-7, np.pi])
def test_quaternions_match_gtsam_near_zero_and_half_turn(angle: float) -> None:
    axes = RNG.normal(size=(20, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    rot = geo.so3_exp(axes * angle) if angle < np.pi else np.stack(
        [gtsam.Rot3.AxisAngle(gtsam.Point3(*a), np.pi).matrix() for a in axes])
    q = geo.matrix_to_quat(rot)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(geo.quat_to_matrix(q), rot, atol=1e-9)
    for k in range(len(rot)):
        g = gtsam.Rot3(rot[k]).toQuaternion()
        ref = np.array([g.w(), g.x(), g.y(), g.z()])
        ref *= 1.0 if ref[0] > 0 or (ref[0] == 0 and np.dot(ref, q[k]) > 0) else -1.0
        assert min(np.abs(ref - q[k]).max(), np.abs(ref + q[k]).max()) < 1e-8


def test_quaternion_product_and_rotvec_compose_like_matrices() -> None:
    a, b = RNG.normal(0, 1, (2, 30, 3))
    qa, qb = geo.quat_from_rotvec(a), geo.quat_from_rotvec(b)
    np.testing.assert_allclose(geo.quat_to_matrix(qa), geo.so3_exp(a), atol=1e-12)
    np.testing.assert_allclose(geo.quat_to_matrix(geo.quat_mul(qa, qb)),
                               geo.so3_exp(a) @ geo.so3_exp(b), atol=1e-12)
    np.testing.assert_allclose(geo.quat_to_matrix(geo.rpy_to_quat([0.1, -0.2, 2.5])),
                               geo.rpy_to_matrix([0.1, -0.2, 2.5]), atol=1e-12)


def test_exp_log_and_right_jacobian_by_finite_differences() -> None:
    phi = RNG.normal(0, 0.8, (10, 3))
    np.testing.assert_allclose(geo.so3_log(geo.so3_exp(phi)), phi, atol=1e-10)
    np.testing.assert_allclose(geo.so3_jr(phi) @ geo.so3_jr_inv(phi),
                               np.broadcast_to(np.eye(3), (10, 3, 3)), atol=1e-10)
    h = 1e-6
    for k in range(len(phi)):
        base = geo.so3_exp(phi[k])
        num = np.empty((3, 3))
        for j in range(3):
            d = np.zeros(3)
            d[j] = h
            num[:, j] = geo.so3_log(base.T @ geo.so3_exp(phi[k] + d)) / h
        np.testing.assert_allclose(num, geo.so3_jr(phi[k]), atol=1e-5)
    v = RNG.normal(size=(5, 3))
    np.testing.assert_allclose(geo.vee(geo.hat(v)), v)
    np.testing.assert_allclose(geo.hat(v[0]) @ v[1], np.cross(v[0], v[1]), atol=1e-12)


def test_rotation_between_takes_a_to_b() -> None:
    for a, b in [(np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])),
                 (np.array([1.0, 2.0, 3.0]), np.array([-1.0, -2.0, -3.0])),
                 (np.array([1.0, 0.0, 0.0]), np.array([2.0, 0.0, 0.0]))]:
        r = geo.rotation_between(a, b)
        np.testing.assert_allclose(r @ (a / np.linalg.norm(a)), b / np.linalg.norm(b),
                                   atol=1e-12)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)


def test_enu_round_trip_at_a_datum() -> None:
    datum = (45.47, 9.23, 120.0)
    enu = RNG.normal(0, 500, (40, 3))
    lat, lon, alt = geo.enu_to_geodetic(enu, datum)
    np.testing.assert_allclose(geo.geodetic_to_enu(lat, lon, alt, datum), enu, atol=1e-6)
    # 1 km east is about 1/(111.32 km · cos(lat)) degrees of longitude
    lat1, lon1, _ = geo.enu_to_geodetic(np.array([[1000.0, 0.0, 0.0]]), datum)
    assert lon1[0] - datum[1] == pytest.approx(1000 / (111_320 * np.cos(np.radians(45.47))),
                                               rel=3e-3)
    assert lat1[0] == pytest.approx(datum[0], abs=1e-4)
