"""The attitude-only graph: calibrate an IMU and magnetometer from a log with no position source.

For a hand-held IMU turned through many orientations: keyframe rotations (the IMU frame in a
gravity-aligned world) are linked by preintegrated gyro (GTSAM AHRSFactor) with piecewise-
constant gyro-bias nodes on a random walk; the accelerometer gives the gravity direction at
every keyframe (AttitudeFactorRot3, its sigma growing as |a| departs from g, Huber kernel); the
magnetometer model z = M·R_Sᵀ·h + s ties in hard iron, soft iron and the field.

Gauges: world yaw is unobservable without a position source, so the field's east component is
fixed to 0 (the world y axis points to magnetic north); with M and h both estimated only M·|h|
is observable, so |h| is fixed to the median norm of the readings after hard-iron removal
(the ellipsoid fit's). With no magnetometer the first keyframe's yaw gets a prior instead.

The solve runs in two stages: gyro + gravity first (gives bias and tilt, from a gyro-integrated
start), then the full graph from an ellipsoid-fit guess of s and symmetric M, with the world
turned so the mean field points north. Reading rotations use gyro-integrated ΔR from their
keyframe with the stage-one bias, refreshed once after the full solve.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial

import gtsam
import numpy as np
import pandas as pd
from gtsam.symbol_shorthand import B, F, H, M, R, S

from roamcal import geometry as geo
from roamcal.config import Config, SensorConfig
from roamcal.errors import SolveError
from roamcal.models import SPECS
from roamcal.models import magnetometer as mag
from roamcal.solution import ParamEstimate, SensorResiduals, Solution, SolverSummary
from roamcal.stream import MeasurementStream, SensorData, SensorKind
from roamcal.units import G0

Progress = Callable[[str, float | None], None]

MAG_ROBUST_K = 3.0  # Huber threshold on a magnetometer reading's whitened norm (robust: huber)


@dataclass(frozen=True)
class AttitudeOptions:
    """Tuning of the attitude-only graph (defaults suit a hand-held IMU at ~100 Hz)."""

    bias_interval_s: float = 20.0  # spacing of gyro-bias nodes
    tilt_floor_rad: float = 0.01  # gravity-direction sigma at rest (hand tremor, misfit)
    tilt_gain_rad: float = 1.0  # added sigma per unit of | |a|/g − 1 | (linear acceleration)
    tilt_huber_k: float = 2.0  # Huber threshold of the gravity factors, in sigmas
    mag_chunk: int = 256  # magnetometer readings per factor
    estimate_gyro_scale: bool = True  # per-axis gyro scale, from gyro + gravity (stage one)
    joint_gyro_scale: bool = True  # also free in the magnetometer stage (can trade with M)
    gyro_scale_prior_sigma: float = 0.05
    gyro_scale_min_turn_rad: float = 2 * np.pi  # an axis turned less keeps scale 1
    max_soft_iron_condition: float = 1.5  # flatter initial ellipsoids are fit artefacts
    min_mag_readings: int = 50
    held_fraction: float = 0.5  # more repeated readings than this: sample and hold
    mag_gate_sigmas: float = 4.0  # residual norms beyond this many sigmas: a disturbance
    stale_rotation_rad: float = 2e-4  # refresh reading rotations beyond this error
    max_passes: int = 6  # full solves, re-gating readings and refreshing ΔR between them
    min_duration_s: float = 5.0
    min_samples: int = 100


@dataclass
class _Mag:
    """One magnetometer's data and graph pieces."""

    data: SensorData
    cfg: SensorConfig
    index: int
    t: np.ndarray  # s, relative to the IMU's first stamp
    z: np.ndarray
    unit: str
    sigma: float
    r_is: np.ndarray  # magnetometer orientation in the IMU frame
    params: mag.MagParams = field(default_factory=mag.MagParams)
    chunks: list[mag.MagChunk] = field(default_factory=list)
    fit: mag.TiltFit | None = None
    keep: np.ndarray | None = None  # readings used (False: rejected as disturbance)
    prior: dict[str, np.ndarray] = field(default_factory=dict)
    init: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # s, M, h initial guess


def _imu(stream: MeasurementStream) -> SensorData:
    imus = stream.of_kind(SensorKind.IMU)
    if len(imus) != 1:
        found = ", ".join(s.name for s in imus) or "none"
        raise SolveError(f"an attitude-only calibration needs exactly one IMU; found {found}")
    return imus[0]


def _sensor_cfg(config: Config | None, data: SensorData) -> SensorConfig:
    if config is not None and data.name in config.sensors:
        return config.sensors[data.name]
    return SensorConfig(name=data.name, kind=data.kind)


def _still_bias(t: np.ndarray, gyro: np.ndarray, accel: np.ndarray) -> np.ndarray | None:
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


def _world_scatter(r_s: np.ndarray, z: np.ndarray, s0: np.ndarray, m0: np.ndarray) -> float:
    """Return the median spread of the corrected readings turned into the world, |h|-relative.

    The right s and M make R_S·M⁻¹(z − s) one constant vector (up to slow yaw drift), which a
    plain ellipsoid fit over too few orientations cannot tell from a flattened ellipsoid.
    """
    try:
        w = np.einsum("nab,nb->na", r_s, mag.corrected_field(z, s0, m0))
    except np.linalg.LinAlgError:
        return float("inf")
    dev = np.linalg.norm(w - np.median(w, axis=0), axis=1)
    return float(np.median(dev) / np.median(np.linalg.norm(w, axis=1)))


def _windowed_spread(t: np.ndarray, vectors: np.ndarray, window_s: float = 1.0) -> float:
    """Return std/mean of the norms averaged over ``window_s`` windows (noise averaged out)."""
    if len(t) == 0:
        return float("nan")
    norms = np.linalg.norm(vectors, axis=1)
    bins = np.floor((t - t[0]) / window_s).astype(np.int64)
    sums = np.bincount(bins, weights=norms)
    counts = np.bincount(bins)
    means = sums[counts > 0] / counts[counts > 0]
    return float(means.std() / means.mean())


