"""What the vehicle graph needs from the stream and config, in solver units and times.

Frozen records with named fields: :func:`prepare` checks that the log can be solved and
collects them; the IMU rotation is replaced only by building new records
(:meth:`Inputs.with_imu_rotation`), never rewritten in place. Times are float seconds since
``t0_ns`` (keeps microsecond precision at epoch scale).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from roamcal import geometry as geo
from roamcal.config import Config, Datum, SensorConfig
from roamcal.errors import SolveError
from roamcal.models import SENSORS, SPECS
from roamcal.models.twist import TwistSensor
from roamcal.stream import MeasurementStream, SensorData, SensorKind


@dataclass(frozen=True)
class GnssInput:
    """One GNSS sensor's fixes in ENU at the datum, with sigmas (m)."""

    name: str
    t_s: np.ndarray
    enu: np.ndarray
    sigma: np.ndarray
    robust: str
    robust_k: float
    lever_arm: np.ndarray
    estimate: bool


@dataclass(frozen=True)
class PoseInput:
    """One absolute-pose sensor's readings: x y z qw qx qy qz and [roll pitch yaw x y z] sigmas."""

    name: str
    t_s: np.ndarray
    values: np.ndarray
    sigma: np.ndarray
    config: SensorConfig


@dataclass(frozen=True)
class StreamInput:
    """A sensor whose object is built from its readings directly (odometry, magnetometer)."""

    data: SensorData
    config: SensorConfig


@dataclass(frozen=True)
class ImuInput:
    """The IMU's samples and placement; ``gyro`` and ``gyro_bias`` are scaled by gyro_scale."""

    name: str
    t_s: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    r_bs: np.ndarray
    t_bs: np.ndarray
    noise: dict[str, float]
    gyro_bias: np.ndarray
    accel_bias: np.ndarray
    estimate: tuple[str, ...]
    gyro_scale: np.ndarray


@dataclass(frozen=True)
class Inputs:
    """Everything the graph needs from the stream and config (see the module docstring)."""

    t0_ns: int
    datum: Datum
    t_key: np.ndarray
    imu: ImuInput
    gnss: tuple[GnssInput, ...]
    poses: tuple[PoseInput, ...]
    twist: tuple[StreamInput, ...]
    mags: tuple[StreamInput, ...] = ()
    notes: tuple[str, ...] = ()

    def with_imu_rotation(self, r_bs: np.ndarray, note: str | None = None) -> Inputs:
        """Return the inputs with another IMU rotation (and a note saying why)."""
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


def gnss_enu(data: SensorData, datum: Datum) -> np.ndarray:
    """Return fixes as ENU metres at the datum (lat/lon/alt converted, x/y/z kept)."""
    if data.has("x", "y", "z"):
        return data.values("x", "y", "z")
    lat, lon, alt = (data.values("lat", "lon", "alt")[:, i] for i in range(3))
    return geo.geodetic_to_enu(lat, lon, alt, (datum.lat, datum.lon, datum.alt))


def _gnss_sigma(data: SensorData, cfg: SensorConfig) -> np.ndarray:
    """Return per-fix ENU sigmas: the message covariance, or the config's noise."""
    noise = {**SPECS[SensorKind.GNSS].noise_defaults, **cfg.noise}
    n = len(data)
    sig = np.tile([noise["position"], noise["position"], noise["vertical"]], (n, 1))
    if data.has("var_e", "var_n", "var_u"):
        var = data.values("var_e", "var_n", "var_u")
        ok = np.isfinite(var) & (var > 0)
        sig = np.where(ok, np.sqrt(np.where(ok, var, 1.0)), sig)
    return sig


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


def _check_sources(config: Config) -> str:
    """Return the IMU's name after checking the config has one IMU and a position source."""
    cfgs = config.sensors
    imus = [n for n, c in cfgs.items() if c.kind == SensorKind.IMU]
    if not any(c.kind in (SensorKind.GNSS, SensorKind.POSE) for c in cfgs.values()):
        raise SolveError("the config has no GNSS or pose sensor: the vehicle graph needs a "
                         "position source (an IMU+magnetometer log calibrates attitude-only)")
    if not imus:
        raise SolveError("the config has no IMU: the vehicle graph needs one between keyframes")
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


def _gnss_input(d: SensorData, c: SensorConfig, t0: int, t_imu: np.ndarray,
                datum: Datum) -> GnssInput:
    """Return one GNSS sensor's finite fixes within the IMU's span (SolveError if < 5)."""
    noise = {**SPECS[SensorKind.GNSS].noise_defaults, **c.noise}
    enu = gnss_enu(d, datum)
    ok = np.all(np.isfinite(enu), axis=1)
    ts = ((d.t_ns - t0).astype(np.float64) * 1e-9)[ok]
    inside = (ts >= t_imu[0]) & (ts <= t_imu[-1])
    if np.count_nonzero(inside) < 5:
        raise SolveError(f"GNSS sensor {d.name!r} has {np.count_nonzero(inside)} fixes within "
                         f"the IMU's time span: check that both come from the same run")
    return GnssInput(d.name, ts[inside], enu[ok][inside], _gnss_sigma(d, c)[ok][inside],
                     c.robust, float(noise["robust_k"]), np.asarray(c.param("lever_arm"), float),
                     "lever_arm" in c.estimate)


