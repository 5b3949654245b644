"""Read the solved vehicle graph: trajectory, biases, marginals, parameters, residuals.

Marginals of the calibration come from eliminating every keyframe node of the final linear
system and inverting what is left (a small dense matrix); position sigmas per keyframe from one
Bayes tree of the same system, or (a track) of the system with each GNSS and odometry sensor's
noise at its effective value (:func:`noise_factors`, :func:`effective_noise_graph`).
"""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pandas as pd
from gtsam.symbol_shorthand import B, X

from roamcal import geometry as geo
from roamcal.models import gnss as gnss_model
from roamcal.models.sensor import GraphState, Marginals
from roamcal.models.twist import TwistSensor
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
    try:
        bt = linear.eliminateMultifrontal(vg.ordering)
    except RuntimeError:
        # Cholesky's pivot test refuses some poorly scaled but regular systems (the Husky's
        # with its fixes at their effective noise); QR takes them, at the same marginals
        bt = linear.eliminateMultifrontal(vg.ordering, gtsam.EliminateQR)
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


#: An autocorrelation below this ends the sum of :func:`correlation_length` (its noise floor
#: on a few hundred white residuals is about 0.05).
RHO_FLOOR = 0.05
#: Noise factors below this are taken as 1: white residuals give up to about 1.1 by chance.
NOISE_FACTOR_MIN = 1.2


def correlation_length(w: np.ndarray, most: float = 0.2) -> float:
    """Return the integrated autocorrelation time of a residual series, in samples (>= 1).

    τ = 1 + 2·Σρ_k, summed over lags k while ρ_k >= :data:`RHO_FLOOR` (at most ``most`` of the
    series). N readings whose errors are correlated over τ samples inform like N/τ independent
    ones: a fixed error mean over a window of T samples has variance σ²·τ/T, not σ²/T.
    """
    x = np.asarray(w, float)
    x = x[np.isfinite(x)]
    n = len(x)
    if n < 20:
        return 1.0
    x = x - x.mean()
    var = float(x @ x) / n
    if var <= 0:
        return 1.0
    tau = 1.0
    for k in range(1, max(2, int(most * n))):
        rho = float(x[:-k] @ x[k:]) / (n * var)
        if rho < RHO_FLOOR:
            break
        tau += 2.0 * rho
    return tau


def noise_factor(w: np.ndarray, k: float) -> float:
    """Return how much a sensor's configured sigma understates its effective noise (>= 1).

    ``w`` are whitened residuals (time order) of one component, clipped at the robust kernel's
    ``k`` sigmas (outliers would rule the variance). The factor is √(mean w² · τ): the a
    posteriori variance factor (noise set too tight or too loose) times the correlation length
    (:func:`correlation_length`). Never below 1 (a loose noise setting is kept); below
    :data:`NOISE_FACTOR_MIN` it is 1.
    """
    x = np.asarray(w, float)
    x = x[np.isfinite(x)]
    if len(x) < 20:
        return 1.0
    if k > 0:
        x = np.clip(x, -k, k)
    f = float(np.sqrt(max(1.0, float(np.mean(x ** 2)) * correlation_length(x))))
    return f if f >= NOISE_FACTOR_MIN else 1.0


#: Residual components in the order of each sensor type's sigma vector.
GNSS_COMPONENTS = ("e", "n", "u")
TWIST_COMPONENTS = ("speed", "lateral", "vertical", "yaw_rate")
#: The odometry's measured components; lateral and vertical are the motion model's constraints,
#: whose residuals are slopes and skid (the Husky's vertical: correlated over 100 s, a factor
#: of 19 that left the log's last biases indeterminate), not reading noise.
TWIST_MEASURED = ("speed", "yaw_rate")