def _tilt_rotation(a: np.ndarray) -> np.ndarray:
    """Return a rotation R (body→world) with R·a/|a| = up and no yaw."""
    up = a / np.linalg.norm(a)
    roll = np.arctan2(up[1], up[2])
    pitch = np.arctan2(-up[0], np.hypot(up[1], up[2]))
    return gtsam.Rot3.RzRyRx(roll, pitch, 0.0).matrix()


# --- gyro between keyframes: preintegrated rotation with bias and per-axis scale -------------

@dataclass
class GyroPreint:
    """Preintegrated gyro of every keyframe interval at a nominal bias and scale.

    Model: true rate = scale ∘ (reading − bias). ``d_r[k]`` is the rotation from keyframe k
    to k+1; ``j_b``, ``j_s`` its right-perturbation Jacobians in bias and scale.
    """

    d_r: np.ndarray  # (K-1, 3, 3)
    j_b: np.ndarray  # (K-1, 3, 3)
    j_s: np.ndarray  # (K-1, 3, 3)
    dt: np.ndarray  # (K-1,)
    bias: np.ndarray  # (K-1, 3) nominal bias of each interval
    scale: np.ndarray  # (3,) nominal scale


def preintegrate(t: np.ndarray, gyro: np.ndarray, t_kf: np.ndarray, bias_kf: np.ndarray,
                 scale: np.ndarray) -> GyroPreint:
    """Preintegrate zero-order-held gyro samples over every keyframe interval, vectorised."""
    inner = t[(t > t_kf[0]) & (t < t_kf[-1])]
    cuts = np.union1d(t_kf, inner)
    piece_dt = np.diff(cuts)
    sample = np.clip(np.searchsorted(t, cuts[:-1], side="right") - 1, 0, len(t) - 1)
    interval = np.clip(np.searchsorted(t_kf, cuts[:-1], side="right") - 1, 0, len(t_kf) - 2)
    n_int = len(t_kf) - 1
    first = np.searchsorted(interval, np.arange(n_int))
    pos = np.arange(len(interval)) - first[interval]
    width = int(pos.max()) + 1
    z = np.zeros((n_int, width, 3))
    dts = np.zeros((n_int, width))
    z[interval, pos] = gyro[sample]
    dts[interval, pos] = piece_dt
    d_r = np.broadcast_to(np.eye(3), (n_int, 3, 3)).copy()
    j_b = np.zeros((n_int, 3, 3))
    j_s = np.zeros((n_int, 3, 3))
    for j in range(width):
        raw = z[:, j] - bias_kf
        omega = scale * raw
        theta = omega * dts[:, j, None]
        step = geo.so3_exp(theta)
        jr = geo.so3_jr(theta) * dts[:, j, None, None]
        step_t = np.transpose(step, (0, 2, 1))
        j_b = step_t @ j_b - jr * scale[None, None, :]
        j_s = step_t @ j_s + jr * raw[:, None, :]
        d_r = d_r @ step
    return GyroPreint(d_r=d_r, j_b=j_b, j_s=j_s, dt=dts.sum(axis=1), bias=bias_kf.copy(),
                      scale=np.asarray(scale, float).copy())


def _gyro_chunk_error(pre: GyroPreint, lo: int, hi: int, seg: np.ndarray, bias_keys: list[int],
                      scale_key: int | None, sigma: np.ndarray, this: gtsam.CustomFactor,
                      values: gtsam.Values, jacobians: list[np.ndarray] | None) -> np.ndarray:
    """Whitened rotation errors of intervals lo..hi-1 (keys R(lo)..R(hi), biases, scale)."""
    rots = np.array([values.atRot3(R(k)).matrix() for k in range(lo, hi + 1)])
    b = np.array([values.atVector(k) for k in bias_keys])[seg]
    s = values.atVector(scale_key) if scale_key is not None else pre.scale
    n = hi - lo
    phi = (np.einsum("nab,nb->na", pre.j_b[lo:hi], b - pre.bias[lo:hi])
           + np.einsum("nab,b->na", pre.j_s[lo:hi], s - pre.scale))
    x = np.einsum("nba,nbc->nac", rots[:-1], rots[1:])  # R_kᵀ R_{k+1}
    e0 = np.einsum("nba,nbc->nac", pre.d_r[lo:hi], x)
    err = geo.so3_log(geo.so3_exp(-phi) @ e0)
    if jacobians is not None:
        jri = geo.so3_jr_inv(err) / sigma[:, None, None]
        d_next = jri
        d_prev = -jri @ np.transpose(x, (0, 2, 1))
        d_phi = -jri @ np.transpose(e0, (0, 2, 1)) @ geo.so3_jr(-phi)
        for i in range(n + 1):
            jac = np.zeros((n, 3, 3))
            if i < n:
                jac[i] = d_prev[i]
            if i > 0:
                jac[i - 1] = d_next[i - 1]
            jacobians[i] = jac.reshape(3 * n, 3)
        col = n + 1
        for j in range(len(bias_keys)):
            jac = np.zeros((n, 3, 3))
            sel = seg == j
            jac[sel] = d_phi[sel] @ pre.j_b[lo:hi][sel]
            jacobians[col] = jac.reshape(3 * n, 3)
            col += 1
        if scale_key is not None:
            jacobians[col] = (d_phi @ pre.j_s[lo:hi]).reshape(3 * n, 3)
    return (err / sigma[:, None]).reshape(-1)


def add_gyro_factors(graph: gtsam.NonlinearFactorGraph, pre: GyroPreint, kf_seg: np.ndarray,
                     sigma_density: float, scale_key: int | None, chunk: int = 50) -> None:
    """Add chunked rotation factors between consecutive keyframes R(k), R(k+1)."""
    n_int = len(pre.dt)
    sigma = sigma_density * np.sqrt(np.maximum(pre.dt, 1e-9))
    for lo in range(0, n_int, chunk):
        hi = min(lo + chunk, n_int)
        segs, local = np.unique(kf_seg[lo:hi], return_inverse=True)
        bias_keys = [B(int(j)) for j in segs]
        keys = [R(k) for k in range(lo, hi + 1)] + bias_keys
        if scale_key is not None:
            keys.append(scale_key)
        graph.add(gtsam.CustomFactor(
            gtsam.noiseModel.Unit.Create(3 * (hi - lo)), gtsam.KeyVector(keys),
            partial(_gyro_chunk_error, pre, lo, hi, local, bias_keys, scale_key, sigma[lo:hi])))


