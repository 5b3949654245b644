"""Replay a log through a fixed-lag smoother, as the vehicle's own real-time tracker would run.

The keyframes, IMU preintegration and odometry pieces are the batch graph's
(:class:`roamcal.vehicle.graph.VehicleGraph`), built with the calibration fixed. Keyframe k
arrives with everything recorded up to its time and adds, as C++ factors only (no Python
callbacks in the smoother), what each sensor object gives for it:

* the CombinedImuFactor of interval k-1 → k (biases stay time-varying);
* the interval's odometry, integrated with the calibrated model into a planar motion of the
  odometer frame, as a BetweenFactorPose3 (forward/lateral/vertical and yaw from the readings'
  sigmas; roll and pitch left loose, as the batch model does);
* the GNSS fixes at keyframe k (GPSFactorArm, robust kernel as configured);
* the magnetometer readings of interval k-1, corrected with the calibration and averaged onto
  the nearer of its two keyframes (MagPoseFactorPose3).

Without an IMU (odometry as the motion model, :class:`~roamcal.models.planar.PlanarMotion`)
the keyframes hold only poses X(k): the interval's odometry BetweenFactorPose3 links them, the
level-ground prior holds roll and pitch, a loose link spans intervals no odometry covers, and
each new keyframe is predicted by composing the last estimate with its odometry motion.
Velocities are the smoothed positions' differences.

GTSAM's IncrementalFixedLagSmoother (iSAM2) or BatchFixedLagSmoother keeps ``lag_s`` seconds
of keyframes and marginalises older ones. The *causal* estimate of keyframe k is the one right
after update k; the *smoothed* one is a keyframe's last estimate before it leaves the window.
Per-update latency covers building the keyframe's factors, the update and reading the estimate.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np
import pandas as pd
from gtsam.symbol_shorthand import B, V, X

from roamcal.errors import RoamcalError
from roamcal.models.planar import finite_velocity
from roamcal.solution import Solution, SolverSummary
from roamcal.vehicle import extract as ex
from roamcal.vehicle.dead_reckoning import gauge_sigmas
from roamcal.vehicle.graph import VehicleGraph

Progress = Callable[[str, float | None], None]

SMOOTHERS = ("incremental", "batch")
SMOOTHER_NAMES = {"incremental": "IncrementalFixedLagSmoother (iSAM2)",
                  "batch": "BatchFixedLagSmoother"}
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


def update_factors(vg: VehicleGraph) -> dict[int, list[gtsam.NonlinearFactor]]:
    """Return keyframe update k → the factors every sensor contributes to it, in replay order.

    Each sensor gives its own (:meth:`~roamcal.models.sensor.Sensor.fixed_lag_factors`), its
    calibration held at the graph's values; within an update the IMU's come first, then the
    odometry's, the position fixes' and the magnetometers'.
    """
    state = vg.state(vg.values)
    out: dict[int, list[gtsam.NonlinearFactor]] = {}
    for s in sorted(vg.sensors, key=lambda s: s.LAG_GROUP):
        for k, facs in sorted(s.fixed_lag_factors(state).items()):
            out.setdefault(k, []).extend(facs)
    return out


# ----------------------------------------------------------------------------- replay


def start_state(vg: VehicleGraph, settle_s: float = 2.0) -> tuple[gtsam.Pose3, np.ndarray]:
    """Return the first keyframe's pose and velocity for the smoother's prior.

    The initial guess is least reliable at the log's first keyframe (its heading comes from
    smoothed GNSS course, which has no past there), so the rotation is taken ``settle_s`` later
    and carried back with the gyro's preintegrated rotations; the position keeps the guessed
    antenna position with the corrected rotation. This is the tracker's initialisation: it
    uses the first two seconds of data once (the guess smooths the fixes over 2 s).
    """
    if not vg.has_imu:  # the odometry start already takes each keyframe's nearest pose
        return vg.values.atPose3(X(0)), np.zeros(3)
    t_key = vg.inputs.t_key
    k1 = int(min(np.searchsorted(t_key, t_key[0] + settle_s), vg.n_keyframes - 1))
    rot = vg.values.atPose3(X(k1)).rotation()
    for k in range(k1 - 1, -1, -1):
        rot = rot.compose(vg.imu.pim[k].deltaRij().inverse())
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


def _estimate(sm: gtsam.FixedLagSmoother, k: int, imu: bool = True
              ) -> tuple[gtsam.Pose3, np.ndarray, gtsam.imuBias.ConstantBias | None]:
    """Return the smoother's current pose, velocity and bias of keyframe k (no IMU: pose)."""
    if not imu:
        return sm.calculateEstimatePose3(X(k)), np.zeros(3), None
    return (sm.calculateEstimatePose3(X(k)), sm.calculateEstimateVector(V(k)),
            sm.calculateEstimateConstantBias(B(k)))