def noise_factors(vg: VehicleGraph, residuals: dict[str, SensorResiduals]
                  ) -> dict[str, np.ndarray]:
    """Return sensor → factors of its effective noise over its sigmas, per sigma component.

    GNSS (east, north, up; horizontal axes share the larger of their two) and odometry-type
    sensors (speed, lateral, vertical, yaw rate; only :data:`TWIST_MEASURED` inflated), from
    their whitened residuals (:func:`noise_factor`). GNSS errors (multipath, atmosphere, SBAS
    corrections) drift over tens of seconds: the Husky's fixes are correlated over about 40
    fixes (16 s), so the graph that counts them as independent claims a position about 6x
    better than the fixes give.
    """
    out = {}
    for s in vg.sensors:
        r = residuals.get(s.name)
        if r is None or not len(r.table):
            continue
        tab = r.table
        if isinstance(s, gnss_model.GnssSensor):
            k = s.source.robust_k if s.source.robust != "none" else 0.0
            fe, fn, fu = (noise_factor(tab[f"w_{c}"].to_numpy(float), k)
                          for c in GNSS_COMPONENTS)
            out[s.name] = np.array([max(fe, fn), max(fe, fn), fu])
        elif isinstance(s, TwistSensor) and all(f"w_{c}" in tab for c in TWIST_COMPONENTS):
            out[s.name] = np.array([noise_factor(tab[f"w_{c}"].to_numpy(float), 0.0)
                                    if c in TWIST_MEASURED else 1.0 for c in TWIST_COMPONENTS])
    return out


def noise_notes(factors: dict[str, np.ndarray], what: str) -> list[str]:
    """Return a note per sensor whose effective noise ``what`` (e.g. "position sigmas") use
    (a factor above 1.5)."""
    out = []
    for name, f in factors.items():
        if float(np.max(f)) > 1.5:
            out.append(f"{name}: {what} take its noise at "
                       f"{', '.join(f'{x:.1f}' for x in f)}x its sigmas: its residuals are "
                       f"correlated in time or larger than the noise setting, so its readings "
                       f"inform less than as many independent ones")
    return out


def effective_noise_graph(vg: VehicleGraph, factors: dict[str, np.ndarray]) -> VehicleGraph:
    """Return a copy of the graph whose sensors' sigmas are multiplied by ``factors``.

    The copy shares everything else; its GPS factors (or the timed form's rows) and the
    odometry's rows are rebuilt with the larger sigmas. Linearised at the solved values, its
    marginals are those of the effective noise; its fixed-lag factors carry it too.
    """
    graph = gtsam.NonlinearFactorGraph(vg.nonlinear)  # shares the factors; replace() is local
    sensors = list(vg.sensors)
    for i, s in enumerate(sensors):
        f = factors.get(s.name)
        if f is None or np.all(f <= 1.0):
            continue
        if isinstance(s, TwistSensor):
            sensors[i] = dataclasses.replace(s, sigma=s.sigma * f)
            continue
        if not isinstance(s, gnss_model.GnssSensor):
            continue
        src = dataclasses.replace(s.source, sigma=s.source.sigma * f)
        sensors[i] = dataclasses.replace(s, source=src)
        idx = vg.handles.get(s.name, {}).get("fixes", [])
        if s.timed or not idx:
            continue
        tmp = gtsam.NonlinearFactorGraph()
        gnss_model.add_factors(tmp, [X(int(k)) for k in s.kidx], src.enu, src.sigma,
                               src.robust, src.robust_k, s.lever_key, src.lever_arm)
        for j, gi in enumerate(idx):
            graph.replace(gi, tmp.at(j))
    return dataclasses.replace(vg, nonlinear=graph, sensors=sensors)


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
    vel = vg.velocities(values)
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
    order = gtsam.Ordering(block_ordering(n, skip=mid, imu=vg.has_imu))
    try:
        _, rem = linear.eliminatePartialMultifrontal(order)
    except RuntimeError as e:
        if vg.has_imu:
            raise vg.explain(e) from None
        try:  # without IMU z hangs on weak rows: Cholesky's pivot test may refuse, QR takes it
            _, rem = linear.eliminatePartialMultifrontal(order, gtsam.EliminateQR)
        except RuntimeError:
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
    if vg.has_imu:
        keys.append(B(mid))
        labels.extend(f"{im}.accel_bias[{i}]" for i in range(3))
        labels.extend(f"{im}.gyro_bias[{i}]" for i in range(3))
    if not keys:  # nothing estimated outside the trajectory
        return Marginals(), labels, np.zeros((0, 0))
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
    bias = joint[-6:, -6:] if vg.has_imu else None
    return Marginals(bias, lever, calib, mounting), labels, joint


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
