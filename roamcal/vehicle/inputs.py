"""What the vehicle graph needs from the stream and config, in solver units and times.

Frozen records with named fields: :func:`prepare` checks that the log can be solved and
collects them; the IMU rotation is replaced only by building new records
(:meth:`Inputs.with_imu_rotation`), never rewritten in place. Times are float seconds since
``t0_ns`` (keeps microsecond precision at epoch scale).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from roamcal.config import Config, Datum, SensorConfig
from roamcal.errors import SolveError
from roamcal.models import SENSORS, gnss, imu, pose
from roamcal.models.gnss import GnssInput
from roamcal.models.imu import ImuInput
from roamcal.models.pose import PoseInput
from roamcal.models.spec import TIME_OFFSET
from roamcal.models.twist import TwistSensor
from roamcal.stream import MeasurementStream, SensorData, SensorKind
from roamcal.vehicle.dead_reckoning import has_odometry, wheel_span

#: Kinds prepared here into their own input records (the motion model and the position sources
#: that place the keyframes); a sensor of any other kind is built from its readings by its class.
PREPARED_KINDS = frozenset({SensorKind.IMU, SensorKind.GNSS, SensorKind.POSE})
#: Without IMU, the keyframes start and end this far inside the odometry's span (s).
ODOMETRY_MARGIN_S = 0.5


@dataclass(frozen=True)
class StreamInput:
    """A sensor whose object its class builds from the readings (odometry, magnetometer, ...)."""

    data: SensorData
    config: SensorConfig


@dataclass(frozen=True)
class Inputs:
    """Everything the graph needs from the stream and config (see the module docstring)."""

    t0_ns: int
    datum: Datum
    t_key: np.ndarray
    imu: ImuInput | None  # None: no IMU, the odometry links the keyframes (models.planar)
    gnss: tuple[GnssInput, ...]
    poses: tuple[PoseInput, ...]
    readings: tuple[StreamInput, ...]  # every other sensor, in config order
    notes: tuple[str, ...] = ()

    @property
    def dead_reckoned(self) -> bool:
        """True when no GNSS or pose source anchors the vehicle (IMU + wheels only): the
        first pose is then the gauge, and the track is dead-reckoned from it."""
        return not self.gnss and not self.poses

    @property
    def twist(self) -> tuple[StreamInput, ...]:
        """Return the odometry-like readings (the initial guess dead-reckons with them)."""
        return tuple(s for s in self.readings if issubclass(SENSORS[s.config.kind], TwistSensor))

    def with_imu_rotation(self, r_bs: np.ndarray, note: str | None = None) -> Inputs:
        """Return the inputs with another IMU rotation (and a note saying why)."""
        assert self.imu is not None, "no IMU to turn"
        notes = self.notes if note is None else (*self.notes, note)
        return replace(self, imu=replace(self.imu, r_bs=r_bs), notes=notes)

    @property
    def first_fixes(self) -> np.ndarray:
        """Return the stamps of the first position source (all GNSS sensors', else a pose's)."""
        if self.gnss:
            return np.unique(np.concatenate([g.t_s for g in self.gnss]))
        if self.poses:
            return self.poses[0].t_s
        return np.zeros(0)


def keyframe_times(fix_times: list[np.ndarray], t_start: float, t_end: float,
                   rate: float) -> np.ndarray:
    """Return keyframe times: every fix, filled so no gap exceeds 1/rate.

    Fixes closer than a tenth of the keyframe period share one keyframe, and the span's ends
    are added only when no fix lies near them: very short intervals make the IMU factor's
    information matrix ill-conditioned.
    """
    near = 0.1 / rate
    ts = np.concatenate(fix_times) if fix_times else np.zeros(0)
    ts = np.unique(ts[(ts >= t_start) & (ts <= t_end)])
    if len(ts):
        ts = ts[np.r_[True, np.diff(ts) > near]]
    if not len(ts) or ts[0] - t_start > 0.5 / rate:
        ts = np.r_[t_start, ts]
    if t_end - ts[-1] > 0.5 / rate:
        ts = np.r_[ts, t_end]
    gaps = np.diff(ts)
    nfill = np.maximum(np.ceil(gaps * rate - 1e-6).astype(int) - 1, 0)
    out = [ts[-1:]]
    for m in np.unique(nfill):
        sel = np.flatnonzero(nfill == m)
        frac = np.arange(m + 1) / (m + 1)
        out.append((ts[sel, None] + gaps[sel, None] * frac[None, :]).ravel())
    return np.unique(np.concatenate(out))


def _sensor(stream: MeasurementStream, name: str, cfg: SensorConfig) -> SensorData:
    """Return the stream's data for a configured sensor (SolveError when absent or empty)."""
    if name not in stream or len(stream[name]) == 0:
        raise SolveError(f"sensor {name!r} ({cfg.kind.value}, {cfg.source_label}) has no "
                         f"usable readings in the log: check its topic/file in the config")
    return stream[name]


