"""Initial guess of a log without IMU: the odometry dead-reckoned from the nearest position fix.

Each keyframe takes the pose of the position reading nearest in time and carries it to the
keyframe by the odometry's own motion between the two (configured parameters): at 5 Hz poses
that is at most 0.1 s of dead reckoning, so a 10 % scale error costs millimetres, where one
dead-reckoning over a 10-minute drive from the first pose would be metres and tens of degrees
off. A pose source gives the heading; GNSS fixes (positions only) get it from the odometry's
heading turned onto the fixes' course over a window around each fix. Roll and pitch start
level (the planar motion model's).
"""

from __future__ import annotations

import numpy as np

from roamcal import geometry as geo
from roamcal.errors import SolveError
from roamcal.models import SENSORS
from roamcal.models.planar import finite_velocity
from roamcal.models.pose import placement
from roamcal.vehicle.initial import InitialGuess
from roamcal.vehicle.inputs import Inputs

#: Half-width (s) of the window over which GNSS fixes' course turns the odometry's heading.
COURSE_WINDOW_S = 10.0
#: Least travel (m) in a window for its course to count.
COURSE_MIN_M = 2.0


def dead_reckon(inp: Inputs, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return the first odometry's planar track (x, y) and heading at times t (own frame).

    Integrated with the configured parameters, readings held over their period; the time
    offset's start moves each reading to t − offset.
    """
    r = inp.twist[0]
    cls = SENSORS[r.config.kind]
    ok, z = cls.finite_readings(r.data)
    th = [float(r.config.param(p)) for p in cls.SPEC.param_names[:cls.n_model()]]
    v, w = cls.MODEL(*z, *th)[:2]
    ts = (r.data.t_ns[ok] - inp.t0_ns).astype(np.float64) * 1e-9
    ts = ts - float(r.config.param("time_offset"))
    dt = np.diff(ts, append=ts[-1])
    dt = np.minimum(dt, 5.0 * float(np.median(np.diff(ts))) if len(ts) > 1 else 0.0)
    yaw = np.r_[0.0, np.cumsum(w * dt)[:-1]]
    x = np.r_[0.0, np.cumsum(v * np.cos(yaw + 0.5 * w * dt) * dt)[:-1]]
    y = np.r_[0.0, np.cumsum(v * np.sin(yaw + 0.5 * w * dt) * dt)[:-1]]
    xy = np.column_stack([np.interp(t, ts, x), np.interp(t, ts, y)])
    return xy, np.interp(t, ts, yaw)


def _anchors(inp: Inputs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (t, base positions (n, 3), base yaw (n,)) of the position readings.

    A pose source's poses (its placement taken off); else GNSS fixes with the odometry's
    heading turned onto their course (:data:`COURSE_WINDOW_S`).
    """
    if inp.poses:
        p = inp.poses[0]
        r_bs, t_bs = placement(p.config)
        r_ws = geo.quat_to_matrix(p.values[:, 3:7])
        yaw_s = np.array([geo.matrix_to_rpy(r)[2] for r in r_ws])
        yaw = np.unwrap(yaw_s - float(geo.matrix_to_rpy(r_bs)[2]))
        rot = geo.rpy_to_matrix(np.column_stack([np.zeros((len(yaw), 2)), yaw]))
        pos = p.values[:, :3] - rot @ t_bs
        if p.config.planar:  # a 2-D source's z says nothing: the plane is z = 0
            pos[:, 2] = 0.0
        return p.t_s, pos, yaw
    t = np.unique(np.concatenate([g.t_s for g in inp.gnss]))
    g = inp.gnss[0]
    enu = np.column_stack([np.interp(t, g.t_s, g.enu[:, i]) for i in range(3)])
    xy, yaw_o = dead_reckon(inp, t)
    offset = np.full(len(t), np.nan)
    for i, ti in enumerate(t):
        m = np.abs(t - ti) <= COURSE_WINDOW_S
        a = xy[m] - xy[m].mean(axis=0)
        b = enu[m, :2] - enu[m, :2].mean(axis=0)
        if np.sqrt(np.mean(np.sum(b * b, axis=1))) < COURSE_MIN_M:
            continue
        cross = float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))
        offset[i] = np.arctan2(cross, float(np.sum(a * b)))
    good = np.isfinite(offset)
    if not good.any():
        raise SolveError("the GNSS fixes never move more than 2 m within 20 s: without IMU "
                         "nothing gives the heading; drive further or add a pose source")
    unwrapped = np.unwrap(offset[good])
    off = np.interp(t, t[good], unwrapped)
    return t, enu, yaw_o + off


def start(inp: Inputs) -> InitialGuess:
    """Return the initial keyframe states of a log without IMU (see the module docstring)."""
    t_a, pos_a, yaw_a = _anchors(inp)
    t_k = inp.t_key
    i = np.clip(np.searchsorted(t_a, t_k), 1, len(t_a) - 1) if len(t_a) > 1 else \
        np.zeros(len(t_k), int)
    if len(t_a) > 1:
        i = np.where(np.abs(t_a[i - 1] - t_k) <= np.abs(t_a[i] - t_k), i - 1, i)
    xy_k, yaw_k = dead_reckon(inp, t_k)
    xy_a, yaw_oa = dead_reckon(inp, t_a[i])
    turn = yaw_a[i] - yaw_oa  # odometry frame → world, per anchor
    d = xy_k - xy_a
    c, s = np.cos(turn), np.sin(turn)
    pos = pos_a[i].copy()
    pos[:, 0] += c * d[:, 0] - s * d[:, 1]
    pos[:, 1] += s * d[:, 0] + c * d[:, 1]
    yaw = np.unwrap(yaw_k + turn)
    rot = geo.rpy_to_matrix(np.column_stack([np.zeros((len(yaw), 2)), yaw]))
    vel = finite_velocity(t_k, pos)
    return InitialGuess(inp, rot, pos, vel, np.zeros(3), np.zeros(3))