def _odometry_prediction(pose: gtsam.Pose3, factors: list[gtsam.NonlinearFactor], k: int
                         ) -> gtsam.Pose3:
    """Return keyframe k's pose predicted from k−1's by its odometry link (else k−1's pose)."""
    for f in factors:
        if isinstance(f, gtsam.BetweenFactorPose3) and list(f.keys()) == [X(k - 1), X(k)]:
            return pose.compose(f.measured())
    return pose


def check_lag(lag_s: float, spacing: float) -> None:
    """Refuse a window shorter than the keyframe spacing (``spacing`` s): keyframes would leave
    it before they are estimated (a GTSAM IndexError on 'x0' once)."""
    if not lag_s > 0 or lag_s < spacing * (1 - 1e-6):
        raise RoamcalError(f"--lag {lag_s:g}: the window must span at least the keyframe "
                           f"spacing ({spacing:.3g} s here), or keyframes leave it before they "
                           f"are estimated; give --lag {spacing:.3g} or more")


def replay(vg: VehicleGraph, *, lag_s: float = 5.0, smoother: str = "incremental",
           batch: pd.DataFrame | None = None, progress: Progress | None = None,
           start: gtsam.Values | None = None, sigmas: bool = True) -> FixedLagResult:
    """Replay the keyframes in time order through a fixed-lag smoother (see module docstring).

    The first keyframe's prior comes from the initial guess (:func:`start_state`), or from
    ``start`` when given. ``batch`` (a trajectory table at the same keyframes) yields the
    departure; ``sigmas`` adds per-keyframe position sigmas (not counted in the latency).
    """
    t_key = vg.inputs.t_key
    check_lag(lag_s, float(np.max(np.diff(t_key))) if len(t_key) > 1 else 0.0)
    n = vg.n_keyframes
    factors = update_factors(vg)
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

    def keep(k: int, pose: gtsam.Pose3, vel: np.ndarray,
             bias: gtsam.imuBias.ConstantBias | None) -> None:
        rot_s[k] = pose.rotation().matrix()
        pos_s[k] = pose.translation()
        if with_sigma:
            sig_s[k] = sigma(k, rot_s[k])
        vel_s[k] = vel
        bias_s[k] = bias

    imu = vg.has_imu

    def new_states(k: int, pose: gtsam.Pose3, vel: np.ndarray,
                   bias: gtsam.imuBias.ConstantBias | None) -> tuple[gtsam.Values, Any]:
        v = gtsam.Values()
        ts = gtsam.FixedLagSmootherKeyTimestampMap()
        states: list[tuple[int, Any]] = [(X(k), pose)]
        if imu:
            states += [(V(k), vel), (B(k), bias)]
        for key, val in states:
            v.insert(key, val)
            ts.insert((key, float(t_key[k])))
        return v, ts

    # keyframe 0: priors from the initial guess
    g = gtsam.NonlinearFactorGraph()
    if start is not None:
        p0 = init.atPose3(X(0))
        v0 = init.atVector(V(0)) if imu else np.zeros(3)
    else:
        p0, v0 = start_state(vg)
    b0 = init.atConstantBias(B(0)) if imu else None
    # without a position source the first pose is the gauge, held as the batch graph holds it
    prior = gauge_sigmas() if vg.inputs.dead_reckoned else PRIOR_SIGMAS
    g.add(gtsam.PriorFactorPose3(X(0), p0, gtsam.noiseModel.Diagonal.Sigmas(prior)))
    if imu:
        g.add(gtsam.PriorFactorVector(V(0), v0,
                                      gtsam.noiseModel.Isotropic.Sigma(3, PRIOR_VEL_MPS)))
    for f in factors.get(0, []):
        g.add(f)
    sm.update(g, *new_states(0, p0, v0, b0))
    pose, vel, bias = _estimate(sm, 0, imu)
    rot_c[0], pos_c[0], vel_c[0] = pose.rotation().matrix(), pose.translation(), vel
    keep(0, pose, vel, bias)
    for k in range(1, n):
        tic = time.perf_counter()
        g = gtsam.NonlinearFactorGraph()
        new = factors.get(k, [])
        for f in new:
            g.add(f)
        if imu:
            pred = vg.imu.pim[k - 1].predict(gtsam.NavState(pose, vel), bias)
            guess = (pred.pose(), pred.velocity(), bias)
        else:
            guess = (_odometry_prediction(pose, new, k), vel, None)
        sm.update(g, *new_states(k, *guess))
        pose, vel, bias = _estimate(sm, k, imu)
        latency[k - 1] = (time.perf_counter() - tic) * 1e3
        rot_c[k], pos_c[k], vel_c[k] = pose.rotation().matrix(), pose.translation(), vel
        if with_sigma:
            sig_c[k] = sigma(k, rot_c[k])
        # keyframes that leave the window at the next update: their estimate is final now
        t_next = t_key[k + 1] if k + 1 < n else np.inf
        while lo <= k and t_key[lo] < t_next - lag_s:
            keep(lo, *_estimate(sm, lo, imu))
            lo += 1
        if progress is not None and k % 500 == 0:
            progress("fixed-lag", k / n)
    for j in range(lo, n):
        keep(j, *_estimate(sm, j, imu))
    if not imu:  # velocities: the positions' differences (causal: backward ones only)
        vel_s[:] = finite_velocity(t_key, pos_s)
        vel_c[1:] = np.diff(pos_c, axis=0) / np.diff(t_key)[:, None]
        vel_c[0] = vel_s[0]
    values = gtsam.Values()
    for k in range(n):
        values.insert(X(k), gtsam.Pose3(gtsam.Rot3(rot_s[k]), pos_s[k]))
        if imu:
            values.insert(V(k), vel_s[k])
            values.insert(B(k), bias_s[k])
    if with_sigma:
        sig_c[0] = sig_s[0]
    res = FixedLagResult(causal=ex.trajectory_frame(vg, rot_c, pos_c, vel_c,
                                                    sig_c if with_sigma else None),
                         smoothed=ex.trajectory_frame(vg, rot_s, pos_s, vel_s,
                                                      sig_s if with_sigma else None),
                         latency_ms=latency[: max(n - 1, 0)] if n > 1 else np.zeros(1),
                         lag_s=lag_s, smoother=smoother, values=values)
    if batch is not None:
        res.departure = departure(res, batch)
    return res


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


def as_solution(res: FixedLagResult, vg: VehicleGraph, batch: Solution) -> Solution:
    """Return a Solution of the smoothed fixed-lag track (residuals at its states)."""

    values = gtsam.Values(res.values)
    residuals = ex.residuals(vg, vg.state(values))
    lat = res.latency_stats()
    summary = SolverSummary(
        iterations=lat["updates"], initial_error=float("nan"),
        final_error=float(vg.nonlinear.error(values)), seconds=float(res.latency_ms.sum() / 1e3),
        converged=True, n_keyframes=vg.n_keyframes, n_factors=int(vg.nonlinear.size()),
        method=f"{SMOOTHER_NAMES[res.smoother]}, lag {res.lag_s:g} s")
    bias = vg.imu.bias_table(values)
    return Solution(params=batch.params, trajectory=res.smoothed, residuals=residuals,
                    solver=summary, datum=batch.datum, bias_series=bias,
                    notes=list(batch.notes), extras={"keyframes": vg.n_keyframes,
                                                     "latency": lat, **res.departure})