def _decimate(ts: np.ndarray, rate: float) -> np.ndarray:
    """Return the first stamp in each 1/rate cell (pose sources faster than the keyframes)."""
    if len(ts) == 0:
        return ts
    cells = np.floor((ts - ts[0]) * rate).astype(np.int64)
    _, first = np.unique(cells, return_index=True)
    return ts[first]


def _check_sources(config: Config) -> str | None:
    """Return the IMU's name after checking the config has a position source and one IMU.

    None for a config without IMU that has wheel odometry: the odometry is the motion model.
    """
    cfgs = config.sensors
    imus = [n for n, c in cfgs.items() if c.kind == SensorKind.IMU]
    if not any(c.kind in (SensorKind.GNSS, SensorKind.POSE) for c in cfgs.values()) \
            and not (imus and has_odometry(config)):  # IMU + wheels: dead_reckoning.py
        raise SolveError("the config has no GNSS, pose or wheel-odometry sensor: the vehicle "
                         "graph needs a position source or an IMU with wheels (only a hand-held "
                         "IMU, not carried by a vehicle, calibrates without one)")
    if not imus:
        if any(issubclass(SENSORS[c.kind], TwistSensor) for c in cfgs.values()):
            return None
        raise SolveError("the config has no IMU and no wheel odometry: the vehicle graph needs "
                         "one of them between keyframes (kind: imu, or ackermann, diff_drive "
                         "or odometry)")
    if len(imus) > 1:
        raise SolveError(f"the config has {len(imus)} IMUs ({', '.join(imus)}); "
                         f"the vehicle graph uses one: remove the others")
    return imus[0]


def _gnss_data(stream: MeasurementStream, config: Config) -> list[SensorData]:
    """Return every configured GNSS sensor's data (SolveError when one has no fixes)."""
    data = []
    for n, c in config.sensors.items():
        if c.kind != SensorKind.GNSS:
            continue
        d = stream.get(n)
        if d is None or len(d) == 0:
            raise SolveError(f"GNSS sensor {n!r} ({c.source_label}) has no fixes left "
                             f"(all dropped or missing): nothing anchors the trajectory")
        data.append(d)
    return data


def _datum(config: Config, gnss: list[SensorData]) -> Datum:
    """Return the configured datum, else the first fix's, else 0/0/0 (x/y/z fixes)."""
    if config.datum is not None:
        return config.datum
    if gnss and gnss[0].has("lat", "lon", "alt"):
        la, lo, al = gnss[0].values("lat", "lon", "alt")[0]
        return Datum(float(la), float(lo), float(al))
    return Datum(0.0, 0.0, 0.0)


def prepare(stream: MeasurementStream, config: Config) -> Inputs:
    """Check the log can be solved and collect the graph's inputs (SolveError if it cannot)."""
    cfgs = config.sensors
    imu_name = _check_sources(config)
    if imu_name is None:
        return _prepare_odometry(stream, config)
    imu_data = _sensor(stream, imu_name, cfgs[imu_name])
    t0 = int(imu_data.t_ns[0])
    t_imu = (imu_data.t_ns - t0).astype(np.float64) * 1e-9
    gnss_data = _gnss_data(stream, config)
    datum = _datum(config, gnss_data)
    span = t_imu[-1] - t_imu[0]
    if span < 10.0:
        raise SolveError(f"the IMU {imu_name!r} covers only {span:.1f} s: a calibration needs "
                         f"at least 10 s of driving (a few minutes is better)")
    gnss_in = tuple(gnss.prepare_input(d, cfgs[d.name], t0, t_imu, datum) for d in gnss_data)
    poses = tuple(pose.prepare_input(_sensor(stream, n, c), c, t0, t_imu)
                  for n, c in cfgs.items() if c.kind == SensorKind.POSE)
    imu_in, notes = imu.prepare_input(imu_data, cfgs[imu_name], t_imu)
    yaw_rate = _gyro_yaw_rate(imu_in)
    started = [_start_time_offset(StreamInput(_sensor(stream, n, c), c), imu_in.t_s, yaw_rate, t0)
               for n, c in cfgs.items() if c.kind not in PREPARED_KINDS]
    readings = tuple(r for r, _ in started)
    notes.extend(note for _, note in started if note)
    fix_t = [g.t_s for g in gnss_in]
    fix_t.extend(_decimate(p.t_s, config.keyframe_rate) for p in poses)
    t_lo, t_hi = float(t_imu[0]), float(t_imu[-1])
    if not fix_t:  # IMU + wheels only: keyframes where the wheels are
        t_lo, t_hi = wheel_span(readings, t0, t_lo, t_hi)
    t_key = keyframe_times(fix_t, t_lo, t_hi, config.keyframe_rate)
    return Inputs(t0, datum, t_key, imu_in, gnss_in, poses, readings, tuple(notes))


