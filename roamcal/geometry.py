"""Rotations in one place: SO(3) maps and Jacobians, roll/pitch/yaw, quaternions, ENU.

Every function is batched over leading axes. Conventions (the README's): ``rotation_rpy`` is
roll, pitch, yaw about fixed x, y, z, R = Rz(yaw)·Ry(pitch)·Rx(roll) (GTSAM's Rot3.RzRyRx);
quaternions are Hamilton, scalar first (w, x, y, z); the world frame is ENU at a datum
(lat, lon, alt in degrees and metres, WGS-84, through pymap3d).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import pymap3d

# ----------------------------------------------------------------------------- SO(3)


def hat(v: np.ndarray) -> np.ndarray:
    """Return the skew matrices [v]× of vectors (..., 3) as (..., 3, 3)."""
    out = np.zeros((*v.shape[:-1], 3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Return Exp(φ) for rotation vectors (..., 3) (Rodrigues, stable near zero)."""
    th2 = np.sum(phi * phi, axis=-1)[..., None, None]
    th = np.sqrt(th2)
    small = th2 < 1e-12
    safe = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    k = hat(phi)
    return np.eye(3) + a * k + b * (k @ k)


def so3_log(rot: np.ndarray) -> np.ndarray:
    """Return Log(R) as rotation vectors (..., 3) for rotations (..., 3, 3) with angle < π."""
    tr = np.clip((np.trace(rot, axis1=-2, axis2=-1) - 1.0) * 0.5, -1.0, 1.0)
    th = np.arccos(tr)
    w = np.stack([rot[..., 2, 1] - rot[..., 1, 2], rot[..., 0, 2] - rot[..., 2, 0],
                  rot[..., 1, 0] - rot[..., 0, 1]], axis=-1)
    small = th < 1e-6
    s = np.where(small, 1.0, np.sin(np.where(small, 1.0, th)))
    f = np.where(small, 0.5 + th * th / 12.0, th / (2.0 * s))
    return w * f[..., None]


def so3_jr(phi: np.ndarray) -> np.ndarray:
    """Return the right Jacobian Jr(φ) of SO(3), batched."""
    th2 = np.sum(phi * phi, axis=-1)[..., None, None]
    th = np.sqrt(th2)
    small = th2 < 1e-10
    safe = np.where(small, 1.0, th)
    a = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    b = np.where(small, 1.0 / 6.0 - th2 / 120.0, (safe - np.sin(safe)) / (safe ** 3))
    k = hat(phi)
    return np.eye(3) - a * k + b * (k @ k)


def so3_jr_inv(phi: np.ndarray) -> np.ndarray:
    """Return the inverse right Jacobian Jr⁻¹(φ) of SO(3), batched."""
    th2 = np.sum(phi * phi, axis=-1)[..., None, None]
    th = np.sqrt(th2)
    small = th2 < 1e-10
    safe = np.where(small, 1.0, th)
    c = np.where(small, 1.0 / 12.0 + th2 / 720.0,
                 1.0 / (safe * safe) - (1.0 + np.cos(safe)) / (2.0 * safe * np.sin(safe)))
    k = hat(phi)
    return np.eye(3) + 0.5 * k + c * (k @ k)


def vee(m: np.ndarray) -> np.ndarray:
    """Return the vector of the skew-symmetric part of matrices (..., 3, 3): vee((M − Mᵀ)/2)."""
    return 0.5 * np.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                           m[..., 1, 0] - m[..., 0, 1]], axis=-1)


# ----------------------------------------------------------------------------- roll, pitch, yaw


def rpy_to_matrix(rpy: Sequence[float] | np.ndarray) -> np.ndarray:
    """Return R = Rz(yaw)·Ry(pitch)·Rx(roll) for (..., 3) roll/pitch/yaw (GTSAM's Rot3.RzRyRx)."""
    rpy = np.asarray(rpy, dtype=float)
    r, p, y = rpy[..., 0], rpy[..., 1], rpy[..., 2]
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    out = np.empty((*rpy.shape[:-1], 3, 3))
    out[..., 0, 0], out[..., 1, 0], out[..., 2, 0] = cy * cp, sy * cp, -sp
    out[..., 0, 1] = cy * sp * sr - sy * cr
    out[..., 0, 2] = cy * sp * cr + sy * sr
    out[..., 1, 1] = sy * sp * sr + cy * cr
    out[..., 1, 2] = sy * sp * cr - cy * sr
    out[..., 2, 1], out[..., 2, 2] = cp * sr, cp * cr
    return out


