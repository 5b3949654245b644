"""The attitude graph's factors: gyro, gravity, gyro-bias walk and priors, yaw gauge, magnetometer.

Keyframe rotations R(k) are the IMU frame in a gravity-aligned world; B(j) the gyro-bias nodes
on a random walk; S(0) the gyro scale. Each builder returns a fresh graph and the per-keyframe
gravity readings its tilt factors hold (the tilt residuals are taken from them).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, R, S

from roamcal import geomag
from roamcal import geometry as geo
from roamcal.attitude.base import AttitudeError, AttitudeOptions, Nominal, readonly
from roamcal.attitude.gyro import add_gyro_factors, preintegrate
from roamcal.attitude.initial import MagInit
from roamcal.attitude.prepare import ImuInputs, Inputs, MagInputs
from roamcal.models import magnetometer as mag
from roamcal.models import standstill
from roamcal.units import G0


@dataclass(frozen=True)
class Gravity:
    """Each keyframe's mean accelerometer (IMU frame, m/s²) and its gravity-direction sigma."""

    accel: np.ndarray  # (K, 3)
    sigma: np.ndarray  # (K,) rad


@dataclass(frozen=True)
class MagGate:
    """A magnetometer's reading sigma and which readings the graph uses (False: disturbance)."""

    sigma: float
    keep: np.ndarray  # (n,) bool


@dataclass(frozen=True)
class Built:
    """A graph and the gravity readings of its tilt factors."""

    graph: gtsam.NonlinearFactorGraph
    gravity: Gravity


def bias_series(values: gtsam.Values, n_bias: int) -> np.ndarray:
    """Return the gyro-bias nodes B(0..n_bias-1) as an (n_bias, 3) array."""
    return np.array([values.atVector(B(j)) for j in range(n_bias)])


def stage_one_graph(imu: ImuInputs, nominal: Nominal, rot0: np.ndarray,
                    options: AttitudeOptions) -> Built:
    """Return gyro + gravity with world yaw pinned at the first keyframe (rotation ``rot0``)."""
    graph = gtsam.NonlinearFactorGraph()
    gravity = add_imu_factors(graph, imu, nominal, estimate_scale=imu.scale_in_stage_one,
                              options=options)
    add_yaw_prior(graph, rot0)
    return Built(graph, gravity)


def full_graph(inputs: Inputs, nominal: Nominal, *, mags: tuple[MagInit, ...],
               gates: tuple[MagGate, ...], rot0: np.ndarray) -> Built:
    """Return the full graph: IMU factors and every magnetometer (yaw pinned if there is none)."""
    graph = gtsam.NonlinearFactorGraph()
    imu = inputs.imu
    gravity = add_imu_factors(graph, imu, nominal, estimate_scale=imu.scale_in_full,
                              options=inputs.options)
    if not inputs.mags:
        add_yaw_prior(graph, rot0)
    gauge = yaw_gauge(inputs.mags, mags)
    for m, init, gate in zip(inputs.mags, mags, gates, strict=True):
        add_mag_factors(graph, m, imu=imu, init=init, gate=gate, nominal=nominal,
                        east=m.index == gauge, options=inputs.options)
    return Built(graph, gravity)


def gravity_readings(imu: ImuInputs, nominal: Nominal, options: AttitudeOptions) -> Gravity:
    """Return each keyframe's accelerometer mean over its interval, turned into the keyframe.

    The sigma grows from the tilt floor as |a| departs from g (linear acceleration).
    """
    idx = np.searchsorted(imu.t, imu.t_kf)
    rots = geo.quat_to_matrix(geo.integrate_gyro(imu.t, imu.rates(nominal), np.zeros(3), imu.t))
    white = imu.sigma_accel * np.sqrt(1.0 / max(imu.t[1] - imu.t[0], 1e-3)) / G0
    accel, sigmas = [], []
    for k in range(imu.n_kf):
        lo = int(idx[k])
        hi = int(idx[k + 1]) if k + 1 < imu.n_kf else len(imu.t)
        hi = max(hi, lo + 1)
        rel = np.einsum("ba,nbc->nac", rots[lo], rots[lo:hi])  # R_k^T R_j
        a = np.einsum("nab,nb->na", rel, imu.accel[lo:hi]).mean(axis=0)
        an = np.linalg.norm(imu.accel[lo:hi], axis=1)
        dev = max(abs(np.linalg.norm(a) / G0 - 1.0), float(np.abs(an / G0 - 1.0).max()))
        accel.append(a)
        sigmas.append(float(np.hypot(np.hypot(options.tilt_floor_rad, white),
                                     options.tilt_gain_rad * dev)))
    return Gravity(accel=readonly(np.array(accel)), sigma=readonly(np.array(sigmas)))


