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

from dataclasses import dataclass, replace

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
    """Check the IMU mounting against gravity, then guess the keyframe states.

    When gravity showed the configured rotation wrong, its heading about the up axis is
    unknown too (gravity does not fix it): the guess then aligns the whole rotation with the
    vehicle's motion, as for an estimated rotation (a CSV log calibrated without a config
    otherwise ran with the IMU's x axis 26° off the vehicle's: 569 of 591 fixes down-weighted).
    """
    checked = check_mounting(inp)
    if inp.dead_reckoned:  # IMU + wheels only: gyro and odometry dead-reckoned
        from roamcal.vehicle.dead_reckoning import start as dead_reckoned

        return InitialGuess(*dead_reckoned(checked))
    return initial_guess(checked, align=checked is not inp)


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


def screen_fixes(t: np.ndarray, enu: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Return a mask of fixes agreeing with their neighbours (drops jumps, keeps curves).

    Each fix is compared with the median of its neighbours' predictions of it, over about
    ±1.5 s (at least 3 fixes each side), along the median of the central differences around
    it; the threshold widens by the predictions' own spread (a curve makes them miss by
    ½·a·τ², and spreads them as much). Repeated on the fixes kept, so a burst of jumped fixes
    up to about 1.5 s long is peeled from its edges. A running median of the positions (used
    before) is biased on every curve: it dropped 124 good fixes of 1491 in the turns of a 300 s
    simulated drive, whose chords then put the start 14 m off.
    """
    keep = np.ones(len(t), bool)
    for _ in range(4):
        idx = np.flatnonzero(keep)
        bad = idx[~_agree(t[idx], enu[idx], sigma[idx])]
        if not len(bad):
            break
        keep[bad] = False
    return keep


def _agree(t: np.ndarray, enu: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Return which fixes agree with their neighbours' predictions (:func:`screen_fixes`)."""
    n = len(t)
    if n < 7:
        return np.ones(n, bool)
    rate = (n - 1) / max(float(t[-1] - t[0]), 1e-9)
    h = min(max(3, round(1.5 * rate)), (n - 1) // 2)
    idx = np.arange(n)
    off = np.arange(1, h + 1)
    lo = np.clip(idx[:, None] - off[None, :], 0, n - 1)
    hi = np.clip(idx[:, None] + off[None, :], 0, n - 1)
    span = np.maximum(t[hi] - t[lo], 1e-6)[:, :, None]
    # velocity at each fix: the median of the central differences around it (unbiased under
    # constant acceleration; a jumped fix spoils one pair per offset at most)
    v = np.median((enu[hi] - enu[lo]) / span, axis=1)
    j = np.concatenate([lo, hi], axis=1)
    pred = enu[j] - v[:, None, :] * (t[j] - t[:, None])[:, :, None]
    centre = np.median(pred, axis=1)
    dev = np.linalg.norm(enu - centre, axis=1)
    spread = np.median(np.linalg.norm(pred - centre[:, None, :], axis=2), axis=1)
    return dev < np.maximum(np.maximum(5.0, 10.0 * np.linalg.norm(sigma, axis=1)), 4.0 * spread)


def initial_guess(inp: Inputs, *, align: bool = False) -> InitialGuess:
    """Return the initial keyframe states (SolveError when the log shows no motion).

    ``align``: align the IMU rotation with the motion even when it is not estimated.
    """
    t_key = inp.t_key
    n = len(t_key)
    im = inp.imu
    dt_med = float(np.median(np.diff(t_key)))
    rate = 1.0 / dt_med
    # antenna (or pose) positions at the keyframes
    if inp.gnss:
        g = inp.gnss[0]
        ok = screen_fixes(g.t_s, g.enu, g.sigma)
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
            f"driving with turns; for a hand-held IMU (not carried by a moving vehicle) leave "
            f"the GNSS out of the config to calibrate it attitude-only")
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
    # spans without fixes give a chord, whose course is no heading: they do not vote
    in_gap = np.zeros(n, bool)
    for t_a, t_b in fix_gaps(t_fix, float(t_key[0]), float(t_key[-1])):
        in_gap |= (t_key > t_a) & (t_key < t_b)
    wgt = np.where(moving & ~in_gap, hspeed ** 2, 0.0)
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
    if "rotation_rpy" in im.estimate or align:
        rot_geo = geo.rpy_to_matrix(np.column_stack([np.zeros(n), pitch_geo, yaw]))
        inp = _align_mounting(inp, rot_geo, vel, gyro_bias, accel_bias, moving)
        im = inp.imu
        w_b = (im.gyro - gyro_bias) @ im.r_bs.T
    # roll/pitch from gravity: accel averaged ±0.5 s, minus the motion's acceleration
    f_b = imu_model.box_mean(im.t_s, (im.accel - accel_bias) @ im.r_bs.T, t_key, 0.5)
    wz = imu_model.box_mean(im.t_s, w_b[:, 2:3], t_key, 0.5)[:, 0]
    along = savgol_filter(hspeed * sign, w, 2, deriv=1, delta=dt_med, mode="interp")
    gb = f_b - np.column_stack([along, hspeed * sign * wz, np.zeros(n)])
    roll = np.arctan2(gb[:, 1], gb[:, 2])
    pitch = np.arctan2(-gb[:, 0], np.hypot(gb[:, 1], gb[:, 2]))
    rot = geo.rpy_to_matrix(np.column_stack([roll, pitch, yaw]))
    pos = ant_s - np.einsum("nij,j->ni", rot, lever)
    rot, pos, vel = dead_reckon_gaps(inp, rot, pos, vel, t_fix, p_fix, lever, gyro_bias,
                                     accel_bias)
    if inp.gnss:
        rot, pos, vel = smooth_gaps(inp, rot, pos, vel, t_fix, gyro_bias, accel_bias)
    return InitialGuess(inp, rot, pos, vel, gyro_bias, accel_bias)


