"""Initial guess for the vehicle graph, built from the log alone (no hand tuning).

Positions come from the position fixes (outliers screened, smoothed), velocities from their
smoothed derivative, heading from the GNSS course blended with the integrated gyro (so stops and
reversing do not break it), roll/pitch from the accelerometer's gravity direction. Before that
the IMU's configured mounting rotation is checked against gravity, and, when ``rotation_rpy`` is
estimated, aligned with the vehicle's motion (Wahba's problem on rates and specific force).
Both choose the IMU rotation the graph starts from (:func:`start` returns the inputs carrying
it); an estimated rotation is then a graph node whose prior is centred on it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import savgol_filter

from roamcal import geometry as geo
from roamcal.errors import SolveError
from roamcal.models import SENSORS
from roamcal.models import imu as imu_model
from roamcal.units import G0
from roamcal.vehicle.inputs import Inputs

MOVING_MPS = 0.4


@dataclass(frozen=True)
class InitialGuess:
    """Keyframe states: rotations (N,3,3), positions, world velocities; initial biases.

    ``inputs`` are the inputs the guess was made with: the IMU rotation chosen (configured,
    gravity-corrected or aligned).
    """

    inputs: Inputs
    rot: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    gyro_bias: np.ndarray
    accel_bias: np.ndarray


def start(inp: Inputs) -> InitialGuess:
    """Check the IMU mounting against gravity, then guess the keyframe states."""
    return initial_guess(check_mounting(inp))


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Return the angle between two vectors in degrees."""
    c = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def check_mounting(inp: Inputs) -> Inputs:
    """Return the inputs with a gravity-consistent IMU rotation when it points > 20° off.

    At rest the specific force is +g along the base frame's up axis, so R_bs·f must point up.
    """
    im = inp.imu
    f_s = imu_model.mean_specific_force(im.t_s, im.accel, im.gyro)
    f_b = im.r_bs @ f_s
    up = np.array([0.0, 0.0, 1.0])
    ang = _angle_deg(f_b, up)
    if ang <= 20.0:
        return inp
    fix = geo.rotation_between(f_b, up) @ im.r_bs
    old = np.degrees(geo.matrix_to_rpy(im.r_bs)).round(1).tolist()
    new = geo.matrix_to_rpy(fix)
    hint = "" if "rotation_rpy" in im.estimate else " (add rotation_rpy to estimate: to refine it)"
    return inp.with_imu_rotation(fix, (
        f"IMU {im.name}: the configured rotation_rpy {old} deg puts gravity {ang:.0f} deg from "
        f"up (mean specific force {np.round(f_s, 2).tolist()} m/s^2 in the sensor frame); using "
        f"the gravity-consistent rotation {np.degrees(new).round(1).tolist()} deg instead{hint}"))


def _window(n: int, rate_pts: float, seconds: float) -> int:
    """Return an odd Savitzky–Golay window of about ``seconds`` (at least 5, at most n)."""
    w = max(5, round(seconds * rate_pts) | 1)
    return w if w <= n else (n if n % 2 else n - 1)


def _screen_fixes(t: np.ndarray, enu: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Return a mask of fixes agreeing with their neighbours' median (drops jumps)."""
    n = len(t)
    if n < 7:
        return np.ones(n, bool)
    from scipy.ndimage import median_filter

    rate = (n - 1) / max(float(t[-1] - t[0]), 1e-9)
    size = max(7, int(10.0 * rate) | 1)  # 10 s: a jump lasting up to ~5 s is screened out
    med = median_filter(enu, size=(size, 1), mode="nearest")
    dev = np.linalg.norm(enu - med, axis=1)
    return dev < np.maximum(5.0, 10.0 * np.linalg.norm(sigma, axis=1))


def _box_mean(t: np.ndarray, x: np.ndarray, centres: np.ndarray, half: float) -> np.ndarray:
    """Return the mean of samples x within ±half seconds of each centre."""
    c = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)])
    lo = np.searchsorted(t, centres - half)
    hi = np.searchsorted(t, centres + half)
    cnt = np.maximum(hi - lo, 1)[:, None]
    return (c[hi] - c[lo]) / cnt