def _pose_input(d: SensorData, c: SensorConfig, t0: int, t_imu: np.ndarray) -> PoseInput:
    """Return one pose sensor's finite readings within the IMU's span, with sigmas."""
    noise = {**SPECS[SensorKind.POSE].noise_defaults, **c.noise}
    vals = d.values("x", "y", "z", "qw", "qx", "qy", "qz")
    sig = np.tile([noise["rotation"]] * 3 + [noise["position"]] * 3, (len(d), 1))
    if d.has("var_roll", "var_pitch", "var_yaw", "var_x", "var_y", "var_z"):
        var = d.values("var_roll", "var_pitch", "var_yaw", "var_x", "var_y", "var_z")
        ok = np.isfinite(var) & (var > 0)
        sig = np.where(ok, np.sqrt(np.where(ok, var, 1.0)), sig)
    ts = (d.t_ns - t0).astype(np.float64) * 1e-9
    inside = (ts >= t_imu[0]) & (ts <= t_imu[-1]) & np.all(np.isfinite(vals), axis=1)
    return PoseInput(c.name, ts[inside], vals[inside], sig[inside], c)


def _imu_input(d: SensorData, c: SensorConfig, t_imu: np.ndarray) -> tuple[ImuInput, list[str]]:
    """Return the IMU's finite samples, placement and prior, and a note on gyro_scale."""
    notes = []
    gyro = d.values("gyro_x", "gyro_y", "gyro_z")
    accel = d.values("accel_x", "accel_y", "accel_z")
    okr = np.all(np.isfinite(gyro), axis=1) & np.all(np.isfinite(accel), axis=1)
    # The graph works on scaled rates (scale ∘ reading), so its bias is scale ∘ gyro_bias.
    scale = np.asarray(c.param("gyro_scale"), float)
    if "gyro_scale" in c.estimate:
        notes.append(f"IMU {c.name}: gyro_scale is estimated only by the attitude-only graph "
                     f"(logs without a position source); held at {scale.tolist()} here")
    imu = ImuInput(c.name, t_imu[okr], gyro[okr] * scale, accel[okr],
                   geo.rpy_to_matrix(np.asarray(c.param("rotation_rpy"), float)),
                   np.asarray(c.position, float),
                   {**SPECS[SensorKind.IMU].noise_defaults, **c.noise},
                   scale * np.asarray(c.param("gyro_bias"), float),
                   np.asarray(c.param("accel_bias"), float),
                   tuple(e for e in c.estimate if e != "gyro_scale"), scale)
    return imu, notes


def prepare(stream: MeasurementStream, config: Config) -> Inputs:
    """Check the log can be solved and collect the graph's inputs (SolveError if it cannot)."""
    cfgs = config.sensors
    imu_name = _check_sources(config)
    imu_data = _sensor(stream, imu_name, cfgs[imu_name])
    t0 = int(imu_data.t_ns[0])
    t_imu = (imu_data.t_ns - t0).astype(np.float64) * 1e-9
    gnss_data = _gnss_data(stream, config)
    datum = _datum(config, gnss_data)
    span = t_imu[-1] - t_imu[0]
    if span < 10.0:
        raise SolveError(f"the IMU {imu_name!r} covers only {span:.1f} s: a calibration needs "
                         f"at least 10 s of driving (a few minutes is better)")
    gnss = tuple(_gnss_input(d, cfgs[d.name], t0, t_imu, datum) for d in gnss_data)
    poses = tuple(_pose_input(_sensor(stream, n, c), c, t0, t_imu)
                  for n, c in cfgs.items() if c.kind == SensorKind.POSE)
    twist = tuple(StreamInput(_sensor(stream, n, c), c) for n, c in cfgs.items()
                  if issubclass(SENSORS[c.kind], TwistSensor))
    mags = tuple(StreamInput(_sensor(stream, n, c), c) for n, c in cfgs.items()
                 if c.kind == SensorKind.MAGNETOMETER)
    fix_t = [g.t_s for g in gnss]
    fix_t.extend(_decimate(p.t_s, config.keyframe_rate) for p in poses)
    t_key = keyframe_times(fix_t, float(t_imu[0]), float(t_imu[-1]), config.keyframe_rate)
    imu, notes = _imu_input(imu_data, cfgs[imu_name], t_imu)
    return Inputs(t0, datum, t_key, imu, gnss, poses, twist, mags, tuple(notes))