class _Problem:
    """The attitude-only graph of one stream: build, solve in stages, extract a Solution."""

    def __init__(self, stream: MeasurementStream, config: Config | None,
                 options: AttitudeOptions, progress: Progress | None) -> None:
        self.config = config
        self.opt = options
        self.progress = progress or (lambda stage, frac: None)
        self.imu = _imu(stream)
        self.imu_cfg = _sensor_cfg(config, self.imu)
        self.t0_ns = int(self.imu.t_ns[0])
        table = self.imu.values("gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z")
        ok = np.all(np.isfinite(table), axis=1)
        self.t = (self.imu.t_ns[ok] - self.t0_ns) * 1e-9
        self.gyro, self.accel = table[ok, :3], table[ok, 3:]
        if len(self.t) < options.min_samples or self.t[-1] < options.min_duration_s:
            raise SolveError(
                f"IMU {self.imu.name!r} ({self.imu.source}): {len(self.t)} samples over "
                f"{self.t[-1] if len(self.t) else 0:.1f} s; an attitude-only calibration needs "
                f"at least {options.min_samples} samples over {options.min_duration_s:.0f} s")
        rate = config.keyframe_rate if config is not None else 10.0
        self.t_kf = np.append(np.arange(self.t[0], self.t[-1], 1.0 / rate), self.t[-1])
        if self.t_kf[-1] - self.t_kf[-2] < 0.25 / rate:
            self.t_kf = np.delete(self.t_kf, -2)
        self.n_kf = len(self.t_kf)
        self.n_bias = max(1, int(np.ceil(self.t[-1] / options.bias_interval_s)))
        self.kf_seg = np.minimum((self.t_kf / options.bias_interval_s).astype(int), self.n_bias - 1)
        self.r_bi = geo.rpy_to_matrix(self.imu_cfg.param("rotation_rpy"))
        noise = {**SPECS[SensorKind.IMU].noise_defaults, **self.imu_cfg.noise}
        self.sigma_gyro = float(noise["gyro"])
        self.sigma_accel = float(noise["accel"])
        self.sigma_walk = float(noise["gyro_bias_walk"])
        self.bias_prior_value = np.asarray(self.imu_cfg.param("gyro_bias"), float)
        self.bias_prior_sigma = np.asarray(SPECS[SensorKind.IMU].param("gyro_bias").prior_sigma)
        self.notes: list[str] = []
        self.scale = np.asarray(self.imu_cfg.param("gyro_scale"), float)
        self.max_rate = float(np.abs(self.gyro).max())
        self.kf_dt = float(np.max(np.diff(self.t_kf)))
        self.pass_log: list[tuple[bool, bool]] = []  # per full pass: (ΔR stale, gates changed)
        self.estimate_scale = (options.estimate_gyro_scale
                               and "gyro_scale" in self.imu_cfg.estimate)
        turned = np.abs(self.gyro[:-1] * np.diff(self.t)[:, None]).sum(axis=0)  # rad per axis
        self.scale_axes = turned >= options.gyro_scale_min_turn_rad
        self.scale_prior = np.where(self.scale_axes, options.gyro_scale_prior_sigma, 1e-6)
        self.mags = [self._mag(s, i, stream) for i, s in
                     enumerate(stream.of_kind(SensorKind.MAGNETOMETER))]
        self.iterations = 0
        self.initial_values: gtsam.Values | None = None  # of the final graph's stage

    # --- inputs -------------------------------------------------------------------------------

    def _mag(self, data: SensorData, index: int, stream: MeasurementStream) -> _Mag:
        cfg = _sensor_cfg(self.config, data)
        z = data.values("mag_x", "mag_y", "mag_z")
        fresh = mag.fresh_mask(z)
        held = int(len(z) - fresh.sum())
        if held < self.opt.held_fraction * len(z):  # coincidences, not sample and hold
            fresh[:] = True
        elif held:
            self.notes.append(
                f"{data.name}: {held} of {len(z)} readings repeat the previous one (the "
                f"magnetometer updates at about {data.rate_hz * fresh.mean():.0f} Hz and holds); "
                f"only fresh readings are used")
        ok = np.all(np.isfinite(z), axis=1) & fresh
        if ok.sum() < 50:
            raise SolveError(f"magnetometer {data.name!r} ({data.source}): {int(ok.sum())} finite "
                             f"readings; a calibration needs at least 50")
        unit = data.units.get("mag", "T")
        noise = cfg.noise.get("mag")
        r_is = self.r_bi.T @ geo.rpy_to_matrix(cfg.rotation_rpy)
        return _Mag(data=data, cfg=cfg, index=index, t=(data.t_ns[ok] - self.t0_ns) * 1e-9,
                    z=z[ok], unit=unit, sigma=mag.default_sigma(unit, noise), r_is=r_is)

    # --- graph pieces -------------------------------------------------------------------------

    def _rates(self, biases: np.ndarray) -> np.ndarray:
        """Return corrected body rates scale ∘ (reading − bias) of every gyro sample."""
        return self.scale * (self.gyro - self._sample_bias(biases, self.t))

    def _bias_series(self, values: gtsam.Values) -> np.ndarray:
        return np.array([values.atVector(B(j)) for j in range(self.n_bias)])

    def _sample_bias(self, biases: np.ndarray, t: np.ndarray) -> np.ndarray:
        seg = np.minimum((t / self.opt.bias_interval_s).astype(int), self.n_bias - 1)
        return biases[np.clip(seg, 0, self.n_bias - 1)]

    def _imu_factors(self, graph: gtsam.NonlinearFactorGraph, biases: np.ndarray) -> None:
        """Add AHRS, gravity, bias random-walk and bias-prior factors."""
        idx = np.searchsorted(self.t, self.t_kf)
        self.kf_accel: list[tuple[np.ndarray, float]] = []
        bias_kf = biases[self.kf_seg[:-1]]
        pre = preintegrate(self.t, self.gyro, self.t_kf, bias_kf, self.scale)
        if np.any(pre.dt <= 0):
            k = int(np.flatnonzero(pre.dt <= 0)[0])
            raise SolveError(f"IMU {self.imu.name!r}: no gyro samples between "
                             f"{self.t_kf[k]:.3f} s and {self.t_kf[k + 1]:.3f} s")
        add_gyro_factors(graph, pre, self.kf_seg[:-1], self.sigma_gyro,
                         S(0) if self.estimate_scale else None)
        if self.estimate_scale:
            graph.add(gtsam.PriorFactorVector(S(0), np.ones(3), gtsam.noiseModel.Diagonal.Sigmas(
                self.scale_prior)))
        rots = geo.quat_to_matrix(mag.integrate_gyro(
            self.t, self._rates(biases), np.zeros(3), self.t))
        up = gtsam.Unit3(np.array([0.0, 0.0, 1.0]))
        for k in range(self.n_kf):
            lo = int(idx[k])
            hi = int(idx[k + 1]) if k + 1 < self.n_kf else len(self.t)
            hi = max(hi, lo + 1)
            rel = np.einsum("ba,nbc->nac", rots[lo], rots[lo:hi])  # R_k^T R_j
            a = np.einsum("nab,nb->na", rel, self.accel[lo:hi]).mean(axis=0)
            an = np.linalg.norm(self.accel[lo:hi], axis=1)
            dev = max(abs(np.linalg.norm(a) / G0 - 1.0), float(np.abs(an / G0 - 1.0).max()))
            white = self.sigma_accel * np.sqrt(1.0 / max(self.t[1] - self.t[0], 1e-3)) / G0
            sigma = float(np.hypot(np.hypot(self.opt.tilt_floor_rad, white),
                                   self.opt.tilt_gain_rad * dev))
            self.kf_accel.append((a, sigma))
            noise = gtsam.noiseModel.Robust.Create(
                gtsam.noiseModel.mEstimator.Huber.Create(self.opt.tilt_huber_k),
                gtsam.noiseModel.Isotropic.Sigma(2, sigma))
            graph.add(gtsam.AttitudeFactorRot3(R(k), up, noise, gtsam.Unit3(a)))
        for j in range(self.n_bias - 1):
            walk = self.sigma_walk * np.sqrt(self.opt.bias_interval_s)
            graph.add(gtsam.BetweenFactorPoint3(B(j), B(j + 1), np.zeros(3),
                                                gtsam.noiseModel.Isotropic.Sigma(3, walk)))
        prior = gtsam.noiseModel.Diagonal.Sigmas(self.bias_prior_sigma)
        for j in range(self.n_bias):
            graph.add(gtsam.PriorFactorPoint3(B(j), self.bias_prior_value, prior))

    def _yaw_prior(self, graph: gtsam.NonlinearFactorGraph, rot0: np.ndarray) -> None:
        """Pin the first keyframe's world yaw (the gauge when no magnetometer fixes it)."""
        axis = rot0.T @ np.array([0.0, 0.0, 1.0])  # world z in the body tangent
        info = np.outer(axis, axis) / 1e-6 + np.eye(3) * 1e-8
        graph.add(gtsam.PriorFactorRot3(R(0), gtsam.Rot3(rot0),
                                        gtsam.noiseModel.Gaussian.Information(info)))

    def _yaw_gauge_mag(self) -> int | None:
        """Return the magnetometer whose field's east component fixes world yaw, if any must.

        A magnetometer with a known (fixed) field already fixes yaw; otherwise the first one
        with an estimated field gets h_east = 0.
        """
        if any(m.params.field_key is None for m in self.mags):
            return None
        return self.mags[0].index if self.mags else None

    def _mag_factors(self, graph: gtsam.NonlinearFactorGraph, m: _Mag,
                     biases: np.ndarray) -> None:
        """Add one magnetometer's chunked factors (kept readings), priors and gauge factors."""
        idx, d_r = mag.gyro_delta_rotations(self.t_kf, self.t, self._rates(biases),
                                            np.zeros(3), m.t[m.keep])
        robust_k = MAG_ROBUST_K if m.cfg.robust != "none" else None
        m.chunks = mag.add_magnetometer_factors(
            graph, [R(k) for k in range(self.n_kf)], idx, d_r, m.z[m.keep], m.sigma,
            params=m.params, R_BS=m.r_is, chunk=self.opt.mag_chunk, robust_k=robust_k)
        for name, key in (("hard_iron", m.params.hard_iron_key),
                          ("soft_iron", m.params.soft_iron_key), ("field", m.params.field_key)):
            if key is None:
                continue
            centre = np.asarray(m.cfg.param(name), float).reshape(-1)
            graph.add(gtsam.PriorFactorVector(key, centre,
                                              gtsam.noiseModel.Diagonal.Sigmas(m.prior[name])))
        if m.params.field_key is not None:
            norm = m.fit.field_norm if m.params.soft_iron_key is not None else None
            east = m.index == self._yaw_gauge_mag()
            if east or norm is not None:
                graph.add(mag.field_gauge_factor(m.params.field_key, norm, 1e-3 * m.sigma,
                                                 east=east))

    # --- stages -------------------------------------------------------------------------------

    def _optimize(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                  stage: str) -> gtsam.Values:
        params = gtsam.LevenbergMarquardtParams()
        solver = self.config.solver if self.config is not None else None
        params.setMaxIterations(solver.max_iterations if solver else 100)
        params.setRelativeErrorTol(solver.relative_tolerance if solver else 1e-6)
        params.setAbsoluteErrorTol(1e-9)
        optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
        if self.initial_values is None:
            self.initial_values = values
        self.progress(stage, None)
        try:
            result = optimizer.optimize()
        except RuntimeError as err:
            raise SolveError(f"attitude-only solve failed in {stage}: {str(err).splitlines()[0]}; "
                             f"the log may not turn the sensor through enough orientations"
                             ) from None
        self.iterations += optimizer.iterations()
        return result

    def _initial_rotations(self, biases: np.ndarray) -> np.ndarray:
        q = mag.integrate_gyro(self.t, self._rates(biases), np.zeros(3), self.t_kf)
        rel = geo.quat_to_matrix(q)
        head = self.t <= self.t[0] + 0.2
        r0 = _tilt_rotation(self.accel[head].mean(axis=0))
        return np.einsum("ab,nbc->nac", r0, rel)

    def _stage_one(self) -> tuple[gtsam.Values, np.ndarray]:
        """Solve gyro + gravity: tilt and gyro bias, world yaw pinned at the first keyframe."""
        b0 = _still_bias(self.t, self.gyro, self.accel)
        if b0 is None:
            b0 = self.bias_prior_value
        else:
            self.notes.append(f"initial gyro bias from still periods: "
                              f"{np.array2string(b0, precision=5)} rad/s")
        biases = np.tile(b0, (self.n_bias, 1))
        rots = self._initial_rotations(biases)
        graph = gtsam.NonlinearFactorGraph()
        self._imu_factors(graph, biases)
        self._yaw_prior(graph, rots[0])
        values = gtsam.Values()
        for k in range(self.n_kf):
            values.insert(R(k), gtsam.Rot3(rots[k]))
        for j in range(self.n_bias):
            values.insert(B(j), biases[j])
        if self.estimate_scale:
            values.insert(S(0), self.scale.copy())
        result = self._optimize(graph, values, "gyro and gravity")
        self._take_scale(result)
        return result, self._bias_series(result)

    def _scale_sigma(self, values: gtsam.Values) -> np.ndarray:
        """Return the stage-one gyro-scale sigma (its marginal in the gyro + gravity graph)."""
        graph = gtsam.NonlinearFactorGraph()
        self._imu_factors(graph, self._bias_series(values))
        self._yaw_prior(graph, values.atRot3(R(0)).matrix())
        return np.sqrt(np.diag(gtsam.Marginals(graph, values).marginalCovariance(S(0))))

    def _take_scale(self, values: gtsam.Values) -> float:
        """Adopt the solved gyro scale as the new nominal; return the largest change."""
        if not self.estimate_scale:
            return 0.0
        new = np.asarray(values.atVector(S(0)), float)
        change = float(np.abs(new - self.scale).max())
        self.scale = new
        return change

    def _init_mags(self, values: gtsam.Values, biases: np.ndarray) -> float:
        """Guess s and M, pick keys and priors; return the yaw turning the mean field north.

        Candidates: the configured values and a plain ellipsoid fit; the one whose corrected
        readings, turned into the world with the stage-one rotations, scatter least wins.
        """
        yaw = 0.0
        rots = np.array([values.atRot3(R(k)).matrix() for k in range(self.n_kf)])
        for m in self.mags:
            est = set(m.cfg.effective_estimate)
            if m.cfg.field_unset and m.cfg.field_note() not in self.notes:
                self.notes.append(m.cfg.field_note())
            s_cfg = np.asarray(m.cfg.param("hard_iron"), float)
            m_cfg = np.asarray(m.cfg.param("soft_iron"), float)
            idx, d_r = mag.gyro_delta_rotations(self.t_kf, self.t, self._rates(biases),
                                                np.zeros(3), m.t)
            r_s = np.einsum("nab,nbc->nac", rots[idx], d_r) @ m.r_is
            up = r_s[:, 2, :]
            candidates = [(s_cfg, m_cfg)]
            try:
                start = mag.fit_ellipsoid(m.z)
                candidates.append((start.hard_iron if "hard_iron" in est else s_cfg,
                                   start.soft_iron if "soft_iron" in est else m_cfg))
            except ValueError:
                pass
            scores = [_world_scatter(r_s, m.z, s0, m0)
                      if np.linalg.cond(m0) <= self.opt.max_soft_iron_condition else np.inf
                      for s0, m0 in candidates]
            scores[0] = min(scores[0], np.inf)  # the configured guess always stays a candidate
            s0, m0 = candidates[int(np.argmin(scores))]
            norm = float(np.median(np.linalg.norm(m.z - s0, axis=1)))
            b0 = mag.corrected_field(m.z, s0, m0)
            if "soft_iron" in est and "field" in est:  # scale gauge: |h| = median |z − s|
                m0 = m0 * float(np.median(np.linalg.norm(b0, axis=1))) / norm
                b0 = mag.corrected_field(m.z, s0, m0)
            else:
                norm = float(np.median(np.linalg.norm(b0, axis=1)))
            m.fit = mag.TiltFit(hard_iron=s0, soft_iron=m0, field_norm=norm,
                                field_up=float(np.median((b0 * up).sum(1))),
                                inliers=np.ones(len(m.z), dtype=bool))
            m.keep = m.fit.inliers.copy()
            m.prior = mag.prior_sigmas(m.fit.field_norm)
            world = np.einsum("nab,nb->na", r_s, b0)
            heading = float(np.median(np.arctan2(world[:, 0], world[:, 1])))
            h_cfg = np.asarray(m.cfg.param("field"), float)
            if m.index == 0:
                yaw = heading if "field" in est else float(
                    heading - np.arctan2(h_cfg[0], h_cfg[1]))
            if "field" in est:  # the mean field in the world turned by the first one's yaw
                h0 = gtsam.Rot3.Rz(yaw).matrix() @ np.median(world, axis=0)
                h0 *= m.fit.field_norm / np.linalg.norm(h0)
            else:
                h0 = h_cfg
            i = m.index
            m.params = mag.MagParams(
                hard_iron_key=H(i) if "hard_iron" in est else None,
                soft_iron_key=M(i) if "soft_iron" in est else None,
                field_key=F(i) if "field" in est else None,
                hard_iron=s_cfg, soft_iron=m_cfg, field=h_cfg)
            m.init = (s0, m0, h0)
        return yaw

    def _full_values(self, stage_one: gtsam.Values, biases: np.ndarray,
                     yaw: float) -> gtsam.Values:
        turn = gtsam.Rot3.Rz(yaw)
        values = gtsam.Values()
        for k in range(self.n_kf):
            values.insert(R(k), turn.compose(stage_one.atRot3(R(k))))
        for j in range(self.n_bias):
            values.insert(B(j), biases[j])
        if self.estimate_scale:
            values.insert(S(0), self.scale.copy())
        for m in self.mags:
            s0, m0, h0 = m.init
            if m.params.hard_iron_key is not None:
                values.insert(m.params.hard_iron_key, np.asarray(s0, float))
            if m.params.soft_iron_key is not None:
                values.insert(m.params.soft_iron_key, np.asarray(m0, float).reshape(9))
            if m.params.field_key is not None:
                values.insert(m.params.field_key, np.asarray(h0, float))
        return values

    def _full_graph(self, biases: np.ndarray, rot0: np.ndarray) -> gtsam.NonlinearFactorGraph:
        graph = gtsam.NonlinearFactorGraph()
        self._imu_factors(graph, biases)
        if not self.mags:
            self._yaw_prior(graph, rot0)
        for m in self.mags:
            self._mag_factors(graph, m, biases)
        return graph

    def _all_mag_errors(self, m: _Mag, values: gtsam.Values, biases: np.ndarray) -> np.ndarray:
        """Return prediction − reading of every reading (kept or not), (n, 3)."""
        idx, d_r = mag.gyro_delta_rotations(self.t_kf, self.t, self._rates(biases),
                                            np.zeros(3), m.t)
        chunks = mag.make_chunks([R(k) for k in range(self.n_kf)], idx, d_r, m.z, 1.0, m.r_is,
                                 chunk=4096)
        rows, err = mag.chunk_residuals(chunks, m.params, values)
        out = np.full_like(m.z, np.nan)
        out[rows] = err
        return out

    def _regate(self, values: gtsam.Values, biases: np.ndarray) -> bool:
        """Re-estimate reading sigmas and disturbance gates from residuals; tell if any changed."""
        changed = False
        for m in self.mags:
            err = self._all_mag_errors(m, values, biases)
            comp = err[m.keep & np.all(np.isfinite(err), axis=1)]
            if len(comp) < self.opt.min_mag_readings:
                raise SolveError(f"magnetometer {m.data.name!r} ({m.data.source}): the solve "
                                 f"lost the field (too few usable readings)")
            robust_sd = float(1.4826 * np.median(np.abs(comp - np.median(comp, axis=0))))
            if m.cfg.noise.get("mag") is None and robust_sd > 0:
                if abs(robust_sd / m.sigma - 1.0) > 0.1:
                    changed = True
                m.sigma = robust_sd
            bound = self.opt.mag_gate_sigmas * max(robust_sd, m.sigma)
            centre = np.nanmedian(comp, axis=0)  # an unsolved offset is not a disturbance
            keep = np.linalg.norm(err - centre, axis=1) <= bound
            if keep.sum() < self.opt.min_mag_readings:
                raise SolveError(
                    f"magnetometer {m.data.name!r} ({m.data.source}): only {int(keep.sum())} "
                    f"of {len(keep)} readings fit one field; the log may be magnetically "
                    f"disturbed throughout, or the sensor not turned through enough "
                    f"orientations")
            if np.count_nonzero(keep != m.keep) > max(2, 0.005 * len(keep)):
                changed = True
            m.keep = keep
        return changed

    def solve(self) -> Solution:
        """Run the stages and return the Solution."""
        start = time.perf_counter()
        stage_one, biases = self._stage_one()
        self.scale_sigma = self._scale_sigma(stage_one) if self.estimate_scale else None
        self.estimate_scale = self.estimate_scale and self.opt.joint_gyro_scale
        if not self.mags:
            graph, result = self._full_graph(biases, stage_one.atRot3(R(0)).matrix()), stage_one
            self.notes.append("no magnetometer: world yaw pinned at the first keyframe")
        else:
            yaw = self._init_mags(stage_one, biases)
            result = self._full_values(stage_one, biases, yaw)
            self.initial_values = result
            self._regate(result, biases)
            for npass in range(self.opt.max_passes):
                graph = self._full_graph(biases, result.atRot3(R(0)).matrix())
                result = self._optimize(graph, result, f"full attitude graph, pass {npass + 1}")
                new_biases = self._bias_series(result)
                # rotation error the old nominal bias and scale leave in the readings' ΔR
                drift = (np.abs(new_biases - biases).max()
                         + self._take_scale(result) * self.max_rate) * self.kf_dt
                stale = drift > self.opt.stale_rotation_rad
                biases = new_biases
                regated = self._regate(result, biases)
                self.pass_log.append((bool(stale), bool(regated)))
                if not regated and not stale:
                    break
            else:
                graph = self._full_graph(biases, result.atRot3(R(0)).matrix())
            for m in self.mags:
                rejected = int(np.count_nonzero(~m.keep))
                if rejected:
                    self.notes.append(
                        f"{m.data.name}: {rejected} of {len(m.keep)} readings rejected as "
                        f"magnetic disturbance (residual above {self.opt.mag_gate_sigmas:g} "
                        f"sigma)")
                if m.cfg.noise.get("mag") is None:
                    self.notes.append(f"{m.data.name}: reading sigma {m.sigma:.3g} {m.unit} "
                                      f"estimated from residuals (noise.mag not set)")
        seconds = time.perf_counter() - start
        self.progress("covariances", None)
        self.biases = biases
        return self._extract(graph, result, seconds)


    # --- extraction ---------------------------------------------------------------------------

    def _extract(self, graph: gtsam.NonlinearFactorGraph, result: gtsam.Values,
                 seconds: float) -> Solution:
        try:
            marginals = gtsam.Marginals(graph, result)
        except RuntimeError as err:
            why = (str(err).strip().splitlines() or [type(err).__name__])[0]
            raise SolveError(f"attitude-only solve: the covariances are singular ({why}); the "
                             f"log does not observe every estimated parameter: turn the sensor "
                             f"through more orientations or estimate fewer") from None
        params = self._imu_params(result, marginals)
        extras: dict[str, object] = {"pipeline": "attitude-only",
                                     "mag_reading_sigma": {m.data.name: m.sigma
                                                           for m in self.mags}}
        spreads: dict[str, dict[str, object]] = {}
        for m in self.mags:
            params.extend(self._mag_params(m, result, marginals))
            s, mm, _ = m.params.values_from(result)
            corrected = mag.corrected_field(m.z, s, mm)
            spreads[m.data.name] = {
                **mag.spread_summary(m.t, m.z, corrected, m.keep),
                "initial_guess": mag.norm_spread(mag.corrected_field(
                    m.z[m.keep], m.fit.hard_iron, m.fit.soft_iron)),
                "after_1s_means": _windowed_spread(m.t[m.keep], corrected[m.keep]),
            }
        if spreads:
            first = spreads[self.mags[0].data.name]
            extras["field_norm_spread_before"] = first["before"]
            extras["field_norm_spread_after"] = first["after"]
            extras["field_norm_spread"] = spreads
        summary = SolverSummary(
            iterations=self.iterations,
            initial_error=float(graph.error(self.initial_values)) if self.initial_values
            is not None else float("nan"),
            final_error=float(graph.error(result)), seconds=seconds,
            converged=self.iterations < (self.config.solver.max_iterations * 3
                                         if self.config else 300),
            n_keyframes=self.n_kf, n_factors=int(graph.size()),
            method="LevenbergMarquardt (attitude-only graph)")
        residuals = {self.imu.name: self._imu_residuals(graph, result)}
        for m in self.mags:
            residuals[m.data.name] = self._mag_residuals(m, result)
        for p in params:
            if p.estimated and p.observable is False:
                self.notes.append(f"{p.key} is barely observable in this log: its posterior "
                                  f"sigma is not clearly below the prior; turn the sensor "
                                  f"through more orientations")
        notes = [*self.notes,
                 "attitude-only graph (no GNSS or pose): positions are not estimated; the "
                 "world frame is gravity-aligned with y towards magnetic north"]
        return Solution(params=params, trajectory=self._trajectory(result, marginals),
                        residuals=residuals, solver=summary, datum=None,
                        bias_series=self._bias_table(result, marginals), notes=notes,
                        correlations=self._correlations(result, marginals), extras=extras)

    def _imu_params(self, result: gtsam.Values, marginals: gtsam.Marginals) -> list[ParamEstimate]:
        keys = gtsam.KeyVector([B(j) for j in range(self.n_bias)])
        joint = marginals.jointMarginalCovariance(keys).fullMatrix()
        avg = np.kron(np.full((1, self.n_bias), 1.0 / self.n_bias), np.eye(3))
        mean = self._bias_series(result).mean(axis=0)
        sigma = np.sqrt(np.diag(avg @ joint @ avg.T))
        name = self.imu.name
        spec = SPECS[SensorKind.IMU]
        prior = np.asarray(spec.param("gyro_bias").prior_sigma, float)
        est = ParamEstimate(name, "gyro_bias", mean, sigma, "rad/s", True, prior_sigma=prior,
                            observable=bool(np.all(sigma < 0.5 * prior)),
                            note=f"mean of {self.n_bias} bias node(s), "
                                 f"{self.opt.bias_interval_s:g} s apart")
        fixed = [ParamEstimate(name, p, np.asarray(self.imu_cfg.param(p), float), None,
                               spec.param(p).unit, False,
                               note="not estimated by the attitude-only graph")
                 for p in ("accel_bias", "rotation_rpy")]
        if self.scale_sigma is not None:
            if self.estimate_scale:
                sig = np.sqrt(np.diag(marginals.marginalCovariance(S(0))))
            else:
                sig = self.scale_sigma
            prior_s = np.full(3, self.opt.gyro_scale_prior_sigma)
            held = ["xyz"[i] for i in range(3) if not self.scale_axes[i]]
            sig = np.where(self.scale_axes, sig, 0.0)
            obs = bool(np.all(sig[self.scale_axes] < 0.5 * prior_s[self.scale_axes]))
            note = "true rate = gyro_scale ∘ (reading − gyro_bias)"
            if held:
                values = ", ".join(f"{self.scale[i]:g}" for i in range(3) if not self.scale_axes[i])
                note += (f"; held at {values} on {', '.join(held)}: the log turns less than "
                         f"{self.opt.gyro_scale_min_turn_rad / (2 * np.pi):g} full turns about "
                         f"{'it' if len(held) == 1 else 'them'}")
            if not obs:
                note += "; barely observable: rotate about every axis"
            if self.scale_axes.any():
                fixed.insert(0, ParamEstimate(name, "gyro_scale", self.scale.copy(), sig, "1",
                                              True, prior_sigma=prior_s, observable=obs,
                                              note=note))
            else:
                fixed.insert(0, ParamEstimate(name, "gyro_scale", self.scale.copy(), None, "1",
                                              False, note=note))
        else:
            fixed.insert(0, ParamEstimate(name, "gyro_scale", self.scale.copy(), None, "1", False,
                                          note="held at its configured value (add gyro_scale "
                                               "to estimate: to calibrate it)"))
        return [est, *fixed]

    def _mag_params(self, m: _Mag, result: gtsam.Values,
                    marginals: gtsam.Marginals) -> list[ParamEstimate]:
        out = []
        s, mm, h = m.params.values_from(result)
        for name, key, value in (("hard_iron", m.params.hard_iron_key, s),
                                 ("soft_iron", m.params.soft_iron_key, mm),
                                 ("field", m.params.field_key, h)):
            unit = "1" if name == "soft_iron" else m.unit
            if key is None:
                out.append(ParamEstimate(m.data.name, name, value, None, unit, False,
                                         note="held fixed at the configured value"))
                continue
            cov = marginals.marginalCovariance(key)
            sigma = np.sqrt(np.clip(np.diag(cov), 0, None)).reshape(value.shape)
            prior = m.prior[name].reshape(value.shape)
            note = ""
            observable = bool(np.all(sigma < 0.5 * prior))
            if name == "field":
                note = ("east component fixed to 0 (world yaw is unobservable without a "
                        "position source)")
                if m.params.soft_iron_key is not None:
                    note += (f"; norm fixed to {m.fit.field_norm:.6g} {m.unit}, the median "
                             f"reading norm after hard-iron removal (only M·|h| is observable)")
                observable = bool(np.all(sigma[1:] < 0.5 * prior[1:]))
            if not observable:
                note = (note + "; " if note else "") + (
                    f"{name} is barely observable in this log: turn the sensor through more "
                    f"orientations")
            out.append(ParamEstimate(m.data.name, name, value, sigma, unit, True,
                                     prior_sigma=prior, observable=observable, note=note))
        return out

    def _correlations(self, result: gtsam.Values,
                      marginals: gtsam.Marginals) -> list[tuple[str, str, float]]:
        labels: list[str] = []
        keys: list[int] = []
        for m in self.mags:
            for name, key, n in (("hard_iron", m.params.hard_iron_key, 3),
                                 ("soft_iron", m.params.soft_iron_key, 9),
                                 ("field", m.params.field_key, 3)):
                if key is not None:
                    keys.append(key)
                    labels.extend(f"{m.data.name}.{name}[{i}]" for i in range(n))
        if len(keys) < 2:
            return []
        cov = marginals.jointMarginalCovariance(gtsam.KeyVector(keys)).fullMatrix()
        sd = np.sqrt(np.clip(np.diag(cov), 1e-300, None))
        corr = cov / np.outer(sd, sd)
        out = []
        for i in range(len(labels)):
            for j in range(i + 1, len(labels)):
                same = labels[i].split("[")[0] == labels[j].split("[")[0]
                if not same and abs(corr[i, j]) > 0.9 and sd[i] > 1e-9 * (1 + sd.max()) \
                        and sd[j] > 1e-9 * (1 + sd.max()):
                    out.append((labels[i], labels[j], float(corr[i, j])))
        return out

    def _trajectory(self, result: gtsam.Values, marginals: gtsam.Marginals) -> pd.DataFrame:
        quats = []
        for k in range(self.n_kf):
            q = (result.atRot3(R(k)) .compose(gtsam.Rot3(self.r_bi.T))).toQuaternion()
            quats.append((q.w(), q.x(), q.y(), q.z()))
        q = np.array(quats)
        t_ns = self.t0_ns + np.round(self.t_kf * 1e9).astype(np.int64)
        nan = np.full(self.n_kf, np.nan)
        return pd.DataFrame({"t": t_ns * 1e-9, "t_ns": t_ns, "x": nan, "y": nan, "z": nan,
                             "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2], "qz": q[:, 3]})

    def _bias_table(self, result: gtsam.Values, marginals: gtsam.Marginals) -> pd.DataFrame:
        b = self._bias_series(result)
        sig = np.array([np.sqrt(np.diag(marginals.marginalCovariance(B(j))))
                        for j in range(self.n_bias)])
        t = self.t0_ns * 1e-9 + (np.arange(self.n_bias) + 0.5) * self.opt.bias_interval_s
        cols = {"t": np.minimum(t, self.t0_ns * 1e-9 + self.t[-1])}
        for i, a in enumerate("xyz"):
            cols[f"gyro_bias_{a}"] = b[:, i]
            cols[f"sigma_gyro_bias_{a}"] = sig[:, i]
        return pd.DataFrame(cols)

    def _imu_residuals(self, graph: gtsam.NonlinearFactorGraph,
                       result: gtsam.Values) -> SensorResiduals:
        up = np.array([0.0, 0.0, 1.0])
        tilt, white, down = [], [], []
        for k, (a, sigma) in enumerate(self.kf_accel):
            rot = result.atRot3(R(k)).matrix()
            pred = rot.T @ up
            meas = a / np.linalg.norm(a)
            err = np.cross(meas, pred)  # small-angle tilt error, rad, body frame
            tilt.append(err)
            white.append(err / sigma)
            down.append(np.linalg.norm(err) / sigma > self.opt.tilt_huber_k)
        tilt_a, white_a = np.array(tilt), np.array(white)
        t_ns = self.t0_ns + np.round(self.t_kf * 1e9).astype(np.int64)
        table = pd.DataFrame({"t_ns": t_ns})
        for i, a in enumerate("xyz"):
            table[f"tilt_{a}"] = tilt_a[:, i]
        for i, a in enumerate("xyz"):
            table[f"w_tilt_{a}"] = white_a[:, i]
        table["downweighted"] = np.array(down)
        return SensorResiduals(self.imu.name, "imu", ("tilt_x", "tilt_y", "tilt_z"),
                               ("rad", "rad", "rad"), table, int(np.sum(down)))

    def _mag_residuals(self, m: _Mag, result: gtsam.Values) -> SensorResiduals:
        err = self._all_mag_errors(m, result, self.biases)
        white = err / m.sigma
        table = pd.DataFrame({"t_ns": self.t0_ns + np.round(m.t * 1e9).astype(np.int64)})
        for i, a in enumerate("xyz"):  # component names as the vehicle graph's
            table[a] = err[:, i]
        for i, a in enumerate("xyz"):
            table[f"w_{a}"] = white[:, i]
        k = m.chunks[0].robust_k if m.chunks else None
        down = (np.linalg.norm(white, axis=1) > k) & m.keep if k else np.zeros(len(err), bool)
        table["downweighted"] = down
        table["outlier"] = ~m.keep
        return SensorResiduals(m.data.name, "magnetometer", ("x", "y", "z"),
                               (m.unit,) * 3, table, int(down.sum()))


def calibrate_attitude(stream: MeasurementStream, config: Config | None = None,
                       progress: Progress | None = None,
                       options: AttitudeOptions | None = None) -> Solution:
    """Calibrate gyro bias and magnetometer hard/soft iron from IMU + magnetometer alone."""
    problem = _Problem(stream, config, options or AttitudeOptions(), progress)
    return problem.solve()


def check_inputs(stream: MeasurementStream, config: Config | None = None) -> list[str]:
    """Run the attitude-only graph's input checks without solving; return its notes so far.

    Raises SolveError as :func:`calibrate_attitude` would (IMU count, samples, magnetometers).
    """
    return list(_Problem(stream, config, AttitudeOptions(), None).notes)
