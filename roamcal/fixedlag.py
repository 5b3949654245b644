"""Replay a log through a fixed-lag smoother, as the vehicle's own real-time tracker would run.

The keyframes, IMU preintegration and odometry pieces are the batch graph's
(:class:`roamcal.graph.VehicleGraph`), built with the calibration fixed. Keyframe k arrives
with everything recorded up to its time and adds, as C++ factors only (no Python callbacks in
the smoother):

* the CombinedImuFactor of interval k-1 → k (biases stay time-varying);
* the interval's odometry, integrated with the calibrated model into a planar motion of the
  odometer frame, as a BetweenFactorPose3 (forward/lateral/vertical and yaw from the readings'
  sigmas; roll and pitch left loose, as the batch model does);
* the GNSS fixes at keyframe k (GPSFactorArm, robust kernel as configured);
* the magnetometer readings of interval k-1, corrected with the calibration and averaged onto
  the nearer of its two keyframes (MagPoseFactorPose3).

GTSAM's IncrementalFixedLagSmoother (iSAM2) or BatchFixedLagSmoother keeps ``lag_s`` seconds
of keyframes and marginalises older ones. The *causal* estimate of keyframe k is the one right
after update k; the *smoothed* one is a keyframe's last estimate before it leaves the window.
Per-update latency covers building the keyframe's factors, the update and reading the estimate.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import gtsam
import numpy as np
import pandas as pd
from gtsam.symbol_shorthand import B, V, X

from roamcal import geometry as geo
from roamcal import graph as gr
from roamcal import solve as sv
from roamcal.errors import RoamcalError
from roamcal.models import factors as fx
from roamcal.models import gnss as gnss_model
from roamcal.solution import Solution, SolverSummary

Progress = Callable[[str, float | None], None]

SMOOTHERS = ("incremental", "batch")
SMOOTHER_NAMES = {"incremental": "IncrementalFixedLagSmoother (iSAM2)",
                  "batch": "BatchFixedLagSmoother"}
LOOSE_TILT_RAD = 0.1  # sigma on the odometer's relative roll/pitch (the model says nothing)
PRIOR_SIGMAS = np.array([0.05, 0.05, 0.2, 1.0, 1.0, 1.0])  # first pose: rot (rad), pos (m)
PRIOR_VEL_MPS = 0.5


@dataclass
class FixedLagResult:
    """Causal and smoothed tracks at the keyframes, latencies, and departure from the batch."""

    causal: pd.DataFrame
    smoothed: pd.DataFrame
    latency_ms: np.ndarray
    lag_s: float
    smoother: str
    departure: dict[str, float] = field(default_factory=dict)
    values: gtsam.Values | None = None  # the smoothed states (X, V, B per keyframe)

    def latency_stats(self) -> dict[str, float]:
        """Return p50, p99 and max per-update latency in milliseconds."""
        lat = self.latency_ms
        return {"updates": len(lat), "p50_ms": float(np.percentile(lat, 50)),
                "p99_ms": float(np.percentile(lat, 99)), "max_ms": float(lat.max()),
                "mean_ms": float(lat.mean())}


# ----------------------------------------------------------------------------- factors


@dataclass
class _Interval:
    """Per-interval odometry measurements: relative base pose and its noise model."""

    between: dict[int, tuple[gtsam.Pose3, gtsam.noiseModel.Base]]


def _odometry_factors(vg: gr.VehicleGraph) -> list[dict[int, gtsam.NoiseModelFactor]]:
    """Return, per odometry sensor, interval k → BetweenFactorPose3(X(k), X(k+1))."""
    out = []
    for s in vg.py_sensors:
        if isinstance(s, gr.MagSensor):
            continue
        v, w, dv, dw = s.twist(np.zeros(vg.layout.dim))
        delta, _ = fx.preintegrate_twist(s.pieces, v, w, dv, dw)
        sd = np.sqrt(fx.twist_variance(s.pieces, s.sigma))  # speed, lateral, vertical, yaw
        ok = s.pieces.covered & np.all(sd > 0, axis=1)
        t_bs = gtsam.Pose3(gtsam.Rot3(s.r_bs), s.t_bs)
        ad = t_bs.AdjointMap()
        inv = t_bs.inverse()
        facs: dict[int, gtsam.NoiseModelFactor] = {}
        for k in np.flatnonzero(ok).tolist():
            d = delta[k]
            rel_s = gtsam.Pose3(gtsam.Rot3.Yaw(float(d[2])), np.array([d[0], d[1], 0.0]))
            rel_b = t_bs.compose(rel_s).compose(inv)
            sig = np.array([LOOSE_TILT_RAD, LOOSE_TILT_RAD, sd[k, 3], sd[k, 0], sd[k, 1],
                            sd[k, 2]])
            cov = ad @ np.diag(sig ** 2) @ ad.T
            model = gtsam.noiseModel.Gaussian.Covariance(cov)
            facs[k] = gtsam.BetweenFactorPose3(X(k), X(k + 1), rel_b, model)
        out.append(facs)
    return out


def _mag_factors(vg: gr.VehicleGraph) -> dict[int, list[gtsam.NoiseModelFactor]]:
    """Return interval k → magnetometer factors on X(k)/X(k+1) (readings averaged per key)."""
    out: dict[int, list[gtsam.NoiseModelFactor]] = {}
    for s in vg.py_sensors:
        if not isinstance(s, gr.MagSensor):
            continue
        p = s.params(np.zeros(vg.layout.dim))
        h = np.asarray(p["field"], float)
        norm = float(np.linalg.norm(h))
        if norm <= 0:
            continue
        u = np.linalg.solve(p["soft_iron"], (s.z - p["hard_iron"]).T).T  # = R_Sᵀ h per reading
        late = (s.frac > 0.5).astype(np.int64)
        group = 2 * s.interval + late  # (interval, nearer end): all known at its end keyframe
        sensor = gtsam.Pose3(gtsam.Rot3(s.r_bs), np.zeros(3))
        n_grp = 2 * vg.n_keyframes
        sums = np.zeros((n_grp, 3))
        np.add.at(sums, group, u)
        cnt = np.bincount(group, minlength=n_grp)
        sig = float(np.max(np.abs(np.linalg.inv(p["soft_iron"])))) * float(s.sigma)
        for j in np.flatnonzero(cnt).tolist():
            interval, target = j // 2, j // 2 + j % 2
            model = gtsam.noiseModel.Isotropic.Sigma(3, sig / np.sqrt(cnt[j]))
            f = gtsam.MagPoseFactorPose3(X(target), sums[j] / cnt[j], norm, h / norm,
                                         np.zeros(3), model, sensor)
            out.setdefault(interval + 1, []).append(f)
    return out


def _gnss_factors(vg: gr.VehicleGraph) -> dict[int, list[gtsam.NoiseModelFactor]]:
    """Return keyframe k → GPS factors of the fixes at k (lever arm fixed)."""
    out: dict[int, list[gtsam.NoiseModelFactor]] = {}
    for gi, kidx in zip(vg.inputs.gnss, vg.gnss_keyframes, strict=True):
        lk = vg.lever_keys.get(gi.name)
        lever = vg.values.atPoint3(lk) if lk is not None else gi.lever_arm
        g = gtsam.NonlinearFactorGraph()
        gnss_model.add_factors(g, [X(int(k)) for k in kidx], gi.enu, gi.sigma, gi.robust,
                               gi.robust_k, None, np.asarray(lever, float))
        for i, k in enumerate(kidx.tolist()):
            out.setdefault(int(k), []).append(g.at(i))
    return out


def _pose_factors(vg: gr.VehicleGraph) -> dict[int, list[gtsam.NoiseModelFactor]]:
    """Return keyframe k → absolute-pose factors at k."""
    from roamcal.models import pose as pose_model

    out: dict[int, list[gtsam.NoiseModelFactor]] = {}
    t_key = vg.inputs.t_key
    for _name, ts, vals, sig, c in vg.inputs.poses:
        kidx = gr.key_index(t_key, ts)
        near = np.abs(t_key[kidx] - ts) < 2e-3
        t_bs = gtsam.Pose3(gtsam.Rot3(geo.rpy_to_matrix(np.asarray(c.rotation_rpy))),
                           np.asarray(c.position, float))
        g = gtsam.NonlinearFactorGraph()
        keys = [int(k) for k in kidx[near]]
        pose_model.add_factors(g, [X(k) for k in keys], vals[near], sig[near], t_bs)
        for i, k in enumerate(keys):
            out.setdefault(k, []).append(g.at(i))
    return out


def _imu_factor(vg: gr.VehicleGraph, k: int) -> gtsam.NonlinearFactor:
    """Return the CombinedImuFactor of interval k → k+1 (the batch graph's preintegration)."""
    return gtsam.CombinedImuFactor(X(k), V(k), X(k + 1), V(k + 1), B(k), B(k + 1), vg.pim[k])


def _bias_prior(vg: gr.VehicleGraph) -> gtsam.NonlinearFactor:
    """Return the batch graph's prior on B(0) (the one PriorFactorConstantBias)."""
    for i in range(vg.nonlinear.size()):
        f = vg.nonlinear.at(i)
        if isinstance(f, gtsam.PriorFactorConstantBias):
            return f
    raise RoamcalError("the vehicle graph has no IMU bias prior")


# ----------------------------------------------------------------------------- replay


def start_state(vg: gr.VehicleGraph, settle_s: float = 2.0) -> tuple[gtsam.Pose3, np.ndarray]:
    """Return the first keyframe's pose and velocity for the smoother's prior.

    The initial guess is least reliable at the log's first keyframe (its heading comes from
    smoothed GNSS course, which has no past there), so the rotation is taken ``settle_s`` later
    and carried back with the gyro's preintegrated rotations; the position keeps the guessed
    antenna position with the corrected rotation. This is the tracker's initialisation: it
    uses the first two seconds of data once (the guess smooths the fixes over 2 s).
    """
    t_key = vg.inputs.t_key
    k1 = int(min(np.searchsorted(t_key, t_key[0] + settle_s), vg.n_keyframes - 1))
    rot = vg.values.atPose3(X(k1)).rotation()
    for k in range(k1 - 1, -1, -1):
        rot = rot.compose(vg.pim[k].deltaRij().inverse())
    p0 = vg.values.atPose3(X(0))
    lever = vg.inputs.gnss[0].lever_arm if vg.inputs.gnss else np.zeros(3)
    antenna = p0.translation() + p0.rotation().matrix() @ lever
    pos = antenna - rot.matrix() @ lever
    return gtsam.Pose3(rot, pos), vg.values.atVector(V(0))


def _smoother(kind: str, lag_s: float) -> gtsam.FixedLagSmoother:
    """Return GTSAM's fixed-lag smoother of that kind."""
    if kind == "incremental":
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(0.01)
        params.relinearizeSkip = 1
        params.setFactorization("QR")
        return gtsam.IncrementalFixedLagSmoother(lag_s, params)
    if kind == "batch":
        lm = gtsam.LevenbergMarquardtParams()
        lm.setLinearSolverType("MULTIFRONTAL_QR")  # Cholesky fails on the stiff bias chain
        lm.setMaxIterations(5)  # ROAMFREE's real-time tracker: 5 iterations per update
        return gtsam.BatchFixedLagSmoother(lag_s, lm)
    raise RoamcalError(f"unknown smoother {kind!r}; expected one of {', '.join(SMOOTHERS)}")


def _estimate(sm: gtsam.FixedLagSmoother, k: int) -> tuple[gtsam.Pose3, np.ndarray,
                                                           gtsam.imuBias.ConstantBias]:
    """Return the smoother's current pose, velocity and bias of keyframe k."""
    return (sm.calculateEstimatePose3(X(k)), sm.calculateEstimateVector(V(k)),
            sm.calculateEstimateConstantBias(B(k)))


def replay(vg: gr.VehicleGraph, *, lag_s: float = 5.0, smoother: str = "incremental",
           batch: pd.DataFrame | None = None, progress: Progress | None = None,
           start: gtsam.Values | None = None, sigmas: bool = True) -> FixedLagResult:
    """Replay the keyframes in time order through a fixed-lag smoother (see module docstring).

    The first keyframe's prior comes from the initial guess (:func:`start_state`), or from
    ``start`` when given. ``batch`` (a trajectory table at the same keyframes) yields the
    departure; ``sigmas`` adds per-keyframe position sigmas (not counted in the latency).
    """
    if lag_s <= 0:
        raise RoamcalError(f"--lag {lag_s:g}: expected a positive number of seconds")
    t_key = vg.inputs.t_key
    n = vg.n_keyframes
    odo = _odometry_factors(vg)
    mag = _mag_factors(vg)
    fixes = _gnss_factors(vg)
    for k, fs in _pose_factors(vg).items():
        fixes.setdefault(k, []).extend(fs)
    init = start if start is not None else vg.values
    sm = _smoother(smoother, lag_s)
    rot_c = np.empty((n, 3, 3))
    pos_c = np.empty((n, 3))
    vel_c = np.empty((n, 3))
    rot_s = np.empty((n, 3, 3))
    pos_s = np.empty((n, 3))
    vel_s = np.empty((n, 3))
    bias_s: list[gtsam.imuBias.ConstantBias | None] = [None] * n
    sig_c = np.full((n, 3), np.nan)
    sig_s = np.full((n, 3), np.nan)
    with_sigma = sigmas and hasattr(sm, "marginalCovariance")

    def sigma(k: int, rot: np.ndarray) -> np.ndarray:
        c = sm.marginalCovariance(X(k))[3:, 3:]
        return np.sqrt(np.maximum(np.diag(rot @ c @ rot.T), 0.0))

    latency = np.empty(max(n - 1, 1))
    lo = 0  # oldest keyframe whose smoothed estimate is not final yet

    def keep(k: int, pose: gtsam.Pose3, vel: np.ndarray, bias: gtsam.imuBias.ConstantBias
             ) -> None:
        rot_s[k] = pose.rotation().matrix()
        pos_s[k] = pose.translation()
        if with_sigma:
            sig_s[k] = sigma(k, rot_s[k])
        vel_s[k] = vel
        bias_s[k] = bias

    # keyframe 0: priors from the initial guess
    g = gtsam.NonlinearFactorGraph()
    v = gtsam.Values()
    ts = gtsam.FixedLagSmootherKeyTimestampMap()
    if start is not None:
        p0, v0 = init.atPose3(X(0)), init.atVector(V(0))
    else:
        p0, v0 = start_state(vg)
    b0 = init.atConstantBias(B(0))
    g.add(gtsam.PriorFactorPose3(X(0), p0, gtsam.noiseModel.Diagonal.Sigmas(PRIOR_SIGMAS)))
    g.add(gtsam.PriorFactorVector(V(0), v0, gtsam.noiseModel.Isotropic.Sigma(3, PRIOR_VEL_MPS)))
    g.add(_bias_prior(vg))
    for f in fixes.get(0, []):
        g.add(f)
    for key, val in ((X(0), p0), (V(0), v0), (B(0), b0)):
        v.insert(key, val)
        ts.insert((key, float(t_key[0])))
    sm.update(g, v, ts)
    pose, vel, bias = _estimate(sm, 0)
    rot_c[0], pos_c[0], vel_c[0] = pose.rotation().matrix(), pose.translation(), vel
    keep(0, pose, vel, bias)
    for k in range(1, n):
        tic = time.perf_counter()
        g = gtsam.NonlinearFactorGraph()
        v = gtsam.Values()
        ts = gtsam.FixedLagSmootherKeyTimestampMap()
        g.add(_imu_factor(vg, k - 1))
        for facs in odo:
            f = facs.get(k - 1)
            if f is not None:
                g.add(f)
        for f in fixes.get(k, []):
            g.add(f)
        for f in mag.get(k, []):
            g.add(f)
        pred = vg.pim[k - 1].predict(gtsam.NavState(pose, vel), bias)
        for key, val in ((X(k), pred.pose()), (V(k), pred.velocity()), (B(k), bias)):
            v.insert(key, val)
            ts.insert((key, float(t_key[k])))
        sm.update(g, v, ts)
        pose, vel, bias = _estimate(sm, k)
        latency[k - 1] = (time.perf_counter() - tic) * 1e3
        rot_c[k], pos_c[k], vel_c[k] = pose.rotation().matrix(), pose.translation(), vel
        if with_sigma:
            sig_c[k] = sigma(k, rot_c[k])
        # keyframes that leave the window at the next update: their estimate is final now
        t_next = t_key[k + 1] if k + 1 < n else np.inf
        while lo <= k and t_key[lo] < t_next - lag_s:
            keep(lo, *_estimate(sm, lo))
            lo += 1
        if progress is not None and k % 500 == 0:
            progress("fixed-lag", k / n)
    for j in range(lo, n):
        keep(j, *_estimate(sm, j))
    values = gtsam.Values()
    for k in range(n):
        values.insert(X(k), gtsam.Pose3(gtsam.Rot3(rot_s[k]), pos_s[k]))
        values.insert(V(k), vel_s[k])
        values.insert(B(k), bias_s[k])
    if with_sigma:
        sig_c[0] = sig_s[0]
    res = FixedLagResult(causal=_table(vg, rot_c, pos_c, vel_c, sig_c if with_sigma else None),
                         smoothed=_table(vg, rot_s, pos_s, vel_s,
                                         sig_s if with_sigma else None),
                         latency_ms=latency[: max(n - 1, 0)] if n > 1 else np.zeros(1),
                         lag_s=lag_s, smoother=smoother, values=values)
    if batch is not None:
        res.departure = departure(res, batch)
    return res


def _table(vg: gr.VehicleGraph, rot: np.ndarray, pos: np.ndarray, vel: np.ndarray,
           sigma: np.ndarray | None = None) -> pd.DataFrame:
    """Return a trajectory table (contract columns) of keyframe states."""
    inp = vg.inputs
    q = geo.matrix_to_quat(rot)
    lat, lon, alt = geo.enu_to_geodetic(pos, (inp.datum.lat, inp.datum.lon, inp.datum.alt))
    t_ns = inp.t0_ns + np.round(inp.t_key * 1e9).astype(np.int64)
    df = pd.DataFrame({"t": inp.t0_ns * 1e-9 + inp.t_key, "t_ns": t_ns,
                       "x": pos[:, 0], "y": pos[:, 1], "z": pos[:, 2],
                       "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2], "qz": q[:, 3],
                       "vx": vel[:, 0], "vy": vel[:, 1], "vz": vel[:, 2],
                       "lat": lat, "lon": lon, "alt": alt})
    if sigma is not None:
        df["sigma_x"], df["sigma_y"], df["sigma_z"] = sigma.T
    return df


def departure(res: FixedLagResult, batch: pd.DataFrame) -> dict[str, float]:
    """Return RMS / max distance of the causal and smoothed tracks from the batch one (m)."""
    out = {}
    b = batch[["x", "y", "z"]].to_numpy(float)
    for name, tab in (("causal", res.causal), ("smoothed", res.smoothed)):
        if len(tab) != len(b):
            t = tab["t"].to_numpy(float)
            bb = np.column_stack([np.interp(t, batch["t"], batch[a]) for a in "xyz"])
        else:
            bb = b
        d = np.linalg.norm(tab[["x", "y", "z"]].to_numpy(float) - bb, axis=1)
        dh = np.linalg.norm(tab[["x", "y"]].to_numpy(float) - bb[:, :2], axis=1)
        out[f"{name}_rms_m"] = float(np.sqrt(np.mean(d ** 2)))
        out[f"{name}_max_m"] = float(d.max())
        out[f"{name}_horizontal_rms_m"] = float(np.sqrt(np.mean(dh ** 2)))
    return out


def as_solution(res: FixedLagResult, vg: gr.VehicleGraph, batch: Solution) -> Solution:
    """Return a Solution of the smoothed fixed-lag track (residuals at its states)."""

    values = gtsam.Values(res.values)
    residuals = sv.gnss_residuals(vg, values)
    residuals.update(sv.twist_residuals(vg, values))
    residuals[vg.inputs.imu.name] = sv.imu_residuals(vg, values)
    lat = res.latency_stats()
    summary = SolverSummary(
        iterations=lat["updates"], initial_error=float("nan"),
        final_error=float(vg.nonlinear.error(values)), seconds=float(res.latency_ms.sum() / 1e3),
        converged=True, n_keyframes=vg.n_keyframes, n_factors=int(vg.nonlinear.size()),
        method=f"{SMOOTHER_NAMES[res.smoother]}, lag {res.lag_s:g} s")
    bias = sv.bias_table(vg, values)
    return Solution(params=batch.params, trajectory=res.smoothed, residuals=residuals,
                    solver=summary, datum=batch.datum, bias_series=bias,
                    notes=list(batch.notes), extras={"keyframes": vg.n_keyframes,
                                                     "latency": lat, **res.departure})