def initial_guess(inp: Inputs) -> InitialGuess:
    """Return the initial keyframe states (SolveError when the log shows no motion)."""
    t_key = inp.t_key
    n = len(t_key)
    im = inp.imu
    dt_med = float(np.median(np.diff(t_key)))
    rate = 1.0 / dt_med
    # antenna (or pose) positions at the keyframes
    if inp.gnss:
        g = inp.gnss[0]
        ok = _screen_fixes(g.t_s, g.enu, g.sigma)
        t_fix, p_fix, lever = g.t_s[ok], g.enu[ok], g.lever_arm
    else:
        p = inp.poses[0]
        t_fix, p_fix, lever = p.t_s, p.values[:, :3], np.asarray(p.config.position, float)
    ant = np.column_stack([np.interp(t_key, t_fix, p_fix[:, i]) for i in range(3)])
    w = _window(n, rate, 2.0)
    ant_s = savgol_filter(ant, w, 2, axis=0, mode="interp")
    vel = savgol_filter(ant, w, 2, deriv=1, delta=dt_med, axis=0, mode="interp")
    span = np.ptp(ant_s[:, :2], axis=0)
    hspeed = np.hypot(vel[:, 0], vel[:, 1])
    moving = hspeed > MOVING_MPS
    if np.hypot(*span) < 2.0 or np.count_nonzero(moving) < max(10, 0.02 * n):
        raise SolveError(
            f"the vehicle barely moves in this log (position spread {np.hypot(*span):.1f} m, "
            f"{np.count_nonzero(moving)} keyframes above {MOVING_MPS} m/s): calibration needs "
            f"driving with turns; for a hand-held IMU use the attitude-only mode")
    # still start: gyro bias guess
    gyro_bias, accel_bias = im.gyro_bias.copy(), im.accel_bias.copy()
    if "gyro_bias" in im.estimate:
        still = _still_start(im.t_s, im.gyro, im.accel)
        if still is not None:
            gyro_bias = im.gyro[still].mean(axis=0)
    # heading: gyro-integrated yaw, offset to the GNSS course where moving
    w_b = (im.gyro - gyro_bias) @ im.r_bs.T
    dts = np.diff(im.t_s, append=im.t_s[-1])
    yaw_g_imu = np.cumsum(w_b[:, 2] * dts)
    yaw_g = np.interp(t_key, im.t_s, yaw_g_imu)
    course = np.arctan2(vel[:, 1], vel[:, 0])
    sign = _reverse_sign(inp, t_key)
    course = np.where(sign < 0, course + np.pi, course)
    # the offset course − yaw_g drifts slowly (gyro bias): average it as a unit phasor, weighted
    # by speed² (the course is noisy when slow), so neither noise nor wrapping can flip it
    wgt = np.where(moving, hspeed ** 2, 0.0)
    ph = wgt * np.exp(1j * (course - yaw_g))
    win = _window(n, rate, 10.0)
    kern = np.ones(win)
    num = np.convolve(ph, kern, mode="same")
    den = np.convolve(wgt, kern, mode="same")
    have = den > 1e-9
    d_all = np.angle(num)
    d_all = np.interp(t_key, t_key[have], np.unwrap(d_all[have]))
    yaw = yaw_g + d_all
    # pitch from the climb rate (no side slip), roll 0: the vehicle's own geometry. The climb
    # rate of noisy fixes is smoothed over 10 s and used only where it pins the pitch to 2°;
    # elsewhere the vehicle is taken as level (GNSS vertical noise would otherwise dominate).
    w10 = _window(n, rate, 10.0)
    vz = savgol_filter(ant[:, 2], w10, 2, deriv=1, delta=dt_med, mode="interp")
    sig_u = float(np.median(inp.gnss[0].sigma[:, 2])) if inp.gnss else 0.1
    fix_rate = len(t_fix) / max(float(t_fix[-1] - t_fix[0]), 1e-9)
    n_fix = max(w10 * dt_med * fix_rate, 3.0)
    sig_vz = sig_u * np.sqrt(12.0 / n_fix) / (w10 * dt_med)
    spd = np.maximum(hspeed, 1e-3)
    good = moving & (sig_vz / spd < np.radians(2.0))
    pitch_geo = np.where(good, -np.arctan2(vz, spd), 0.0)
    if "rotation_rpy" in im.estimate:
        rot_geo = geo.rpy_to_matrix(np.column_stack([np.zeros(n), pitch_geo, yaw]))
        inp = _align_mounting(inp, rot_geo, vel, gyro_bias, accel_bias, moving)
        im = inp.imu
        w_b = (im.gyro - gyro_bias) @ im.r_bs.T
    # roll/pitch from gravity: accel averaged ±0.5 s, minus the motion's acceleration
    f_b = _box_mean(im.t_s, (im.accel - accel_bias) @ im.r_bs.T, t_key, 0.5)
    wz = _box_mean(im.t_s, w_b[:, 2:3], t_key, 0.5)[:, 0]
    along = savgol_filter(hspeed * sign, w, 2, deriv=1, delta=dt_med, mode="interp")
    gb = f_b - np.column_stack([along, hspeed * sign * wz, np.zeros(n)])
    roll = np.arctan2(gb[:, 1], gb[:, 2])
    pitch = np.arctan2(-gb[:, 0], np.hypot(gb[:, 1], gb[:, 2]))
    rot = geo.rpy_to_matrix(np.column_stack([roll, pitch, yaw]))
    pos = ant_s - rot @ lever
    return InitialGuess(inp, rot, pos, vel, gyro_bias, accel_bias)


