"""Vectorised machinery shared by the Python-side sensor models.

Sensors read at 50–100 Hz must not cost a Python call per sample per iteration, so the
odometry-type and magnetometer models are evaluated for *all* keyframe intervals at once with
numpy: each interval's readings become a few whitened rows over the keys (X_k, X_k+1, C) —
the two poses around them and the one calibration vector. The solver turns each interval's rows
into one GTSAM JacobianFactor (three keys is the most GTSAM's Python wrapper builds directly).

Pose tangent order follows GTSAM's Pose3: [rotation (3), translation in the body frame (3)],
right perturbation R ← R·Exp(θ), p ← p + R·δp.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from roamcal.geometry import hat, so3_exp, so3_jr, so3_jr_inv, so3_log

# ----------------------------------------------------------------------------- rows


@dataclass
class IntervalRows:
    """Whitened linearised rows of one sensor, per keyframe interval.

    ``interval[i]`` is the interval index k (rows touch X_k and X_k+1); ``e`` (n, m) the whitened
    errors; ``jx0``/``jx1`` (n, m, 6) the Jacobians on the two poses; ``jc`` (n, m, nc) on the
    calibration vector (nc may be 0).
    """

    interval: np.ndarray
    e: np.ndarray
    jx0: np.ndarray | None = None
    jx1: np.ndarray | None = None
    jc: np.ndarray | None = None


# ----------------------------------------------------------------------------- twist odometry


@dataclass(frozen=True)
class TwistPieces:
    """Readings cut at keyframe times: piece j lies in interval ``interval[j]``.

    Each reading holds over the time halfway to its neighbours (capped at 1.5 median periods, so
    gaps stay gaps); ``tau`` is the piece length and ``period`` its reading's full hold time.
    ``covered`` tells which intervals the readings cover to at least 90 %. ``dtau`` is each
    piece's dτ/d(dt) when every reading moves to t − dt: −1 for a piece that starts at its
    interval's first keyframe, +1 for one that ends at the next, 0 for both or neither.
    """

    interval: np.ndarray
    reading: np.ndarray
    tau: np.ndarray
    period: np.ndarray
    covered: np.ndarray
    n_intervals: int
    dtau: np.ndarray | None = None
    reading2: np.ndarray | None = None  # linear pieces: the segment's second reading ...
    u: np.ndarray | None = None  # ... the midpoint's fraction between the two ...
    du: np.ndarray | None = None  # ... and du/d(dt)

    def values(self, x: np.ndarray) -> np.ndarray:
        """Return a per-reading series (n, ...) at the pieces: held, or linear in time."""
        if self.reading2 is None or self.u is None:
            return x[self.reading]
        u = self.u.reshape(-1, *([1] * (x.ndim - 1)))
        return (1.0 - u) * x[self.reading] + u * x[self.reading2]

    def value_rate(self, x: np.ndarray) -> np.ndarray:
        """Return d(values)/d(dt) of a per-reading series (0 for held pieces)."""
        if self.reading2 is None or self.du is None:
            return np.zeros(len(self.reading))
        return self.du * (x[self.reading2] - x[self.reading])


#: A reading's hold at the log's ends and beside a gap, in median periods; gaps up to
#: BRIDGE median periods between readings are bridged (a dropped message or two, jitter).
END_HOLD = 0.75
BRIDGE = 2.5


def _covered(k: np.ndarray, tau: np.ndarray, t_key: np.ndarray) -> np.ndarray:
    """Intervals the pieces cover in full (a 10 % hole at 5 m/s was 4 cm of motion missed,
    hundreds of sigmas: an interval cut by the end of the readings or a gap is left out)."""
    cover = np.bincount(k, weights=tau, minlength=len(t_key) - 1)
    return cover >= (1.0 - 1e-9) * np.diff(t_key)


def twist_pieces(t_read: np.ndarray, t_key: np.ndarray) -> TwistPieces:
    """Cut the readings' hold periods at the keyframe times (all in float seconds).

    Each reading holds half-way to its neighbours (at most BRIDGE/2 median periods) and
    END_HOLD median periods beyond the first and last reading and beside a longer gap.
    """
    n_int = len(t_key) - 1
    if len(t_read) == 0 or n_int < 1:
        empty = np.zeros(0, dtype=np.int64)
        return TwistPieces(empty, empty, np.zeros(0), np.zeros(0), np.zeros(n_int, bool), n_int,
                           np.zeros(0))
    dt = np.diff(t_read)
    med = float(np.median(dt)) if len(dt) else 0.0667
    cap = END_HOLD * med
    bridged = dt <= BRIDGE * med
    half = np.where(bridged, dt / 2, cap)
    half_prev = np.concatenate([[cap], half])
    half_next = np.concatenate([half, [cap]])
    lo, hi = t_read - half_prev, t_read + half_next
    edges = np.unique(np.concatenate([lo, hi, t_key]))
    mid = 0.5 * (edges[:-1] + edges[1:])
    tau = np.diff(edges)
    r = np.searchsorted(hi, mid, side="right")  # first reading whose hold ends after mid
    r = np.minimum(r, len(t_read) - 1)
    inside = (lo[r] <= mid) & (mid < hi[r])
    k = np.searchsorted(t_key, mid, side="right") - 1
    keep = inside & (k >= 0) & (k < n_int) & (tau > 0)
    kc = np.clip(k, 0, n_int - 1)
    dtau = ((edges[1:] == t_key[kc + 1]).astype(float)
            - (edges[:-1] == t_key[kc]).astype(float))[keep]
    k, r, tau = k[keep], r[keep], tau[keep]
    period = (hi - lo)[r]
    return TwistPieces(k, r, tau, period, _covered(k, tau, t_key), n_int, dtau)


def linear_pieces(t_read: np.ndarray, t_key: np.ndarray) -> TwistPieces:
    """Cut the readings' linear interpolant at keyframe times (for a time offset).

    Between two readings at most BRIDGE median periods apart the twist is linear in time (a
    piece's value is the interpolant at its midpoint, exact for the midpoint rule); beside a
    longer gap and at the ends a reading holds for END_HOLD median periods, as in
    :func:`twist_pieces`.
    Unlike held readings, the integral over an interval then barely depends on where the
    readings fall against the keyframes, so the cost is smooth in the offset (held readings
    trapped the offset at the offsets where hold edges meet keyframes). ``dtau`` and ``du``
    are the derivatives for every reading moved to t − dt: a piece edge that is a reading time
    or a hold end moves by −1, a keyframe stays; u of a segment piece moves by (dm + 1)/Δ.
    """
    n_int = len(t_key) - 1
    if len(t_read) < 2 or n_int < 1:
        return twist_pieces(t_read, t_key)
    dt = np.diff(t_read)
    cap = END_HOLD * float(np.median(dt))
    seg = dt <= BRIDGE * float(np.median(dt))  # segment r..r+1 is interpolated
    alone_before = np.r_[True, ~seg]  # reading r holds for cap before itself
    alone_after = np.r_[~seg, True]  # ... and after
    edges = np.unique(np.concatenate([t_read, t_read[alone_before] - cap,
                                      t_read[alone_after] + cap, t_key]))
    a, b = edges[:-1], edges[1:]
    mid = 0.5 * (a + b)
    tau = b - a
    r = np.clip(np.searchsorted(t_read, mid, side="right") - 1, 0, len(t_read) - 2)
    in_seg = (t_read[r] <= mid) & (mid < t_read[r + 1]) & seg[r]
    after = (mid >= t_read[r]) & (mid < t_read[r] + cap) & alone_after[r] & ~in_seg
    rr = np.minimum(r + 1, len(t_read) - 1)
    before = ((mid < t_read[rr]) & (mid >= t_read[rr] - cap) & alone_before[rr] & ~in_seg
              & ~after)
    first = (mid < t_read[0]) & (mid >= t_read[0] - cap)
    last = (mid >= t_read[-1]) & (mid < t_read[-1] + cap)
    r1 = np.where(in_seg | after, r, rr)
    r1 = np.where(first, 0, np.where(last, len(t_read) - 1, r1))
    r2 = np.where(in_seg, r + 1, r1)
    inside = in_seg | after | before | first | last
    k = np.searchsorted(t_key, mid, side="right") - 1
    keep = inside & (k >= 0) & (k < n_int) & (tau > 0)
    kc = np.clip(k, 0, n_int - 1)
    d_a = np.where(a == t_key[kc], 0.0, -1.0)
    d_b = np.where(b == t_key[kc + 1], 0.0, -1.0)
    span = np.where(in_seg, t_read[r2] - t_read[r1], 1.0)
    u = np.where(in_seg, (mid - t_read[r1]) / span, 0.0)
    du = np.where(in_seg, (0.5 * (d_a + d_b) + 1.0) / span, 0.0)
    period = np.where(in_seg, span, 2.0 * cap)
    k, r1, r2, tau = k[keep], r1[keep], r2[keep], tau[keep]
    return TwistPieces(k, r1, tau, period[keep], _covered(k, tau, t_key), n_int,
                       (d_b - d_a)[keep], r2, u[keep], du[keep])


def _segment_cumsum(values: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """Return the exclusive cumulative sum of ``values`` restarting at each new group (sorted)."""
    c = np.cumsum(values, axis=0)
    excl = c - values
    starts = np.flatnonzero(np.r_[True, groups[1:] != groups[:-1]])
    base = excl[starts]
    counts = np.diff(np.r_[starts, len(groups)])
    return excl - np.repeat(base, counts, axis=0)


def preintegrate_twist(pieces: TwistPieces, v: np.ndarray, w: np.ndarray, dv: np.ndarray,
                       dw: np.ndarray, *, shift: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Integrate the planar twist (v forward, w yaw rate, per reading) over every interval.

    Returns (delta (n_int, 3) = [x, y, yaw] in the sensor frame at the interval start,
    jac (n_int, 3, p) = d delta / d params), ``dv``/``dw`` being (n_readings, p). With
    ``shift`` jac gets one more column, d delta / d(dt) for readings moved to t − dt (the
    pieces cut at t − dt): Σ_j dτ_j·∂delta/∂τ_j over the pieces at the interval's ends, with
    ∂yaw/∂τ_j = w_j, ∂x/∂τ_j = v_j·cos ψ_j − w_j·(½·v_j·τ_j·sin ψ_j + Σ_{i>j} v_i·τ_i·sin ψ_i)
    and ∂y/∂τ_j = v_j·sin ψ_j + w_j·(½·v_j·τ_j·cos ψ_j + Σ_{i>j} v_i·τ_i·cos ψ_i).
    """
    k, tau = pieces.interval, pieces.tau
    n, p = pieces.n_intervals, dv.shape[1]
    vj, wj, dvj, dwj = pieces.values(v), pieces.values(w), pieces.values(dv), pieces.values(dw)
    if shift:  # the values' own change with dt, as one more parameter column
        dvj = np.hstack([dvj, pieces.value_rate(v)[:, None]])
        dwj = np.hstack([dwj, pieces.value_rate(w)[:, None]])
        p += 1
    turn = wj * tau
    psi = _segment_cumsum(turn, k) + 0.5 * turn
    dpsi = _segment_cumsum(dwj * tau[:, None], k) + 0.5 * dwj * tau[:, None]
    c, s = np.cos(psi), np.sin(psi)
    delta = np.zeros((n, 3))
    delta[:, 0] = np.bincount(k, weights=vj * c * tau, minlength=n)
    delta[:, 1] = np.bincount(k, weights=vj * s * tau, minlength=n)
    delta[:, 2] = np.bincount(k, weights=turn, minlength=n)
    jac = np.zeros((n, 3, p))
    gx = (dvj * c[:, None] - (vj * s)[:, None] * dpsi) * tau[:, None]
    gy = (dvj * s[:, None] + (vj * c)[:, None] * dpsi) * tau[:, None]
    for i in range(p):
        jac[:, 0, i] = np.bincount(k, weights=gx[:, i], minlength=n)
        jac[:, 1, i] = np.bincount(k, weights=gy[:, i], minlength=n)
        jac[:, 2, i] = np.bincount(k, weights=dwj[:, i] * tau, minlength=n)
    if not shift:
        return delta, jac
    assert pieces.dtau is not None  # the pieces' lengths' change with dt
    sx, sy = vj * s * tau, vj * c * tau  # per piece: its y and x steps
    after_x = delta[k, 1] - (_segment_cumsum(sx, k) + sx)  # Σ_{i>j} v_i·τ_i·sin ψ_i
    after_y = delta[k, 0] - (_segment_cumsum(sy, k) + sy)  # Σ_{i>j} v_i·τ_i·cos ψ_i
    g = pieces.dtau
    ex = vj * c - wj * (0.5 * sx + after_x)
    ey = vj * s + wj * (0.5 * sy + after_y)
    jac[:, 0, -1] += np.bincount(k, weights=g * ex, minlength=n)
    jac[:, 1, -1] += np.bincount(k, weights=g * ey, minlength=n)
    jac[:, 2, -1] += np.bincount(k, weights=g * wj, minlength=n)
    return delta, jac


def twist_variance(pieces: TwistPieces, sigma: np.ndarray) -> np.ndarray:
    """Return per-interval variances (n_int, len(sigma)) of integrated white reading noise."""
    wgt = np.bincount(pieces.interval, weights=pieces.tau * pieces.period,
                      minlength=pieces.n_intervals)
    return wgt[:, None] * np.asarray(sigma, dtype=float)[None, :] ** 2


def linear_variance(pieces: TwistPieces, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return per-interval variances of the integrated readings and their d/d(dt), exactly.

    An interval's integral is Σ_i c_i·z_i with c_i the reading's weight in it (Σ τ·(1 − u) and
    Σ τ·u over its pieces), so its variance is Σ_i c_i²·σ². For moved readings this depends on
    where the keyframes cut the segments (unlike :func:`twist_variance`, which stays put inside a
    covered interval): whitening at a fixed variance then lets the cost fall by moving the cut
    to where the noise averages more, which biased the time offset by ~1 ms at 10 Hz
    keyframes. Returns (var (n_int, len(sigma)), dvar/d(dt) likewise).
    """
    n, nr = pieces.n_intervals, int(max(pieces.reading.max(initial=0),
                                        (pieces.reading2 if pieces.reading2 is not None
                                         else pieces.reading).max(initial=0))) + 1
    tau = pieces.tau
    u = pieces.u if pieces.u is not None else np.zeros(len(tau))
    du = pieces.du if pieces.du is not None else np.zeros(len(tau))
    dtau = pieces.dtau if pieces.dtau is not None else np.zeros(len(tau))
    r2 = pieces.reading2 if pieces.reading2 is not None else pieces.reading
    key = np.concatenate([pieces.interval * nr + pieces.reading, pieces.interval * nr + r2])
    wgt = np.concatenate([tau * (1.0 - u), tau * u])
    dwgt = np.concatenate([dtau * (1.0 - u) - tau * du, dtau * u + tau * du])
    uk, inv = np.unique(key, return_inverse=True)
    c = np.bincount(inv, weights=wgt, minlength=len(uk))
    dc = np.bincount(inv, weights=dwgt, minlength=len(uk))
    k = uk // nr
    s2 = np.asarray(sigma, dtype=float)[None, :] ** 2
    var = np.bincount(k, weights=c * c, minlength=n)[:, None] * s2
    dvar = np.bincount(k, weights=2.0 * c * dc, minlength=n)[:, None] * s2
    return var, dvar


def relative_sensor_motion(rot: np.ndarray, pos: np.ndarray, r_bs: np.ndarray,
                           t_bs: np.ndarray) -> tuple[np.ndarray, ...]:
    """Return the sensor frame's motion over each interval and its Jacobians on the two poses.

    ``rot`` (N, 3, 3) and ``pos`` (N, 3) are the base poses at the keyframes; the sensor sits at
    ``t_bs`` with rotation ``r_bs`` in the base frame. Returns (t (n,3), phi (n,3), Jt0, Jt1,
    Jphi0, Jphi1) with t the sensor displacement in the sensor frame at the interval start and
    phi = Log of the sensor's relative rotation, Jacobians (n, 3, 6) in Pose3 tangent order.
    """
    r0, r1, p0, p1 = rot[:-1], rot[1:], pos[:-1], pos[1:]
    d = p1 + r1 @ t_bs - p0 - r0 @ t_bs
    u = np.einsum("nji,nj->ni", r0, d)  # R0ᵀ d
    rrel = np.swapaxes(r0, 1, 2) @ r1
    t = u @ r_bs  # R_bsᵀ u
    phi_b = so3_log(rrel)
    phi = phi_b @ r_bs
    rbsT = r_bs.T
    hr = hat(t_bs)
    n = len(u)
    jt0 = np.zeros((n, 3, 6))
    jt1 = np.zeros((n, 3, 6))
    jt0[:, :, :3] = rbsT @ (hat(u) + hr)
    jt0[:, :, 3:] = -rbsT
    jt1[:, :, :3] = -(rbsT @ rrel) @ hr
    jt1[:, :, 3:] = rbsT @ rrel
    jri = so3_jr_inv(phi_b)
    jp0 = np.zeros((n, 3, 6))
    jp1 = np.zeros((n, 3, 6))
    jp0[:, :, :3] = -rbsT @ jri @ np.swapaxes(rrel, 1, 2)
    jp1[:, :, :3] = rbsT @ jri
    return t, phi, jt0, jt1, jp0, jp1


def twist_rows(rot: np.ndarray, pos: np.ndarray, r_bs: np.ndarray, t_bs: np.ndarray,
               pieces: TwistPieces, delta: np.ndarray, jdelta: np.ndarray,
               sigma: np.ndarray, var: np.ndarray | None = None,
               dvar: np.ndarray | None = None, dcol: int | None = None) -> IntervalRows:
    """Whitened rows [x, y, z, yaw] of the pose-derived minus the odometry-integrated motion.

    ``sigma`` is the per-reading [speed, lateral, vertical, yaw_rate] sigma; the Jacobian on the
    calibration is minus that of the integrated odometry. ``var`` replaces the pieces' variances
    (:func:`twist_variance`); with ``dvar``, its derivative in calibration column ``dcol`` (the
    time offset), that column also gets the whitening's change.
    """
    t, phi, jt0, jt1, jp0, jp1 = relative_sensor_motion(rot, pos, r_bs, t_bs)
    if var is None:
        var = twist_variance(pieces, sigma)
    sd = np.sqrt(var)
    m = pieces.covered & np.all(sd > 0, axis=1)
    idx = np.flatnonzero(m)
    err = np.stack([t[:, 0] - delta[:, 0], t[:, 1] - delta[:, 1], t[:, 2],
                    phi[:, 2] - delta[:, 2]], axis=1)[idx]
    j0 = np.concatenate([jt0, jp0[:, 2:3]], axis=1)[idx]
    j1 = np.concatenate([jt1, jp1[:, 2:3]], axis=1)[idx]
    p = jdelta.shape[2]
    jc = np.zeros((len(idx), 4, p))
    jc[:, 0] = -jdelta[idx, 0]
    jc[:, 1] = -jdelta[idx, 1]
    jc[:, 3] = -jdelta[idx, 2]
    w = 1.0 / sd[idx]
    if dvar is not None and dcol is not None:  # d(err·w)/d(dt) gains err·dw/d(dt)
        dw = -0.5 * w * dvar[idx] / var[idx]
        jc[:, :, dcol] += err * dw / w
    return IntervalRows(idx, err * w, j0 * w[:, :, None], j1 * w[:, :, None], jc * w[:, :, None])


# ----------------------------------------------------------------------------- vector field


def interpolate_rotation(rot: np.ndarray, interval: np.ndarray, frac: np.ndarray,
                         turn: np.ndarray | None = None, turn_end: np.ndarray | None = None,
                         jacobians: bool = True
                         ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Return R(t) at readings and dε/dθ_k, dε/dθ_k+1 (right perturbations).

    ``interval`` gives k and ``frac`` s ∈ [0, 1] per reading. Without ``turn``, R(t) is the
    geodesic chord R_k·Exp(s·φ_k), φ_k = Log(R_kᵀ R_k+1). With ``turn`` D(t) (the body's
    rotation from t_k to the reading, from the gyro) and ``turn_end`` D_k (t_k to t_k+1), R(t)
    follows the gyro between keyframes and shares out its mismatch with the keyframes evenly:
    R(t) = R_k·D(t)·Exp(s·ψ), ψ = Log(D_kᵀ R_kᵀ R_k+1). The chord is the case D = Exp(s·φ_k).
    A chord cuts the corners of a vehicle rocking on bumps faster than the keyframe rate.
    Without ``jacobians`` (a cost, not a linearisation) the derivatives are None.
    """
    r0, r1 = rot[interval], rot[interval + 1]
    rrel = np.swapaxes(r0, 1, 2) @ r1
    if turn is not None and turn_end is not None:
        r0 = r0 @ turn
        rrel = np.swapaxes(turn_end, 1, 2) @ rrel  # the mismatch E
    phi = so3_log(rrel)
    sphi = frac[:, None] * phi
    es = so3_exp(sphi)
    rt = r0 @ es
    if not jacobians:
        return rt, None, None
    jri = so3_jr_inv(phi)
    d1 = so3_jr(sphi) * frac[:, None, None] @ jri
    if turn is None or turn_end is None:
        return rt, np.swapaxes(es, 1, 2) - d1 @ np.swapaxes(rrel, 1, 2), d1
    d0 = (np.swapaxes(es, 1, 2) @ np.swapaxes(turn, 1, 2)
          - d1 @ np.swapaxes(rrel, 1, 2) @ np.swapaxes(turn_end, 1, 2))
    return rt, d0, d1