#: Seconds of fixes on each side of a gap that its smoothing problem includes.
SMOOTH_SIDE_S = 10.0


def smooth_gaps(inp: Inputs, rot: np.ndarray, pos: np.ndarray, vel: np.ndarray,
                t_fix: np.ndarray, gyro_bias: np.ndarray, accel_bias: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return the keyframe states with each span without fixes solved as a small problem.

    The dead-reckoned start of a span drifts with the attitude the gravity guess gives at its
    edge (1° of pitch is 0.17 m/s² of acceleration: tens of metres over 30 s), so each span
    and :data:`SMOOTH_SIDE_S` of screened fixes on each side is solved on its own: the IMU's
    preintegrated factors, the fixes without a robust kernel, the biases free, everything
    else held at its configured value. That pulls the span to the fixes on both sides (one
    side at the log's ends). A span whose small problem fails keeps its dead-reckoned start.
    """
    from roamcal.errors import SolveError
    from roamcal.vehicle.graph import build, poses_of
    from roamcal.vehicle.lm import levenberg_marquardt

    t_key = inp.t_key
    gaps = fix_gaps(t_fix, float(t_key[0]), float(t_key[-1]))
    rot, pos, vel = rot.copy(), pos.copy(), vel.copy()
    im = inp.imu
    for t_a, t_b in gaps:
        k0 = int(np.searchsorted(t_key, t_a - SMOOTH_SIDE_S))
        k1 = int(np.searchsorted(t_key, t_b + SMOOTH_SIDE_S, side="right")) - 1
        if k1 - k0 < 3:
            continue
        lo, hi = float(t_key[k0]), float(t_key[k1])
        si = np.flatnonzero((im.t_s >= lo) & (im.t_s <= hi))
        si = np.arange(max(0, si[0] - 1), min(len(im.t_s), si[-1] + 2)) if len(si) else si
        if len(si) < 2:
            continue
        sub_imu = replace(im, t_s=im.t_s[si], gyro=im.gyro[si], accel=im.accel[si],
                          gyro_rate=None if im.gyro_rate is None else im.gyro_rate[si],
                          estimate=tuple(e for e in im.estimate if e != "rotation_rpy"))
        fixes = []
        for g in inp.gnss:
            m = (g.t_s >= lo) & (g.t_s <= hi) & np.isin(g.t_s, t_fix)
            if np.count_nonzero(m) >= 3:
                fixes.append(replace(g, t_s=g.t_s[m], enu=g.enu[m], sigma=g.sigma[m],
                                     robust="none", estimate=False, estimate_offset=False))
        if not fixes:
            continue
        sub = replace(inp, t_key=t_key[k0:k1 + 1], imu=sub_imu, gnss=tuple(fixes), poses=(),
                      readings=())
        sl = slice(k0, k1 + 1)
        try:
            vg = build(sub, rot[sl], pos[sl], vel[sl], gyro_bias=gyro_bias,
                       accel_bias=accel_bias)
            res = levenberg_marquardt(vg, 20, 1e-6)
        except (RuntimeError, SolveError):
            continue
        r_new, p_new = poses_of(res.values)
        rot[sl], pos[sl] = r_new, p_new
        vel[sl] = gtsam_vectors(res.values, "v")
    return rot, pos, vel


def gtsam_vectors(values: object, prefix: str) -> np.ndarray:
    """Return the Vector values of one symbol character, in index order."""
    import gtsam

    return gtsam.utilities.extractVectors(values, prefix)


#: A span without fixes longer than this (and than 3 fix periods) is dead-reckoned, s.
GAP_S = 1.0
#: Dead reckoning starts this far inside the fixes (at most 5 fixes), s.
EDGE_S = 2.0


def fix_gaps(t_fix: np.ndarray, t_start: float, t_end: float) -> list[tuple[float, float]]:
    """Return the spans without fixes: (t_start, first fix), interior gaps, (last fix, t_end).

    An interior gap counts when longer than :data:`GAP_S` and three median fix periods; the
    log's ends count when longer than half a fix period.
    """
    if len(t_fix) < 2:
        return []
    d = np.diff(t_fix)
    period = float(np.median(d))
    out = []
    if t_fix[0] - t_start > 0.5 * period:
        out.append((t_start, float(t_fix[0])))
    for i in np.flatnonzero(d > max(GAP_S, 3.0 * period)):
        out.append((float(t_fix[i]), float(t_fix[i + 1])))
    if t_end - t_fix[-1] > 0.5 * period:
        out.append((float(t_fix[-1]), t_end))
    return out


def _near(t_fix: np.ndarray, at: float, side: int, count: int = 5) -> float:
    """Return the time of the ``count``-th fix after (side 1) or before (−1) ``at``."""
    i = int(np.searchsorted(t_fix, at))
    j = min(len(t_fix) - 1, i + count) if side > 0 else max(0, i - count)
    return float(t_fix[j])


def dead_reckon_gaps(inp: Inputs, rot: np.ndarray, pos: np.ndarray, vel: np.ndarray,
                     t_fix: np.ndarray, p_fix: np.ndarray, lever: np.ndarray,
                     gyro_bias: np.ndarray, accel_bias: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return the keyframe states with every span without fixes dead-reckoned by the IMU.

    Inside a span the fixes give only a chord (50 m off the truth in a 30 s outage of a
    simulated drive), and the roll/pitch from gravity absorb the unknown acceleration. So the
    attitude follows the gyro from the edge before, the velocity and position the
    accelerometer (the readings moved to the base origin, gravity removed). An interior gap
    is then pulled to the fixes on both sides: the attitude's mismatch at the far edge is
    spread linearly along the gap, and a constant velocity and acceleration correction
    (δv₀ + δa·τ, the shape of a bias's drift) makes the end position and velocity match. The
    log's ends (a sensor starting late or stopping early) are dead-reckoned from their one
    edge, backwards for the start.
    """
    im = inp.imu
    t_key = inp.t_key
    gaps = fix_gaps(t_fix, float(t_key[0]), float(t_key[-1]))
    if not gaps or len(im.t_s) < 2:
        return rot, pos, vel
    rot, pos, vel = rot.copy(), pos.copy(), vel.copy()
    w_b = (im.gyro - gyro_bias) @ im.r_bs.T
    f_b = (imu_model.base_origin_force(im, gyro_bias) - accel_bias) @ im.r_bs.T
    q = geo.integrate_gyro(im.t_s, w_b, np.zeros(3), t_key)
    r_int = geo.quat_to_matrix(q)  # body attitude relative to the first sample, at keyframes
    q_imu = geo.integrate_gyro(im.t_s, w_b, np.zeros(3), im.t_s)
    r_imu = geo.quat_to_matrix(q_imu)
    g_up = np.array([0.0, 0.0, G0])
    for t_a, t_b in gaps:
        head = t_a <= t_key[0] and t_b < t_key[-1]
        tail = t_b >= t_key[-1] and not head
        # anchors EDGE_S inside the fixes: the smoothed velocity and the gravity attitude at
        # the gap's very edge see the chord across it
        anchor = min(t_b + EDGE_S, _near(t_fix, t_b, 1)) if head else max(
            t_a - EDGE_S, _near(t_fix, t_a, -1))
        ka = int(np.argmin(np.abs(t_key - anchor)))
        inside = np.flatnonzero((t_key > t_a) & (t_key < t_b)) if not (head or tail) else (
            np.flatnonzero(t_key < t_b) if head else np.flatnonzero(t_key > t_a))
        if not len(inside):
            continue
        lo, hi = min(t_a, t_key[ka]), max(t_b, t_key[ka])
        si = np.flatnonzero((im.t_s >= lo - 0.05) & (im.t_s <= hi + 0.05))
        if len(si) < 2:
            continue
        # attitude: the keyframe's, carried by the gyro; anchored at keyframe ka
        r_anchor = rot[ka] @ r_int[ka].T
        r_s = r_anchor @ r_imu[si]
        r_k = r_anchor @ r_int[inside]
        kb = int(np.argmin(np.abs(t_key - min(t_b + EDGE_S, _near(t_fix, t_b, 1)))))
        if not (head or tail):
            miss = geo.so3_log((r_anchor @ r_int[kb]).T @ rot[kb])
            s_s = np.clip((im.t_s[si] - t_a) / (t_b - t_a), 0.0, 1.0)
            s_k = (t_key[inside] - t_a) / (t_b - t_a)
            r_s = r_s @ geo.so3_exp(s_s[:, None] * miss)
            r_k = r_k @ geo.so3_exp(s_k[:, None] * miss)
        acc = np.einsum("nij,nj->ni", r_s, f_b[si]) - g_up
        ts = im.t_s[si]
        t_anchor = float(t_key[ka])
        v_anchor = vel[ka]
        v_s = _integral(ts, acc, t_anchor) + v_anchor
        p_s = _integral(ts, v_s, t_anchor) + pos[ka]
        tk = t_key[inside]
        v_k = np.column_stack([np.interp(tk, ts, v_s[:, i]) for i in range(3)])
        p_k = np.column_stack([np.interp(tk, ts, p_s[:, i]) for i in range(3)])
        if not (head or tail):
            span = float(t_key[kb] - t_anchor)
            p_end = np.array([np.interp(t_key[kb], ts, p_s[:, i]) for i in range(3)])
            v_end = np.array([np.interp(t_key[kb], ts, v_s[:, i]) for i in range(3)])
            p_err, v_err = p_end - pos[kb], v_end - vel[kb]
            da = 2.0 * (v_err * span - p_err) / span ** 2
            dv0 = v_err - da * span
            tau = (tk - t_anchor)[:, None]
            p_k = p_k - dv0 * tau - 0.5 * da * tau ** 2
            v_k = v_k - dv0 - da * tau
        rot[inside], pos[inside], vel[inside] = r_k, p_k, v_k
    return rot, pos, vel


def _integral(t: np.ndarray, x: np.ndarray, t0: float) -> np.ndarray:
    """Return ∫ from t0 to each t of x (trapezoid on the samples; t0 within or near them)."""
    from scipy.integrate import cumulative_trapezoid

    c = cumulative_trapezoid(x, t, axis=0, initial=0.0)
    at0 = np.array([np.interp(t0, t, c[:, i]) for i in range(x.shape[1])])
    return c - at0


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
    w_s = imu_model.box_mean(im.t_s, im.gyro - gyro_bias, mid, float(np.median(half)))
    f_s = imu_model.box_mean(im.t_s, im.accel - accel_bias, mid, float(np.median(half)))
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
    if "rotation_rpy" in im.estimate:
        how = "estimated before the solve"
        what = "the graph's starting value"
    else:
        how = "found"
        what = "held in the solve (add rotation_rpy to estimate: to refine it)"
    return inp.with_imu_rotation(r, (
        f"IMU {im.name}: rotation_rpy {how} by aligning the IMU's rates and specific force "
        f"with the vehicle's motion from the fixes (Wahba), {what}: {after} deg (was "
        f"{before} deg)"))
