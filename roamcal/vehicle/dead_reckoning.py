"""IMU + wheel odometry without a position source: the start, the gauge and what is held.

Without GNSS or poses nothing fixes where the vehicle is or which way it points, so the graph
gets a prior on the first keyframe's position and heading (:func:`add_gauge_prior`): the
trajectory is then dead-reckoned from there, its sigmas growing with time and distance. The
keyframes are a regular grid over the IMU span (:func:`roamcal.vehicle.inputs.keyframe_times`
with no fixes), the start (:func:`initial_guess`) integrates the gyro's yaw rate and the
odometry's speed with the config's parameters.

What the data support: the gyro shows the yaw-rate scale and the track width (against the
wheel radii); the scale of the speed (``speed_scale``, ``k_speed``, the mean wheel radius)
needs a position source, the accelerometer alone constrains it only weakly through its bias
and the pitch. So without a position source those parameters are held at their configured
values unless the user forces them (:data:`SPEED_SCALE_PARAMS`, :func:`hold_speed_scales`),
each with that reason in the notes; a diff-drive's track width is then relative to the
held radii.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np
from scipy.signal import savgol_filter

from roamcal import geometry as geo
from roamcal.config import Config
from roamcal.errors import SolveError
from roamcal.kinds import SensorKind
from roamcal.models import SENSORS, standstill
from roamcal.models import imu as imu_model
from roamcal.models.twist import TwistSensor

if TYPE_CHECKING:
    from roamcal.solution import Solution
    from roamcal.vehicle.inputs import Inputs

#: Per odometry kind, the parameters that scale the speed (unobservable without positions).
SPEED_SCALE_PARAMS: dict[SensorKind, tuple[str, ...]] = {
    SensorKind.ODOMETRY: ("speed_scale",),
    SensorKind.ACKERMANN: ("k_speed",),
    SensorKind.DIFF_DRIVE: ("wheel_radius_left", "wheel_radius_right"),
}
#: Gauge prior sigmas on the first keyframe: heading (rad), position (m); roll/pitch are free
#: (gravity observes them).
GAUGE_YAW_SIGMA = 1e-4
GAUGE_POS_SIGMA = 1e-3
GAUGE_TILT_SIGMA = 10.0
#: Name under which the gauge prior's factor is kept in the graph's handles.
GAUGE = "gauge"


def has_position_source(config: Config) -> bool:
    """Return True when the config has a GNSS or pose sensor."""
    return any(c.kind in (SensorKind.GNSS, SensorKind.POSE) for c in config.sensors.values())


def has_odometry(config: Config) -> bool:
    """Return True when the config has an odometry-type sensor (ackermann, diff_drive, ...)."""
    return any(issubclass(SENSORS[c.kind], TwistSensor) for c in config.sensors.values()
               if c.kind in SENSORS)


def hold_speed_scales(config: Config, keys: frozenset[str] | None = None
                      ) -> tuple[Config, dict[str, str]]:
    """Return the config with speed-scale parameters held, and the reason per ``sensor.param``.

    ``keys``: only these ``sensor.param`` (None: every estimated speed-scale parameter).
    """
    sensors = dict(config.sensors)
    notes = {}
    for name, sc in config.sensors.items():
        held = [p for p in SPEED_SCALE_PARAMS.get(sc.kind, ())
                if p in sc.estimate and (keys is None or f"{name}.{p}" in keys)]
        if not held:
            continue
        sensors[name] = replace(sc, estimate=tuple(p for p in sc.estimate if p not in held))
        for p in held:
            notes[f"{name}.{p}"] = (
                f"{name}.{p} is not observable without a position source (GNSS or "
                f"poses); held at {float(sc.param(p)):g}: the speed and distances are "
                         f"as its configured value says" +
                         (", and track_width is relative to it"
                          if sc.kind == SensorKind.DIFF_DRIVE else ""))
    return replace(config, sensors=sensors), notes


#: A speed-scale parameter is held when its posterior sigma is not below this share of its
#: prior (the vehicle graph's observability test, roamcal.vehicle.extract).
OBSERVABLE_RATIO = 0.5


def review(sol: Solution, config: Config, resolve: Callable[[Config], Solution]) -> Solution:
    """Decide from the solve what the data support about the speed scale; return the solution.

    A speed-scale parameter the solve left unobservable (posterior sigma not below half its
    prior) is held at its configured value and the log solved again (``resolve``), the reason
    in the notes and on the parameter. One it did observe stays estimated, with a note that it
    rests on the accelerometer and the stops alone (an accelerometer scale error, which the
    graph does not model, passes into it one to one).
    """
    cands = [p for p in sol.params if p.estimated and p.name in
             SPEED_SCALE_PARAMS.get(config.sensors[p.sensor].kind, ())]
    weak = frozenset(p.key for p in cands if p.observable is False)
    if weak:
        held_cfg, reasons = hold_speed_scales(config, weak)
        sol = resolve(held_cfg)
        for p in sol.params:
            if p.key in reasons:
                p.note = (p.note + "; " if p.note else "") + reasons[p.key]
        sol.notes[:0] = list(reasons.values())
        return sol
    for p in cands:
        rel = float(np.max(np.asarray(p.sigma) / np.abs(np.asarray(p.value))))
        sol.notes.append(
            f"{p.key} estimated without a position source, from the accelerometer and the stops "
            f"alone: sigma {rel:.2%} of its value; an accelerometer scale error (not modelled) "
            f"passes into it one to one, so check it against a measured distance")
    return sol


def wheel_twists(inp: Inputs) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Return (times s, speed, yaw rate) of every odometer at its config parameters."""
    out = []
    for src in inp.twist:
        cls = SENSORS[src.config.kind]
        ok, z = cls.finite_readings(src.data)
        th = np.array([float(src.config.param(p)) for p in cls.SPEC.param_names])
        v, w = cls.MODEL(*z, *th[:cls.n_model()])[:2]
        ts = (src.data.t_ns[ok] - inp.t0_ns).astype(np.float64) * 1e-9
        out.append((ts - float(src.config.param("time_offset")), v, w))
    return out