def matrix_to_rpy(rot: np.ndarray) -> np.ndarray:
    """Return roll/pitch/yaw (..., 3) of rotations (..., 3, 3): inverse of :func:`rpy_to_matrix`."""
    roll = np.arctan2(rot[..., 2, 1], rot[..., 2, 2])
    pitch = np.arcsin(np.clip(-rot[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(rot[..., 1, 0], rot[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)


def rpy_jacobian(rot: np.ndarray) -> np.ndarray:
    """Return d rpy / dξ (..., 3, 3) of R·Exp(ξ) at ξ = 0 (ξ in R's own frame, as GTSAM's Rot3).

    The inverse of the body-rate relation ω = E(roll, pitch)·d(rpy)/dt of R = Rz·Ry·Rx; it is
    singular at pitch ±90°.
    """
    r, p, _ = np.moveaxis(matrix_to_rpy(rot), -1, 0)
    cr, sr, cp, tp = np.cos(r), np.sin(r), np.cos(p), np.tan(p)
    out = np.zeros((*np.shape(r), 3, 3))
    out[..., 0, 0] = 1.0
    out[..., 0, 1], out[..., 0, 2] = sr * tp, cr * tp
    out[..., 1, 1], out[..., 1, 2] = cr, -sr
    out[..., 2, 1], out[..., 2, 2] = sr / cp, cr / cp
    return out


# ----------------------------------------------------------------------------- quaternions


def matrix_to_quat(rot: np.ndarray) -> np.ndarray:
    """Convert rotation matrices (n, 3, 3) to Hamilton quaternions (n, 4) [w, x, y, z], w >= 0."""
    m = rot
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    cand = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)
    which = np.argmax(cand, axis=1)
    q = np.empty((len(m), 4))
    for k in range(4):
        sel = which == k
        if not np.any(sel):
            continue
        a = m[sel]
        if k == 0:
            s = 2.0 * np.sqrt(1.0 + tr[sel])
            q[sel] = np.stack([0.25 * s, (a[:, 2, 1] - a[:, 1, 2]) / s,
                               (a[:, 0, 2] - a[:, 2, 0]) / s, (a[:, 1, 0] - a[:, 0, 1]) / s], 1)
        elif k == 1:
            s = 2.0 * np.sqrt(1.0 + a[:, 0, 0] - a[:, 1, 1] - a[:, 2, 2])
            q[sel] = np.stack([(a[:, 2, 1] - a[:, 1, 2]) / s, 0.25 * s,
                               (a[:, 0, 1] + a[:, 1, 0]) / s, (a[:, 0, 2] + a[:, 2, 0]) / s], 1)
        elif k == 2:
            s = 2.0 * np.sqrt(1.0 + a[:, 1, 1] - a[:, 0, 0] - a[:, 2, 2])
            q[sel] = np.stack([(a[:, 0, 2] - a[:, 2, 0]) / s, (a[:, 0, 1] + a[:, 1, 0]) / s,
                               0.25 * s, (a[:, 1, 2] + a[:, 2, 1]) / s], 1)
        else:
            s = 2.0 * np.sqrt(1.0 + a[:, 2, 2] - a[:, 0, 0] - a[:, 1, 1])
            q[sel] = np.stack([(a[:, 1, 0] - a[:, 0, 1]) / s, (a[:, 0, 2] + a[:, 2, 0]) / s,
                               (a[:, 1, 2] + a[:, 2, 1]) / s, 0.25 * s], 1)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of quaternion arrays (..., 4), scalar first."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def quat_from_rotvec(rotvec: np.ndarray) -> np.ndarray:
    """Quaternions of rotation vectors (..., 3)."""
    angle = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    half = 0.5 * angle
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(angle > 1e-12, np.sin(half) / np.where(angle > 0, angle, 1.0), 0.5)
    return np.concatenate([np.cos(half), rotvec * k], axis=-1)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4), scalar first."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def integrate_gyro(t_s: np.ndarray, gyro: np.ndarray, bias: np.ndarray,
                   t_query: np.ndarray) -> np.ndarray:
    """Return quaternions Q(t_query) of the body integrated from the first gyro sample.

    Each sample's rate holds until the next sample (zero-order hold). The running product is a
    log-depth parallel prefix scan, so an hour at 100 Hz takes a few vectorised passes.
    """
    t_s = np.asarray(t_s, float)
    omega = np.asarray(gyro, float) - np.asarray(bias, float)
    dt = np.diff(t_s, append=t_s[-1])
    steps = quat_from_rotvec(omega * dt[:, None])
    # Q_j = step_0 · step_1 ··· step_{j-1}; prefix product (associative, order kept)
    prefix = np.concatenate([np.array([[1.0, 0, 0, 0]]), steps[:-1]], axis=0)
    shift = 1
    n = len(prefix)
    while shift < n:
        prefix[shift:] = quat_mul(prefix[:-shift].copy(), prefix[shift:])
        shift *= 2
    prefix /= np.linalg.norm(prefix, axis=1, keepdims=True)
    j = np.clip(np.searchsorted(t_s, t_query, side="right") - 1, 0, n - 1)
    partial_step = quat_from_rotvec(omega[j] * (np.asarray(t_query, float) - t_s[j])[:, None])
    return quat_mul(prefix[j], partial_step)


def gyro_turns(t_gyro: np.ndarray, rates: np.ndarray, t_from: np.ndarray,
               t_to: np.ndarray) -> np.ndarray:
    """Return the body's rotations (n, 3, 3) from each t_from to its t_to, from the rates.

    One :func:`integrate_gyro` scan serves every pair: R = Q(t_from)⁻¹·Q(t_to).
    """
    n = len(t_from)
    q = integrate_gyro(t_gyro, rates, np.zeros(3), np.concatenate([t_from, t_to]))
    inv = q[:n] * np.array([1.0, -1.0, -1.0, -1.0])
    return quat_to_matrix(quat_mul(inv, q[n:]))


def rpy_to_quat(rpy: Sequence[float] | np.ndarray) -> np.ndarray:
    """Return the quaternion(s) (..., 4), w ≥ 0, of roll/pitch/yaw (..., 3)."""
    rpy = np.asarray(rpy, dtype=float)
    q = matrix_to_quat(rpy_to_matrix(rpy).reshape(-1, 3, 3))
    return q.reshape(*rpy.shape[:-1], 4)


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Return the smallest rotation taking direction a to direction b."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s = np.linalg.norm(axis)
    if s < 1e-9:
        if np.dot(a, b) > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(perp) < 1e-6:
            perp = np.cross(a, [0.0, 1.0, 0.0])
        return so3_exp(np.pi * perp / np.linalg.norm(perp))
    return so3_exp(axis / s * np.arctan2(s, float(np.dot(a, b))))


# ----------------------------------------------------------------------------- ENU


@dataclass(frozen=True)
class Datum:
    """Origin of the local ENU world frame (degrees, degrees, metres above the ellipsoid).

    The config's ``datum:`` (re-exported by roamcal.config); unpacks as (lat, lon, alt).
    """

    lat: float
    lon: float
    alt: float

    def __iter__(self) -> Iterator[float]:
        """Yield lat, lon, alt (so a Datum is accepted where a triple is)."""
        return iter((self.lat, self.lon, self.alt))


def geodetic_to_enu(lat: np.ndarray, lon: np.ndarray, alt: np.ndarray,
                    datum: Sequence[float]) -> np.ndarray:
    """Return (n, 3) ENU metres at ``datum`` (lat, lon, alt) of geodetic points."""
    e, n, u = pymap3d.geodetic2enu(lat, lon, alt, *datum)
    return np.column_stack([e, n, u])


def enu_to_geodetic(enu: np.ndarray, datum: Sequence[float]
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (lat, lon, alt) arrays of (n, 3) ENU points at ``datum`` (lat, lon, alt)."""
    return pymap3d.enu2geodetic(enu[:, 0], enu[:, 1], enu[:, 2], *datum)