def _prepare_odometry(stream: MeasurementStream, config: Config) -> Inputs:
    """Collect the inputs of a log without IMU: keyframes over the odometry's span.

    The first odometry-type sensor's span sets the time base (t0 its first reading) and the
    keyframes (every position fix in it, filled to the keyframe rate).
    """
    cfgs = config.sensors
    odo = [n for n, c in cfgs.items() if issubclass(SENSORS[c.kind], TwistSensor)]
    first = _sensor(stream, odo[0], cfgs[odo[0]])
    t0 = int(first.t_ns[0])
    t_odo = (first.t_ns - t0).astype(np.float64) * 1e-9
    span = float(t_odo[-1] - t_odo[0])
    if span < 10.0:
        raise SolveError(f"the odometry {odo[0]!r} covers only {span:.1f} s: a calibration "
                         f"needs at least 10 s of driving (a few minutes is better)")
    gnss_data = _gnss_data(stream, config)
    datum = _datum(config, gnss_data)
    gnss_in = tuple(gnss.prepare_input(d, cfgs[d.name], t0, t_odo, datum) for d in gnss_data)
    poses = tuple(pose.prepare_input(_sensor(stream, n, c), c, t0, t_odo)
                  for n, c in cfgs.items() if c.kind == SensorKind.POSE)
    readings = tuple(StreamInput(_sensor(stream, n, c), c) for n, c in cfgs.items()
                     if c.kind not in PREPARED_KINDS)
    fix_t = [g.t_s for g in gnss_in]
    fix_t.extend(_decimate(p.t_s, config.keyframe_rate) for p in poses)
    if not any(len(t) for t in fix_t):
        raise SolveError(f"no position fix or pose lies within the odometry's span "
                         f"({odo[0]!r}): nothing anchors the trajectory")
    # the ends kept clear of the odometry's, so a time offset moving its readings still covers
    # the first and last interval (an uncovered one leaves its keyframe without motion model)
    t_key = keyframe_times(fix_t, float(t_odo[0]) + ODOMETRY_MARGIN_S,
                           float(t_odo[-1]) - ODOMETRY_MARGIN_S, config.keyframe_rate)
    return Inputs(t0, datum, t_key, None, gnss_in, poses, readings)


def _gyro_yaw_rate(im: ImuInput) -> np.ndarray:
    """Return the gyro's rate about the sensor's up axis (the mean specific force at the start),
    so that the config's IMU rotation, which may still be wrong, does not enter."""
    up = imu.mean_specific_force(im.t_s, im.accel, im.gyro)
    return im.gyro @ (up / max(float(np.linalg.norm(up)), 1e-9))


def _start_time_offset(r: StreamInput, t_imu: np.ndarray, yaw_rate: np.ndarray, t0_ns: int
                       ) -> tuple[StreamInput, str | None]:
    """Start an odometry's estimated time_offset at its yaw-rate lag behind the gyro's.

    Only when the config leaves the start at 0 (a value the user gives is kept). Returns the
    reading input (its config's start replaced) and a note saying so, or None.
    """
    cfg = r.config
    cls = SENSORS[cfg.kind]
    if (not issubclass(cls, TwistSensor) or TIME_OFFSET.name not in cfg.estimate
            or float(cfg.param(TIME_OFFSET.name)) != 0.0):
        return r, None
    t_s = (r.data.t_ns - t0_ns).astype(np.float64) * 1e-9
    found = cls.yaw_rate_lag(r.data, cfg, t_s, t_imu, yaw_rate)
    if found is None:
        return r, None
    lag, corr = found
    note = (f"{cfg.name}: time_offset starts at {lag:.3f} s, the lag of its yaw rate behind the "
            f"gyro's (cross-correlation {corr:.2f})")
    return replace(r, config=replace(cfg, params={**cfg.params, TIME_OFFSET.name: lag})), note
