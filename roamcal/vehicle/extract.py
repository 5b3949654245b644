"""Read the solved vehicle graph: trajectory, biases, marginals, parameters, residuals.

Marginals of the calibration come from eliminating every keyframe node of the final linear
system and inverting what is left (a small dense matrix); position sigmas per keyframe from one
Bayes tree of the same system.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pandas as pd
from gtsam.symbol_shorthand import B, X

from roamcal import geometry as geo
from roamcal.models.sensor import GraphState, Marginals
from roamcal.solution import ParamEstimate, SensorResiduals
from roamcal.vehicle.graph import C_KEY, VehicleGraph, block_ordering, poses_of

MAX_SIGMA_KEYFRAMES = 12000  # beyond ~20 min the extra Bayes tree costs ~0.4 GB and 2 s


def position_sigmas(vg: VehicleGraph, linear: gtsam.GaussianFactorGraph, rot: np.ndarray,
                    most: int | None = 1000) -> np.ndarray:
    """Return world-frame position sigmas per keyframe (N, 3) (RuntimeError if degenerate).

    Marginals are taken at up to ``most`` evenly spaced keyframes of one Bayes tree (about
    0.25 ms each) and interpolated in between: sigma varies slowly except in fix gaps.
    ``most=None`` takes every keyframe (the track, whose gaps are what it reports).
    """
    n = vg.n_keyframes
    bt = linear.eliminateMultifrontal(vg.ordering)
    if most is None:
        sig = np.empty((n, 3))
        for k in range(n):
            c = bt.marginalCovariance(X(k))[3:, 3:]
            sig[k] = np.sqrt(np.maximum(np.diag(rot[k] @ c @ rot[k].T), 0.0))
        return sig
    ks = np.unique(np.linspace(0, n - 1, min(n, most)).round().astype(int))
    at = np.empty((len(ks), 3))
    for i, k in enumerate(ks):
        c = bt.marginalCovariance(X(int(k)))[3:, 3:]
        at[i] = np.sqrt(np.maximum(np.diag(rot[k] @ c @ rot[k].T), 0.0))
    return np.column_stack([np.interp(np.arange(n), ks, at[:, j]) for j in range(3)])


def trajectory_frame(vg: VehicleGraph, rot: np.ndarray, pos: np.ndarray, vel: np.ndarray,
                     sigma: np.ndarray | None = None) -> pd.DataFrame:
    """Return a trajectory table (contract columns) of keyframe states."""
    inp = vg.inputs
    q = geo.matrix_to_quat(rot)
    lat, lon, alt = geo.enu_to_geodetic(pos, (inp.datum.lat, inp.datum.lon, inp.datum.alt))
    df = pd.DataFrame({"t": inp.t0_ns * 1e-9 + inp.t_key, "t_ns": vg.frame.stamps(inp.t_key),
                       "x": pos[:, 0], "y": pos[:, 1], "z": pos[:, 2],
                       "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2], "qz": q[:, 3],
                       "vx": vel[:, 0], "vy": vel[:, 1], "vz": vel[:, 2],
                       "lat": lat, "lon": lon, "alt": alt})
    if sigma is not None:
        df["sigma_x"], df["sigma_y"], df["sigma_z"] = sigma.T
    return df


def trajectory_table(vg: VehicleGraph, values: gtsam.Values,
                     linear: gtsam.GaussianFactorGraph | None, most: int | None = 1000
                     ) -> pd.DataFrame:
    """Return the keyframe trajectory, with position sigmas when ``linear`` is given.

    Sigmas are left out on logs longer than :data:`MAX_SIGMA_KEYFRAMES` or when the system is
    degenerate.
    """
    rot, pos = poses_of(values)
    vel = gtsam.utilities.extractVectors(values, "v")
    sig = None
    if linear is not None and vg.n_keyframes <= MAX_SIGMA_KEYFRAMES:
        try:
            sig = position_sigmas(vg, linear, rot, most)
        except RuntimeError:
            sig = None
    return trajectory_frame(vg, rot, pos, vel, sig)


def calibration_covariances(vg: VehicleGraph, linear: gtsam.GaussianFactorGraph,
                            values: gtsam.Values) -> tuple[Marginals, list[str], np.ndarray]:
    """Return the calibration's marginals, the joint matrix and its component labels.

    Every keyframe node except the middle bias is eliminated in time order (linear cost); the
    remaining small dense information matrix over the calibration nodes is inverted. The IMU
    mounting's rows (a Rot3 tangent at its ``values``) are turned into roll/pitch/yaw, so its
    sigma and correlations read as ``rotation_rpy``. Raises the graph's SolveError when the
    system is degenerate.
    """
    n = vg.n_keyframes
    mid = n // 2
    try:
        _, rem = linear.eliminatePartialMultifrontal(
            gtsam.Ordering(block_ordering(n, skip=mid)))
    except RuntimeError as e:
        raise vg.explain(e) from None
    keys, labels = [], []
    for name, lk in vg.lever_keys.items():
        keys.append(lk)
        labels.extend(f"{name}.lever_arm[{i}]" for i in range(3))
    if vg.layout.dim:
        keys.append(C_KEY)
        for e in vg.layout.entries:
            labels.extend(f"{e.sensor}.{e.param}" + (f"[{i}]" if e.size > 1 else "")
                          for i in range(e.size))
    im = vg.imu.name
    mkey = vg.imu.mounting_key
    if mkey is not None:
        keys.append(mkey)
        labels.extend(f"{im}.rotation_rpy[{i}]" for i in range(3))
    keys.append(B(mid))
    labels.extend(f"{im}.accel_bias[{i}]" for i in range(3))
    labels.extend(f"{im}.gyro_bias[{i}]" for i in range(3))
    aug = rem.augmentedHessian(gtsam.Ordering(keys))
    info = aug[:-1, :-1]
    scale = 1.0 / np.sqrt(np.maximum(np.diag(info), 1e-300))
    w, vec = np.linalg.eigh(info * np.outer(scale, scale))
    w = np.maximum(w, 1e-12 * w.max())
    joint = (vec / w) @ vec.T * np.outer(scale, scale)
    mounting = None
    if mkey is not None:
        t = np.eye(len(joint))
        t[-9:-6, -9:-6] = geo.rpy_jacobian(values.atRot3(mkey).matrix())
        joint = t @ joint @ t.T
        mounting = joint[-9:-6, -9:-6]
    lever = {}
    off = 0
    for name in vg.lever_keys:
        lever[name] = joint[off:off + 3, off:off + 3]
        off += 3
    calib = joint[off:off + vg.layout.dim, off:off + vg.layout.dim] if vg.layout.dim else None
    return Marginals(joint[-6:, -6:], lever, calib, mounting), labels, joint


def param_estimates(vg: VehicleGraph, state: GraphState, marginals: Marginals
                    ) -> list[ParamEstimate]:
    """Collect every parameter of every sensor, estimated or fixed, with observability."""
    out = [p for s in vg.sensors for p in s.estimates(state, marginals)]
    for pe in out:
        if pe.estimated and pe.prior_sigma is not None and pe.sigma is not None:
            pe.observable = bool(np.all(np.asarray(pe.sigma) < 0.5 * np.asarray(pe.prior_sigma)))
    return out


def residuals(vg: VehicleGraph, state: GraphState) -> dict[str, SensorResiduals]:
    """Return every sensor's residuals: GNSS, then odometry and magnetometers, then the IMU."""
    out = {}
    for s in [*vg.sensors[1:], vg.imu]:
        r = s.residuals(state)
        if r is not None:
            out[s.name] = r
    return out


def extras(vg: VehicleGraph, state: GraphState) -> dict[str, object]:
    """Return the vehicle graph's extras: keyframe count, field-norm spreads if any."""
    out: dict[str, object] = {"keyframes": vg.n_keyframes}
    spreads = {s.name: x["field_norm_spread"] for s in vg.sensors
               if "field_norm_spread" in (x := s.extras(state))}
    if spreads:
        first = next(iter(spreads.values()))
        out["field_norm_spread_before"] = first["before"]
        out["field_norm_spread_after"] = first["after"]
        out["field_norm_spread"] = spreads
    return out
