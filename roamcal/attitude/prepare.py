"""Stage 1: the graph's inputs from a stream: IMU and magnetometer samples, keyframes, placements.

Times are seconds from the IMU's first stamp (``t0_ns``); every array is read-only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from roamcal import geomag
from roamcal import geometry as geo
from roamcal.attitude.base import MAG_ROBUST_K, AttitudeError, AttitudeOptions, Nominal, readonly
from roamcal.config import Config, SensorConfig
from roamcal.models import SPECS
from roamcal.models import magnetometer as mag
from roamcal.stream import MeasurementStream, SensorData, SensorKind, Source
from roamcal.units import G0


@dataclass(frozen=True)
class ImuInputs:
    """The IMU's finite samples, keyframe times, bias segments, noise and gyro-scale setup."""

    name: str
    cfg: SensorConfig
    t0_ns: int
    t: np.ndarray  # (N,) s
    gyro: np.ndarray  # (N, 3) rad/s
    accel: np.ndarray  # (N, 3) m/s²
    t_kf: np.ndarray  # (K,) keyframe times, s
    kf_seg: np.ndarray  # (K,) bias node of each keyframe
    n_bias: int
    bias_interval_s: float
    r_bi: np.ndarray  # IMU orientation in the base frame
    sigma_gyro: float
    sigma_accel: float
    sigma_walk: float
    bias_prior: np.ndarray  # configured gyro bias, the centre of its prior
    bias_prior_sigma: np.ndarray
    still_bias: np.ndarray | None  # mean gyro over still periods, if the log has any
    scale: np.ndarray  # configured gyro scale
    scale_in_stage_one: bool  # gyro scale estimated from gyro + gravity
    scale_in_full: bool  # and also in the magnetometer stage
    scale_axes: np.ndarray  # (3,) bool: axes turned enough to estimate their scale
    scale_prior: np.ndarray  # (3,) prior sigma of the scale (tiny on held axes)
    max_rate: float  # rad/s, largest gyro reading
    kf_dt: float  # s, longest keyframe interval

    @property
    def n_kf(self) -> int:
        """Return the number of keyframes."""
        return len(self.t_kf)

    def sample_bias(self, biases: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Return the bias node's value at each time (piecewise constant)."""
        seg = np.minimum((t / self.bias_interval_s).astype(int), self.n_bias - 1)
        return biases[np.clip(seg, 0, self.n_bias - 1)]

    def rates(self, nominal: Nominal) -> np.ndarray:
        """Return corrected body rates scale ∘ (reading − bias) of every gyro sample."""
        return nominal.scale * (self.gyro - self.sample_bias(nominal.biases, self.t))


@dataclass(frozen=True)
class MagInputs:
    """One magnetometer's fresh, finite readings and its placement in the IMU frame."""

    name: str
    source: Source
    cfg: SensorConfig
    index: int
    t: np.ndarray  # (n,) s, relative to the IMU's first stamp
    z: np.ndarray  # (n, 3) in ``unit``
    unit: str
    sigma: float  # reading sigma: configured, else the default (re-estimated by the solve)
    r_is: np.ndarray  # magnetometer orientation in the IMU frame
    earth: geomag.EarthField | None = None  # the WMM at the config's datum and the log's date

    @property
    def sigma_given(self) -> bool:
        """Tell whether noise.mag is configured (then the solve keeps the sigma)."""
        return self.cfg.noise.get("mag") is not None

    @property
    def robust_k(self) -> float | None:
        """Return the Huber threshold of its factors (None: robust: none)."""
        return MAG_ROBUST_K if self.cfg.robust != "none" else None


@dataclass(frozen=True)
class Inputs:
    """Everything the stages read: the sensors, the tuning, LM settings and input notes."""

    imu: ImuInputs
    mags: tuple[MagInputs, ...]
    options: AttitudeOptions
    max_iterations: int
    relative_tolerance: float
    notes: tuple[str, ...]


def prepare(stream: MeasurementStream, config: Config | None,
            options: AttitudeOptions) -> Inputs:
    """Check and collect the stream's IMU and magnetometers; raise AttitudeError if unusable."""
    imu = _imu_inputs(stream, config, options)
    notes: list[str] = []
    mags = []
    for index, data in enumerate(stream.of_kind(SensorKind.MAGNETOMETER)):
        m, note = _mag_inputs(data, index, config, imu, options)
        mags.append(m)
        notes.extend(note)
    solver = config.solver if config is not None else None
    return Inputs(imu=imu, mags=tuple(mags), options=options,
                  max_iterations=solver.max_iterations if solver else 100,
                  relative_tolerance=solver.relative_tolerance if solver else 1e-6,
                  notes=tuple(notes))


def still_bias(t: np.ndarray, gyro: np.ndarray, accel: np.ndarray) -> np.ndarray | None:
    """Return the mean gyro over still 1-s blocks (low rate spread, |a| near g), or None."""
    block = np.floor((t - t[0]) / 1.0).astype(int)
    means = []
    for b in np.unique(block):
        sel = block == b
        if sel.sum() < 10:
            continue
        g = gyro[sel]
        an = np.linalg.norm(accel[sel], axis=1)
        if g.std(axis=0).max() < 0.01 and np.abs(g.mean(axis=0)).max() < 0.05 \
                and abs(an.mean() - G0) < 0.3 and an.std() < 0.1:
            means.append(g.mean(axis=0))
    return np.median(np.array(means), axis=0) if means else None


def keyframe_times(t: np.ndarray, rate_hz: float) -> np.ndarray:
    """Return keyframe times every 1/rate from the first sample, ending at the last one.

    A last interval shorter than a quarter period is merged into the one before.
    """
    t_kf = np.append(np.arange(t[0], t[-1], 1.0 / rate_hz), t[-1])
    if t_kf[-1] - t_kf[-2] < 0.25 / rate_hz:
        t_kf = np.delete(t_kf, -2)
    return t_kf


def _the_imu(stream: MeasurementStream) -> SensorData:
    imus = stream.of_kind(SensorKind.IMU)
    if len(imus) != 1:
        found = ", ".join(s.name for s in imus) or "none"
        raise AttitudeError(f"an attitude-only calibration needs exactly one IMU; found {found}")
    return imus[0]


def _sensor_cfg(config: Config | None, data: SensorData) -> SensorConfig:
    if config is not None and data.name in config.sensors:
        return config.sensors[data.name]
    return SensorConfig(name=data.name, kind=data.kind)


def _imu_inputs(stream: MeasurementStream, config: Config | None,
                options: AttitudeOptions) -> ImuInputs:
    data = _the_imu(stream)
    cfg = _sensor_cfg(config, data)
    t0_ns = int(data.t_ns[0])
    table = data.values("gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z")
    ok = np.all(np.isfinite(table), axis=1)
    t = (data.t_ns[ok] - t0_ns) * 1e-9
    gyro, accel = table[ok, :3], table[ok, 3:]
    if len(t) < options.min_samples or t[-1] < options.min_duration_s:
        raise AttitudeError(
            f"IMU {data.name!r} ({data.source}): {len(t)} samples over "
            f"{t[-1] if len(t) else 0:.1f} s; an attitude-only calibration needs "
            f"at least {options.min_samples} samples over {options.min_duration_s:.0f} s")
    t_kf = keyframe_times(t, config.keyframe_rate if config is not None else 10.0)
    n_bias = max(1, int(np.ceil(t[-1] / options.bias_interval_s)))
    noise = {**SPECS[SensorKind.IMU].noise_defaults, **cfg.noise}
    turned = np.abs(gyro[:-1] * np.diff(t)[:, None]).sum(axis=0)  # rad per axis
    scale_axes = turned >= options.gyro_scale_min_turn_rad
    in_stage_one = options.estimate_gyro_scale and "gyro_scale" in cfg.estimate
    bias = still_bias(t, gyro, accel)
    return ImuInputs(
        name=data.name, cfg=cfg, t0_ns=t0_ns,
        t=readonly(t), gyro=readonly(gyro), accel=readonly(accel), t_kf=readonly(t_kf),
        kf_seg=readonly(np.minimum((t_kf / options.bias_interval_s).astype(int), n_bias - 1)),
        n_bias=n_bias, bias_interval_s=options.bias_interval_s,
        r_bi=readonly(geo.rpy_to_matrix(cfg.param("rotation_rpy"))),
        sigma_gyro=float(noise["gyro"]), sigma_accel=float(noise["accel"]),
        sigma_walk=float(noise["gyro_bias_walk"]),
        bias_prior=readonly(np.asarray(cfg.param("gyro_bias"), float)),
        bias_prior_sigma=readonly(np.asarray(
            SPECS[SensorKind.IMU].param("gyro_bias").prior_sigma)),
        still_bias=None if bias is None else readonly(bias),
        scale=readonly(np.asarray(cfg.param("gyro_scale"), float)),
        scale_in_stage_one=in_stage_one,
        scale_in_full=in_stage_one and options.joint_gyro_scale,
        scale_axes=readonly(scale_axes),
        scale_prior=readonly(np.where(scale_axes, options.gyro_scale_prior_sigma, 1e-6)),
        max_rate=float(np.abs(gyro).max()), kf_dt=float(np.max(np.diff(t_kf))))


def _mag_inputs(data: SensorData, index: int, config: Config | None, imu: ImuInputs,
                options: AttitudeOptions) -> tuple[MagInputs, list[str]]:
    """Return one magnetometer's inputs, a note when it samples and holds, and the WMM's note.

    The World Magnetic Model needs a place and a date: the config's ``datum`` (an attitude-only
    log has no GNSS for ``auto``) and the IMU's first stamp read as epoch time.
    """
    cfg = _sensor_cfg(config, data)
    z = data.values("mag_x", "mag_y", "mag_z")
    fresh = mag.fresh_mask(z)
    held = int(len(z) - fresh.sum())
    notes = []
    if held < options.held_fraction * len(z):  # coincidences, not sample and hold
        fresh[:] = True
    elif held:
        notes.append(
            f"{data.name}: {held} of {len(z)} readings repeat the previous one (the "
            f"magnetometer updates at about {data.rate_hz * fresh.mean():.0f} Hz and holds); "
            f"only fresh readings are used")
    ok = np.all(np.isfinite(z), axis=1) & fresh
    if ok.sum() < 50:
        raise AttitudeError(f"magnetometer {data.name!r} ({data.source}): {int(ok.sum())} "
                            f"finite readings; a calibration needs at least 50")
    unit = data.units.get("mag", "T")
    r_is = imu.r_bi.T @ geo.rpy_to_matrix(cfg.rotation_rpy)
    earth = None
    if "field" in cfg.effective_estimate:  # a configured, fixed field needs no model
        datum = config.datum if config is not None else None
        earth, note = geomag.field_at(data.name, None if datum is None else
                                      (datum.lat, datum.lon, datum.alt), imu.t0_ns)
        notes.append(note)
    m = MagInputs(name=data.name, source=data.source, cfg=cfg, index=index,
                  t=readonly((data.t_ns[ok] - imu.t0_ns) * 1e-9), z=readonly(z[ok]), unit=unit,
                  sigma=mag.default_sigma(unit, cfg.noise.get("mag")), r_is=readonly(r_is),
                  earth=earth)
    return m, notes