def odometry_speed(inp: Inputs, t: np.ndarray) -> np.ndarray:
    """Return the first odometer's forward speed at times t (config parameters, m/s)."""
    for ts, v, _ in wheel_twists(inp):
        if len(ts) > 2:
            return np.interp(t, ts, v, left=0.0, right=0.0)
    raise SolveError("no odometry readings to dead-reckon with: a log without GNSS or poses "
                     "needs wheel odometry (or calibrates attitude-only)")


def initial_states(inp: Inputs, gyro_bias: np.ndarray, accel_bias: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return keyframe rotations, positions and velocities dead-reckoned by gyro and wheels.

    Heading: the integrated yaw rate of the gyro (0 at the first keyframe); roll/pitch: the
    accelerometer's gravity direction less the motion's acceleration (from the wheel speed);
    position: the wheel speed integrated along that attitude.
    """
    im = inp.imu
    t_key = inp.t_key
    n = len(t_key)
    w_b = (im.gyro - gyro_bias) @ im.r_bs.T
    f_b = (im.accel - accel_bias) @ im.r_bs.T
    dts = np.diff(im.t_s, append=im.t_s[-1])
    yaw_imu = np.cumsum(w_b[:, 2] * dts)
    yaw = np.interp(t_key, im.t_s, yaw_imu)
    yaw = yaw - yaw[0]
    speed = odometry_speed(inp, t_key)
    dt_med = float(np.median(np.diff(t_key)))
    w = max(5, round(1.0 / dt_med) | 1)
    along = savgol_filter(speed, w, 2, deriv=1, delta=dt_med, mode="interp") if n > w else \
        np.gradient(speed, t_key)
    fk = imu_model.box_mean(im.t_s, f_b, t_key, 0.5)
    wz = imu_model.box_mean(im.t_s, w_b[:, 2:3], t_key, 0.5)[:, 0]
    gb = fk - np.column_stack([along, speed * wz, np.zeros(n)])
    roll = np.arctan2(gb[:, 1], gb[:, 2])
    pitch = np.arctan2(-gb[:, 0], np.hypot(gb[:, 1], gb[:, 2]))
    rot = geo.rpy_to_matrix(np.column_stack([roll, pitch, yaw]))
    vel = rot[:, :, 0] * speed[:, None]
    pos = np.zeros((n, 3))
    pos[1:] = np.cumsum(0.5 * (vel[1:] + vel[:-1]) * np.diff(t_key)[:, None], axis=0)
    return rot, pos, vel


def gauge_sigmas() -> np.ndarray:
    """Return the gauge prior's Pose3 sigmas (rotation, rad; position, m) on the first pose."""
    return np.array([GAUGE_TILT_SIGMA, GAUGE_TILT_SIGMA, GAUGE_YAW_SIGMA, GAUGE_POS_SIGMA,
                     GAUGE_POS_SIGMA, GAUGE_POS_SIGMA])


def add_gauge_prior(sink: object, rot0: np.ndarray, pos0: np.ndarray) -> None:
    """Fix the unobservable gauge: the first keyframe's position and heading.

    A Pose3 prior whose rotation sigmas are tight about the base's z axis only (roll and pitch
    stay free for gravity); near level that is the heading.
    """
    import gtsam
    from gtsam.symbol_shorthand import X

    sig = gauge_sigmas()
    sink.to(GAUGE, "prior").add(gtsam.PriorFactorPose3(
        X(0), gtsam.Pose3(gtsam.Rot3(rot0), pos0), gtsam.noiseModel.Diagonal.Sigmas(sig)))


GAUGE_NOTE = ("no position source (GNSS or poses): the absolute position and heading are not "
              "observable; the first keyframe's position (0, 0, 0) and heading (0) are fixed by "
              "a prior, and the trajectory is dead-reckoned from there (its sigmas grow with "
              "time and distance)")


def start(inp: Inputs) -> tuple[Inputs, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                 np.ndarray]:
    """Return the initial guess's fields (inputs, rot, pos, vel, gyro and accel bias) of a log
    without position source (inputs mounting-checked); initial.start makes the InitialGuess.

    Gyro bias from the still spans when it is estimated (as with fixes), accelerometer bias
    from the config; states from :func:`initial_states`. The inputs carry the gauge note.
    """
    im = inp.imu
    gyro_bias, accel_bias = im.gyro_bias.copy(), im.accel_bias.copy()
    if "gyro_bias" in im.estimate:
        still = standstill.detect(im.t_s, im.gyro, im.accel, float(im.noise["gyro"]),
                                  float(im.noise["accel"]), wheel_twists(inp))
        if np.count_nonzero(still) > 10:
            gyro_bias = im.gyro[still].mean(axis=0)
    rot, pos, vel = initial_states(inp, gyro_bias, accel_bias)
    inp = replace(inp, notes=(*inp.notes, GAUGE_NOTE))
    return inp, rot, pos, vel, gyro_bias, accel_bias


def wheel_span(readings: tuple[object, ...], t0_ns: int, t_lo: float, t_hi: float
               ) -> tuple[float, float]:
    """Return [t_lo, t_hi] cut to the span every odometer covers (keyframes of a log without
    position source: an IMU-only tail past the last wheel reading leaves the graph singular)."""
    for r in readings:
        if issubclass(SENSORS[r.config.kind], TwistSensor):  # type: ignore[attr-defined]
            t = (np.asarray(r.data.t_ns) - t0_ns).astype(np.float64) * 1e-9  # type: ignore[attr-defined]
            t_lo, t_hi = max(t_lo, float(t[0])), min(t_hi, float(t[-1]))
    return t_lo, t_hi