def add_imu_factors(graph: gtsam.NonlinearFactorGraph, imu: ImuInputs, nominal: Nominal, *,
                    estimate_scale: bool, options: AttitudeOptions) -> Gravity:
    """Add gyro, gravity, bias random-walk and bias-prior factors; return the gravity readings."""
    pre = preintegrate(imu.t, imu.gyro, imu.t_kf, nominal.biases[imu.kf_seg[:-1]], nominal.scale)
    if np.any(pre.dt <= 0):
        k = int(np.flatnonzero(pre.dt <= 0)[0])
        raise AttitudeError(f"IMU {imu.name!r}: no gyro samples between "
                            f"{imu.t_kf[k]:.3f} s and {imu.t_kf[k + 1]:.3f} s")
    gravity = gravity_readings(imu, nominal, options)
    add_gyro_factors(graph, pre, imu.kf_seg[:-1], imu.sigma_gyro,
                     S(0) if estimate_scale else None)
    if estimate_scale:
        graph.add(gtsam.PriorFactorVector(S(0), np.ones(3), gtsam.noiseModel.Diagonal.Sigmas(
            imu.scale_prior)))
    still = standstill.detect(imu.t, imu.gyro, imu.accel, imu.sigma_gyro, imu.sigma_accel)
    standstill.add_zaru_rot3(graph, [R(k) for k in range(imu.n_kf)], imu.t_kf,
                             standstill.still_intervals(imu.t, still, imu.t_kf))  # ZARU
    up = gtsam.Unit3(np.array([0.0, 0.0, 1.0]))
    for k in range(imu.n_kf):
        noise = gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Huber.Create(options.tilt_huber_k),
            gtsam.noiseModel.Isotropic.Sigma(2, float(gravity.sigma[k])))
        graph.add(gtsam.AttitudeFactorRot3(R(k), up, noise, gtsam.Unit3(gravity.accel[k])))
    walk = imu.sigma_walk * np.sqrt(options.bias_interval_s)
    for j in range(imu.n_bias - 1):
        graph.add(gtsam.BetweenFactorPoint3(B(j), B(j + 1), np.zeros(3),
                                            gtsam.noiseModel.Isotropic.Sigma(3, walk)))
    prior = gtsam.noiseModel.Diagonal.Sigmas(imu.bias_prior_sigma)
    for j in range(imu.n_bias):
        graph.add(gtsam.PriorFactorPoint3(B(j), imu.bias_prior, prior))
    return gravity


def add_yaw_prior(graph: gtsam.NonlinearFactorGraph, rot0: np.ndarray) -> None:
    """Pin the first keyframe's world yaw (the gauge when no magnetometer fixes it)."""
    axis = rot0.T @ np.array([0.0, 0.0, 1.0])  # world z in the body tangent
    info = np.outer(axis, axis) / 1e-6 + np.eye(3) * 1e-8
    graph.add(gtsam.PriorFactorRot3(R(0), gtsam.Rot3(rot0),
                                    gtsam.noiseModel.Gaussian.Information(info)))


def yaw_gauge(mags: tuple[MagInputs, ...], inits: tuple[MagInit, ...]) -> int | None:
    """Return the magnetometer whose field's east component fixes world yaw, if any must.

    A magnetometer with a known (fixed) field already fixes yaw; otherwise the first one
    with an estimated field gets h_east = 0.
    """
    if any(i.params.field_key is None for i in inits):
        return None
    return mags[0].index if mags else None


def add_mag_factors(graph: gtsam.NonlinearFactorGraph, m: MagInputs, *, imu: ImuInputs,
                    init: MagInit, gate: MagGate, nominal: Nominal, east: bool,
                    options: AttitudeOptions) -> None:
    """Add one magnetometer's chunked factors (kept readings), priors, gauges and WMM prior."""
    idx, d_r = mag.gyro_delta_rotations(imu.t_kf, imu.t, imu.rates(nominal), np.zeros(3),
                                        m.t[gate.keep])
    mag.add_magnetometer_factors(
        graph, [R(k) for k in range(imu.n_kf)], idx, d_r, m.z[gate.keep], gate.sigma,
        params=init.params, R_BS=m.r_is, chunk=options.mag_chunk, robust_k=m.robust_k)
    params = init.params
    for name, key in (("hard_iron", params.hard_iron_key),
                      ("soft_iron", params.soft_iron_key), ("field", params.field_key)):
        if key is None:
            continue
        centre = np.asarray(m.cfg.param(name), float).reshape(-1)
        graph.add(gtsam.PriorFactorVector(key, centre,
                                          gtsam.noiseModel.Diagonal.Sigmas(init.prior[name])))
    if params.field_key is not None:
        norm = init.field_norm if params.soft_iron_key is not None else None
        if east or norm is not None:
            graph.add(mag.field_gauge_factor(params.field_key, norm, 1e-3 * gate.sigma,
                                             east=east))
        if m.earth is not None:  # the World Magnetic Model's norm and dip, loosely
            model = float(np.linalg.norm(m.earth.in_unit(m.unit)))
            graph.add(mag.field_model_factor(params.field_key, model, m.earth.dip_rad,
                                             geomag.NORM_SIGMA_FRACTION * model,
                                             geomag.DIP_SIGMA_RAD))


def mag_errors(m: MagInputs, init: MagInit, *, imu: ImuInputs, values: gtsam.Values,
               nominal: Nominal) -> np.ndarray:
    """Return prediction − reading of every reading (kept or not), (n, 3)."""
    idx, d_r = mag.gyro_delta_rotations(imu.t_kf, imu.t, imu.rates(nominal), np.zeros(3), m.t)
    chunks = mag.make_chunks([R(k) for k in range(imu.n_kf)], idx, d_r, m.z, 1.0, m.r_is,
                             chunk=4096)
    rows, err = mag.chunk_residuals(chunks, init.params, values)
    out = np.full_like(m.z, np.nan)
    out[rows] = err
    return out