def _still_start(t: np.ndarray, gyro: np.ndarray, accel: np.ndarray) -> np.ndarray | None:
    """Return the mask of the still samples at the start (None when shorter than 1 s)."""
    moving = (np.linalg.norm(gyro - np.median(gyro[: max(10, len(gyro) // 100)], axis=0), axis=1)
              > 0.02)
    acc_dev = np.abs(np.linalg.norm(accel, axis=1) - np.median(np.linalg.norm(accel[:50], axis=1)))
    moving |= acc_dev > 0.3
    first = int(np.argmax(moving)) if moving.any() else len(t)
    if first < 2 or t[first - 1] - t[0] < 1.0:
        return None
    end = max(1, int(first * 0.9))
    mask = np.zeros(len(t), bool)
    mask[:end] = True
    return mask


def _reverse_sign(inp: Inputs, t_key: np.ndarray) -> np.ndarray:
    """Return +1/−1 per keyframe: −1 where an odometer says the vehicle reverses."""
    for src in inp.twist:
        kind = SENSORS[src.config.kind]
        th = np.array([float(src.config.param(p)) for p in kind.SPEC.param_names])
        v = kind.reverse_speed(kind.readings(src.data), th)
        t = (src.data.t_ns - inp.t0_ns).astype(np.float64) * 1e-9
        ok = np.isfinite(v)
        if np.count_nonzero(ok) > 2:
            return np.where(np.interp(t_key, t[ok], v[ok]) < -0.3, -1.0, 1.0)
    return np.ones(len(t_key))


def _align_mounting(inp: Inputs, rot: np.ndarray, vel: np.ndarray, gyro_bias: np.ndarray,
                    accel_bias: np.ndarray, moving: np.ndarray) -> Inputs:
    """Estimate the IMU rotation R_bs by Wahba's problem; return the inputs with it.

    Pairs: the gyro rate against the rate of the geometric attitude (yaw from the course,
    pitch from the climb, roll 0), and the specific force against Rᵀ(a + g) from the fixes'
    velocity, both averaged per keyframe interval. The graph starts its mounting node there.
    """
    im = inp.imu
    t_key = inp.t_key
    dt = np.diff(t_key)
    mid = 0.5 * (t_key[:-1] + t_key[1:])
    w_geo = geo.so3_log(np.swapaxes(rot[:-1], 1, 2) @ rot[1:]) / dt[:, None]
    acc_w = np.diff(vel, axis=0) / dt[:, None] + np.array([0.0, 0.0, G0])
    f_geo = np.einsum("nji,nj->ni", 0.5 * (rot[:-1] + rot[1:]), acc_w)
    half = 0.5 * dt
    w_s = _box_mean(im.t_s, im.gyro - gyro_bias, mid, float(np.median(half)))
    f_s = _box_mean(im.t_s, im.accel - accel_bias, mid, float(np.median(half)))
    mv = moving[:-1] & moving[1:]
    from scipy.signal import medfilt

    sm = max(3, round(1.0 / float(np.median(dt))) | 1)
    f_geo = medfilt(f_geo, (sm, 1))
    w_geo = medfilt(w_geo, (sm, 1))
    xs = np.vstack([f_s[mv] / 0.5, w_s[mv] / 0.02])
    xb = np.vstack([f_geo[mv] / 0.5, w_geo[mv] / 0.02])
    h = xs.T @ xb
    u, _, vt = np.linalg.svd(h)
    dfix = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
    r = vt.T @ dfix @ u.T
    before = np.degrees(geo.matrix_to_rpy(im.r_bs)).round(1).tolist()
    after = np.degrees(geo.matrix_to_rpy(r)).round(2).tolist()
    return inp.with_imu_rotation(r, (
        f"IMU {im.name}: rotation_rpy estimated before the solve by aligning the IMU's rates "
        f"and specific force with the vehicle's motion from the fixes (Wahba), the graph's "
        f"starting value: {after} deg (was {before} deg)"))
