"""Solve the vehicle graph in batch and return a :class:`~roamcal.solution.Solution`.

Levenberg–Marquardt is driven here rather than by GTSAM's optimizer: each iteration linearises
the C++ factors with ``NonlinearFactorGraph.linearize``, adds the numpy-linearised odometry and
magnetometer rows as one JacobianFactor per keyframe interval (built in chunks), and solves with
a two-level time ordering (calibration last), which keeps the cost linear in the log's length.
The damping λ·I sits on the poses and lever arms, Marquardt-scaled on the calibration vector;
velocities and biases enter the cost quadratically once the poses are fixed, so they take the
Gauss–Newton step. Marginals of the calibration come from eliminating every keyframe node of the
final linear system and inverting what is left (a small dense matrix).

The IMU rotation is an input of the preintegration, not a node: when estimated it is aligned
before the solve (gravity, then Wahba on rates and specific force) and refined after it by
profiling the solved cost over small rotations (see :func:`refine_mounting`).
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Callable
from dataclasses import dataclass

import gtsam
import numpy as np
import pandas as pd
from gtsam.symbol_shorthand import B, X

from roamcal import geometry as geo
from roamcal import graph as gr
from roamcal import init as initmod
from roamcal.config import Config
from roamcal.errors import SolveError
from roamcal.models import SPECS, magnetometer
from roamcal.models import factors as fx
from roamcal.solution import ParamEstimate, SensorResiduals, Solution, SolverSummary
from roamcal.stream import MeasurementStream, SensorKind

Progress = Callable[[str, float], None]

HINTS = {
    "steer_offset": "it needs turns both ways",
    "k_steer": "it needs turning at speed",
    "wheelbase": "it trades off against k_steer: hold one of them fixed",
    "k_speed": "it needs driving at speed with good GNSS",
    "lever_arm": "it needs turns (x/y) and tilting (z)",
    "gyro_bias": "it needs a still period or turns with good odometry",
    "accel_bias": "it needs tilting and speed changes",
    "track_width": "it needs turning",
    "yaw_rate_scale": "it needs turning",
    "speed_scale": "it needs driving at speed with good GNSS",
    "rotation_rpy": "a level drive does not show the IMU's roll against the vehicle's (turns, "
                    "speed changes and slopes show pitch and yaw)",
    "hard_iron": "it needs turning through many headings (and tilt for the vertical axis)",
    "soft_iron": "it needs turning through many headings (and tilt for the vertical terms)",
}


# ----------------------------------------------------------------------------- state access


def poses_of(values: gtsam.Values) -> tuple[np.ndarray, np.ndarray]:
    """Return keyframe rotations (N,3,3) and positions (N,3) from the values."""
    a = gtsam.utilities.extractPose3(values)
    return a[:, :9].reshape(-1, 3, 3), a[:, 9:12].copy()


def _cvec(vg: gr.VehicleGraph, values: gtsam.Values) -> np.ndarray:
    """Return the calibration vector c0 (empty when nothing Python-side is estimated)."""
    return values.atVector(gr.C_KEY) if vg.layout.dim else np.zeros(0)


def _py_error(vg: gr.VehicleGraph, values: gtsam.Values) -> float:
    """Return ½·Σ e² of every Python-side sensor's whitened rows at the values."""
    rot, pos = poses_of(values)
    c = _cvec(vg, values)
    total = 0.0
    for s in vg.py_sensors:
        if isinstance(s, gr.MagSensor):
            total += s.error(rot, c)
        else:
            e = s.rows(rot, pos, c).e
            total += 0.5 * float(np.sum(e * e))
    return total


# ----------------------------------------------------------------------------- linear system


REUSE_LAST_LINEAR = True  # marginals from the last damped system (saves a linearisation)
CHUNK = 2000  # keyframe intervals per batch of linear factors (keeps temporaries small)
_WORK: list[np.ndarray] = []


def _work(rows: int, cols: int) -> np.ndarray:
    """Return a (rows, cols) view of one reused work array (GTSAM copies what it is given).

    A fresh array per chunk was trimmed and faulted back in every time: 4x slower.
    """
    if not _WORK or _WORK[0].shape[1] != cols or _WORK[0].shape[0] < rows:
        _WORK.clear()
        _WORK.append(np.empty((int(rows * 1.25) + 64, cols)))
    return _WORK[0][:rows]


def _stack(parts: list[fx.IntervalRows], lo: int, n_int: int, nc: int,
           lam: float) -> tuple[np.ndarray, np.ndarray]:
    """Lay out the rows of intervals lo..lo+n_int (plus √λ·I on X_k) contiguously.

    Returns (starts, buf) with ``buf`` columns [A on X_k (6) | A on X_k+1 (6) | A on c0 (nc) |
    b (1)]; each part's rows are written in place, in interval order, without concatenation.
    """
    damp = 6 if lam > 0 else 0
    krows = [np.repeat(r.interval - lo, r.e.shape[1]) for r in parts]
    cnt = np.full(n_int, damp, dtype=np.int64)
    for k in krows:
        cnt += np.bincount(k, minlength=n_int)
    starts = np.r_[0, np.cumsum(cnt)]
    buf = _work(int(starts[-1]), 13 + nc)
    offset = np.zeros(n_int, dtype=np.int64)
    for r, k in zip(parts, krows, strict=True):
        if not len(k):
            continue
        first = np.searchsorted(k, np.arange(n_int))
        dest = starts[k] + offset[k] + (np.arange(len(k)) - first[k])
        buf[dest, 0:6] = r.jx0.reshape(-1, 6)
        buf[dest, 6:12] = r.jx1.reshape(-1, 6)
        if nc:
            buf[dest, 12:12 + nc] = r.jc.reshape(-1, nc)
        buf[dest, 12 + nc] = -r.e.reshape(-1)
        offset += np.bincount(k, minlength=n_int)
    if damp:
        base = starts[1:] - 6
        buf[(base[:, None] + np.arange(6)[None, :]).ravel()] = 0.0
        sq = math.sqrt(lam)
        for i in range(6):
            buf[base + i, i] = sq
    return starts, buf


def _slice_rows(r: fx.IntervalRows, lo: int, hi: int) -> fx.IntervalRows:
    """Return the rows of intervals in [lo, hi) (rows sorted by interval)."""
    a, b = np.searchsorted(r.interval, [lo, hi])
    return fx.IntervalRows(r.interval[a:b], r.e[a:b], r.jx0[a:b], r.jx1[a:b], r.jc[a:b])


_UNIT: dict[int, gtsam.noiseModel.Unit] = {}


def _unit(m: int) -> gtsam.noiseModel.Unit:
    """Return a cached unit noise model of dimension m."""
    if m not in _UNIT:
        _UNIT[m] = gtsam.noiseModel.Unit.Create(m)
    return _UNIT[m]


def _py_factors(vg: gr.VehicleGraph, values: gtsam.Values,
                lam: float) -> gtsam.GaussianFactorGraph:
    """Linearise the Python rows (plus the damping) as GaussianFactors, one per interval.

    Built in chunks of :data:`CHUNK` intervals: large fresh arrays cost page faults that
    dominated the 1-hour solve, small ones are reused from the heap.
    """
    n = vg.n_keyframes
    nc = vg.layout.dim
    rot, pos = poses_of(values)
    c = _cvec(vg, values)
    out = gtsam.GaussianFactorGraph()
    whole = [None if isinstance(s, gr.MagSensor) else s.rows(rot, pos, c) for s in vg.py_sensors]
    diag = 1.0 / np.asarray(vg.layout.prior_sigma) ** 2 if nc else np.zeros(0)
    for lo in range(0, n - 1, CHUNK):
        hi = min(n - 1, lo + CHUNK)
        parts = []
        for s, w in zip(vg.py_sensors, whole, strict=True):
            r = s.rows(rot, pos, c, s.readings_in(lo, hi)) if w is None else \
                _slice_rows(w, lo, hi)
            if nc and len(r.interval):
                diag = diag + np.einsum("nmc,nmc->c", r.jc, r.jc)
            parts.append(r)
        starts, buf = _stack(parts, lo, hi - lo, nc, lam)
        s_list = starts.tolist()
        for i in range(hi - lo):
            a, e = s_list[i], s_list[i + 1]
            if e == a:
                continue
            blk = buf[a:e]
            k = lo + i
            if nc:
                out.push_back(gtsam.JacobianFactor(X(k), blk[:, :6], X(k + 1), blk[:, 6:12],
                                                   gr.C_KEY, blk[:, 12:12 + nc],
                                                   blk[:, 12 + nc], _unit(e - a)))
            else:
                out.push_back(gtsam.JacobianFactor(X(k), blk[:, :6], X(k + 1), blk[:, 6:12],
                                                   blk[:, 12], _unit(e - a)))
    if lam > 0:
        sq = math.sqrt(lam)
        out.push_back(gtsam.JacobianFactor(X(n - 1), sq * np.eye(6), np.zeros(6), _unit(6)))
        for key in vg.lever_keys.values():
            out.push_back(gtsam.JacobianFactor(key, sq * np.eye(3), np.zeros(3), _unit(3)))
        if nc:
            # Marquardt scaling on c0: its entries span 1e-6 T to 1 and can be nearly collinear
            # (e.g. hard iron vs. the soft-iron column of a field that never tilts)
            lam_c = max(lam, 1e-6)
            out.push_back(gtsam.JacobianFactor(gr.C_KEY, np.diag(np.sqrt(lam_c * diag)),
                                               np.zeros(nc), _unit(nc)))
    return out


def explain_failure(err: RuntimeError, vg: gr.VehicleGraph) -> SolveError:
    """Turn GTSAM's indeterminant-system error into a one-line explanation."""
    text = str(err)
    m = re.search(r"Symbol: ([a-z])(\d+)", text)
    where = ""
    if m:
        sym, idx = m.group(1), int(m.group(2))
        if sym in "xvb" and idx < vg.n_keyframes:
            where = f" near keyframe {idx} (t = {vg.inputs.t_key[idx]:.1f} s into the log)"
        elif sym == "c":
            names = ", ".join(f"{e.sensor}.{e.param}" for e in vg.layout.entries)
            where = f" in the calibration ({names})"
        elif sym == "l":
            where = " in a GNSS lever arm"
    return SolveError(f"the graph is degenerate{where}: the log does not constrain it (a sensor "
                      f"gap, no motion, or a parameter nothing observes); estimate fewer "
                      f"parameters or use a longer drive")


# ----------------------------------------------------------------------------- LM


@dataclass
class LMResult:
    """Outcome of the Levenberg–Marquardt loop."""

    values: gtsam.Values
    iterations: int
    initial_error: float
    final_error: float
    converged: bool
    linear: gtsam.GaussianFactorGraph
    trace: list[tuple[int, float, float, bool]]  # iteration, error tried, lambda, accepted


def levenberg_marquardt(vg: gr.VehicleGraph, max_iterations: int = 100,
                        rel_tol: float = 1e-6, progress: Progress | None = None) -> LMResult:
    """Minimise the graph's cost from ``vg.values`` (see module docstring)."""
    values = vg.values
    err = vg.nonlinear.error(values) + _py_error(vg, values)
    err0 = err
    lam = 1e-4
    converged = False
    it = 0
    trace: list[tuple[int, float, float, bool]] = []
    last_linear: tuple[gtsam.GaussianFactorGraph, float] | None = None
    slow = 0
    for it in range(1, max_iterations + 1):
        last_linear = None  # one linear system alive at a time (about 0.4 GB per hour of log)
        lin = vg.nonlinear.linearize(values)
        accepted = False
        while lam < 1e12:
            g = gtsam.GaussianFactorGraph()
            g.push_back(lin)
            g.push_back(_py_factors(vg, values, lam))
            try:
                delta = g.optimize(vg.ordering)
            except RuntimeError as e:
                if "ndeterminant" in str(e) and lam < 1e6:
                    lam *= 10.0
                    continue
                raise explain_failure(e, vg) from None
            new = values.retract(delta)
            new_err = vg.nonlinear.error(new) + _py_error(vg, new)
            ok = bool(np.isfinite(new_err) and new_err <= err)
            trace.append((it, float(new_err), lam, ok))
            if ok:
                accepted = True
                last_linear = (g, decrease_of(err, new_err)) if REUSE_LAST_LINEAR else None
                break
            lam *= 10.0
        if not accepted:
            converged = True
            break
        decrease = (err - new_err) / max(err, 1e-300)
        values, err = new, new_err
        lam = max(lam / 10.0, 1e-9)
        if progress:
            progress("solve", min(1.0, it / max_iterations))
        slow = slow + 1 if decrease < 10.0 * rel_tol else 0
        if decrease < rel_tol or slow >= 3:
            # three steps in a row barely above the tolerance: creeping along a direction only
            # the priors pin (its c0 damping keeps GTSAM's Cholesky well-posed), not converging
            converged = True
            break
    if REUSE_LAST_LINEAR and last_linear is not None and last_linear[1] < 1e-4:
        # the last step barely moved: its (lightly damped) system serves the marginals
        final = last_linear[0]
    else:
        final = gtsam.GaussianFactorGraph()
        final.push_back(vg.nonlinear.linearize(values))
        final.push_back(_py_factors(vg, values, 0.0))
    return LMResult(values, it, err0, err, converged, final, trace)


def decrease_of(old: float, new: float) -> float:
    """Return the relative decrease of the cost."""
    return (old - new) / max(old, 1e-300)


# ----------------------------------------------------------------------------- extraction


MAX_SIGMA_KEYFRAMES = 12000  # beyond ~20 min the extra Bayes tree costs ~0.4 GB and 2 s


def _position_sigmas(vg: gr.VehicleGraph, linear: gtsam.GaussianFactorGraph,
                     rot: np.ndarray, most: int = 1000) -> np.ndarray:
    """Return world-frame position sigmas per keyframe (N, 3).

    Marginals are taken at up to ``most`` evenly spaced keyframes of one Bayes tree (about
    0.25 ms each) and interpolated in between: sigma varies slowly except in fix gaps.
    """
    n = vg.n_keyframes
    bt = linear.eliminateMultifrontal(vg.ordering)
    ks = np.unique(np.linspace(0, n - 1, min(n, most)).round().astype(int))
    at = np.empty((len(ks), 3))
    for i, k in enumerate(ks):
        c = bt.marginalCovariance(X(int(k)))[3:, 3:]
        at[i] = np.sqrt(np.maximum(np.diag(rot[k] @ c @ rot[k].T), 0.0))
    return np.column_stack([np.interp(np.arange(n), ks, at[:, j]) for j in range(3)])


def trajectory_table(vg: gr.VehicleGraph, values: gtsam.Values,
                linear: gtsam.GaussianFactorGraph | None) -> pd.DataFrame:
    """Return the keyframe trajectory table (contract columns; sigmas when ``linear`` given)."""
    inp = vg.inputs
    rot, pos = poses_of(values)
    vel = gtsam.utilities.extractVectors(values, "v")
    q = geo.matrix_to_quat(rot)
    lat, lon, alt = geo.enu_to_geodetic(pos, (inp.datum.lat, inp.datum.lon, inp.datum.alt))
    t_ns = inp.t0_ns + np.round(inp.t_key * 1e9).astype(np.int64)  # exact log stamps
    df = pd.DataFrame({"t": inp.t0_ns * 1e-9 + inp.t_key, "t_ns": t_ns,
                       "x": pos[:, 0], "y": pos[:, 1], "z": pos[:, 2],
                       "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2], "qz": q[:, 3],
                       "vx": vel[:, 0], "vy": vel[:, 1], "vz": vel[:, 2],
                       "lat": lat, "lon": lon, "alt": alt})
    if linear is not None and vg.n_keyframes <= MAX_SIGMA_KEYFRAMES:
        sig = _position_sigmas(vg, linear, rot)
        df["sigma_x"], df["sigma_y"], df["sigma_z"] = sig.T
    return df


def bias_table(vg: gr.VehicleGraph, values: gtsam.Values) -> pd.DataFrame:
    """Return the bias states per keyframe (sensor frame)."""
    n = vg.n_keyframes
    arr = np.empty((n, 6))
    for k in range(n):
        b = values.atConstantBias(B(k))
        arr[k, :3] = b.gyroscope()
        arr[k, 3:] = b.accelerometer()
    arr[:, :3] /= vg.inputs.imu.gyro_scale  # back to reading units (graph rates are scaled)
    cols = [f"gyro_bias_{a}" for a in "xyz"] + [f"accel_bias_{a}" for a in "xyz"]
    df = pd.DataFrame(arr, columns=cols)
    df.insert(0, "t", vg.inputs.t0_ns * 1e-9 + vg.inputs.t_key)
    return df


def _observable(est: np.ndarray | None, prior: np.ndarray) -> bool | None:
    """Return whether the posterior sigma is clearly below the prior (> 2x) everywhere."""
    if est is None:
        return None
    return bool(np.all(np.asarray(est) < 0.5 * np.asarray(prior)))


def param_estimates(vg: gr.VehicleGraph, values: gtsam.Values, bias: pd.DataFrame,
            cov: dict[str, np.ndarray], mounting_sigma: np.ndarray | None,
            config: Config) -> list[ParamEstimate]:
    """Collect every parameter of every sensor, estimated or fixed."""
    out: list[ParamEstimate] = []
    im = vg.inputs.imu
    ispec = SPECS[SensorKind.IMU]
    bcov = cov.get("bias")  # [accel, gyro] order, as GTSAM's ConstantBias
    for name, cols, sl in (("gyro_bias", [f"gyro_bias_{a}" for a in "xyz"], slice(3, 6)),
                           ("accel_bias", [f"accel_bias_{a}" for a in "xyz"], slice(0, 3))):
        est = name in im.estimate
        val = bias[cols].to_numpy().mean(axis=0)
        sig = np.sqrt(np.diag(bcov)[sl]) if (est and bcov is not None) else None
        if sig is not None and name == "gyro_bias":
            sig = sig / im.gyro_scale
        p = ispec.param(name)
        out.append(ParamEstimate(im.name, name, val, sig, p.unit, est,
                                 np.asarray(p.prior_sigma, float)))
    p = ispec.param("rotation_rpy")
    rest = "rotation_rpy" in im.estimate
    out.append(ParamEstimate(im.name, "rotation_rpy", geo.matrix_to_rpy(im.r_bs),
                             mounting_sigma if rest else None, p.unit, rest,
                             np.asarray(p.prior_sigma, float),
                             note="pre-solve alignment, then profiled (not a graph node)"
                             if rest else ""))
    p = ispec.param("gyro_scale")
    out.append(ParamEstimate(im.name, "gyro_scale", im.gyro_scale.copy(), None, p.unit, False,
                             np.asarray(p.prior_sigma, float)))
    gspec = SPECS[SensorKind.GNSS].param("lever_arm")
    for gi in vg.inputs.gnss:
        lk = vg.lever_keys.get(gi.name)
        val = values.atPoint3(lk) if lk is not None else gi.lever_arm
        sig = np.sqrt(np.diag(cov[f"lever:{gi.name}"])) if lk is not None and \
            f"lever:{gi.name}" in cov else None
        out.append(ParamEstimate(gi.name, "lever_arm", np.asarray(val), sig, gspec.unit,
                                 lk is not None, np.asarray(gspec.prior_sigma, float)))
    c = _cvec(vg, values)
    csig = np.sqrt(np.diag(cov["c"])) if "c" in cov else None
    for s in vg.py_sensors:
        spec = SPECS[s.kind]
        if isinstance(s, gr.MagSensor):
            mp = s.params(c)
            for p in spec.params:
                slot = s.slots.get(p.name)
                sig = (np.sqrt(np.diag(cov["c"]))[slot.start:slot.start + slot.size]
                       .reshape(np.shape(mp[p.name])) if slot is not None and "c" in cov
                       else None)
                prior = np.asarray(vg.layout.prior_sigma[slot.start:slot.start + slot.size]
                                   ).reshape(np.shape(mp[p.name])) if slot else None
                out.append(ParamEstimate(s.name, p.name, np.asarray(mp[p.name]), sig,
                                         s.unit if p.unit == "field unit" else p.unit,
                                         slot is not None, prior))
            continue
        th = s.params(c)
        for i, p in enumerate(spec.params):
            slot = s.slots[i]
            sig = np.array(csig[slot.start]) if (slot is not None and csig is not None) else None
            out.append(ParamEstimate(s.name, p.name, np.array(th[i]), sig, p.unit,
                                     slot is not None, np.asarray(p.prior_sigma, float)))
    for pe in out:
        if pe.estimated and pe.prior_sigma is not None:
            pe.observable = _observable(pe.sigma, pe.prior_sigma)
    return out


def gnss_residuals(vg: gr.VehicleGraph, values: gtsam.Values) -> dict[str, SensorResiduals]:
    """Return per-fix residuals (antenna prediction − fix) in ENU, whitened, with outliers."""
    rot, pos = poses_of(values)
    out = {}
    for gi, kidx in zip(vg.inputs.gnss, vg.gnss_keyframes, strict=True):
        lk = vg.lever_keys.get(gi.name)
        lever = values.atPoint3(lk) if lk is not None else gi.lever_arm
        pred = pos[kidx] + rot[kidx] @ lever
        r = pred - gi.enu
        w = r / gi.sigma
        d = np.linalg.norm(w, axis=1)
        down = d > gi.robust_k if gi.robust != "none" else np.zeros(len(d), bool)
        tab = pd.DataFrame({"t_ns": vg.inputs.t0_ns + np.round(gi.t_s * 1e9).astype(np.int64),
                            "e": r[:, 0], "n": r[:, 1], "u": r[:, 2],
                            "w_e": w[:, 0], "w_n": w[:, 1], "w_u": w[:, 2], "downweighted": down})
        out[gi.name] = SensorResiduals(gi.name, "gnss", ("e", "n", "u"), ("m", "m", "m"), tab,
                                       int(np.count_nonzero(down)))
    return out


def twist_residuals(vg: gr.VehicleGraph, values: gtsam.Values) -> dict[str, SensorResiduals]:
    """Return per-reading residuals of the odometry models at the solved trajectory."""
    rot, _pos = poses_of(values)
    vel = gtsam.utilities.extractVectors(values, "v")
    t_key = vg.inputs.t_key
    c = _cvec(vg, values)
    out = {}
    for s in vg.py_sensors:
        if isinstance(s, gr.MagSensor):
            pred = s.predict(rot, c)[0]
            r = pred - s.z
            wr = r / s.sigma
            tab = pd.DataFrame({"t_ns": vg.inputs.t0_ns + np.round(s.t_s * 1e9).astype(np.int64),
                                "x": r[:, 0], "y": r[:, 1], "z": r[:, 2], "w_x": wr[:, 0],
                                "w_y": wr[:, 1], "w_z": wr[:, 2],
                                "downweighted": np.zeros(len(r), bool)})
            out[s.name] = SensorResiduals(s.name, "magnetometer", ("x", "y", "z"),
                                          (s.unit,) * 3, tab, 0)
            continue
        ok = (s.t_s >= t_key[0]) & (s.t_s < t_key[-1])
        t = s.t_s[ok]
        k = np.clip(np.searchsorted(t_key, t, side="right") - 1, 0, len(t_key) - 2)
        frac = (t - t_key[k]) / (t_key[k + 1] - t_key[k])
        rt, _, _ = fx.interpolate_rotation(rot, k, frac)
        w_int = geo.so3_log(np.swapaxes(rot[:-1], 1, 2) @ rot[1:]) / np.diff(t_key)[:, None]
        w_b = w_int[k]
        v_w = vel[k] * (1 - frac[:, None]) + vel[k + 1] * frac[:, None]
        v_b = np.einsum("nji,nj->ni", rt, v_w) + np.cross(w_b, s.t_bs)
        v_s = v_b @ s.r_bs
        w_s = w_b @ s.r_bs
        v, w, _, _ = s.twist(c)
        v, w = v[ok], w[ok]
        sg = s.sigma
        r = np.column_stack([v_s[:, 0] - v, w_s[:, 2] - w, v_s[:, 1], v_s[:, 2]])
        wr = r / np.array([sg[0], sg[3], sg[1], sg[2]])
        tab = pd.DataFrame({"t_ns": vg.inputs.t0_ns + np.round(t * 1e9).astype(np.int64),
                            "speed": r[:, 0], "yaw_rate": r[:, 1], "lateral": r[:, 2],
                            "vertical": r[:, 3], "w_speed": wr[:, 0], "w_yaw_rate": wr[:, 1],
                            "w_lateral": wr[:, 2], "w_vertical": wr[:, 3],
                            "downweighted": np.zeros(len(t), bool)})
        out[s.name] = SensorResiduals(s.name, s.kind.value,
                                      ("speed", "yaw_rate", "lateral", "vertical"),
                                      ("m/s", "rad/s", "m/s", "m/s"), tab, 0)
    return out


def field_norm_spreads(vg: gr.VehicleGraph, values: gtsam.Values) -> dict[str, object]:
    """Return each magnetometer's field-norm spread figures (raw, calibrated, sphere fit).

    Every reading in the keyframe span is used by the vehicle graph (no residual gate), so
    ``rejected`` is 0; the undisturbed set is chosen from the raw readings alone.
    """
    c = _cvec(vg, values)
    out: dict[str, object] = {}
    for s in vg.py_sensors:
        if isinstance(s, gr.MagSensor):
            p = s.params(c)
            corrected = magnetometer.corrected_field(s.z, p["hard_iron"], p["soft_iron"])
            out[s.name] = magnetometer.spread_summary(s.t_s, s.z, corrected)
    return out


def imu_residuals(vg: gr.VehicleGraph, values: gtsam.Values) -> SensorResiduals:
    """Return each IMU factor's whitened error per dimension (per keyframe interval).

    sqrt(chi^2 / dim) of the preintegrated factor: about 1 when the IMU noise settings fit,
    so it reads like the whitened RMS of the other sensors' components.
    """
    n = vg.n_keyframes - 1
    w = np.empty(n)
    for k in range(n):
        factor = vg.nonlinear.at(k)
        w[k] = math.sqrt(2.0 * factor.error(values) / factor.dim())
    tab = pd.DataFrame({"t_ns": vg.inputs.t0_ns + np.round(vg.inputs.t_key[1:] * 1e9)
                        .astype(np.int64), "preintegration": w, "w_preintegration": w,
                        "downweighted": np.zeros(n, bool)})
    return SensorResiduals(vg.inputs.imu.name, "imu", ("preintegration",), ("1",), tab, 0)


def calibration_covariances(vg: gr.VehicleGraph, linear: gtsam.GaussianFactorGraph
                 ) -> tuple[dict[str, np.ndarray], list[tuple[str, int]], np.ndarray]:
    """Return marginal covariances of the calibration nodes and their joint matrix.

    Every keyframe node except the middle bias is eliminated in time order (linear cost); the
    remaining small dense information matrix over the calibration nodes is inverted.
    """
    n = vg.n_keyframes
    mid = n // 2
    elim = gr.block_ordering(n, skip=mid)
    _, rem = linear.eliminatePartialMultifrontal(gtsam.Ordering(elim))
    keys, labels = [], []
    for gi in vg.inputs.gnss:
        lk = vg.lever_keys.get(gi.name)
        if lk is not None:
            keys.append(lk)
            labels.extend((f"{gi.name}.lever_arm[{i}]", 0) for i in range(3))
    if vg.layout.dim:
        keys.append(gr.C_KEY)
        for e in vg.layout.entries:
            labels.extend((f"{e.sensor}.{e.param}" + (f"[{i}]" if e.size > 1 else ""), 0)
                          for i in range(e.size))
    keys.append(B(mid))
    im = vg.inputs.imu.name
    labels.extend((f"{im}.accel_bias[{i}]", 0) for i in range(3))
    labels.extend((f"{im}.gyro_bias[{i}]", 0) for i in range(3))
    aug = rem.augmentedHessian(gtsam.Ordering(keys))
    info = aug[:-1, :-1]
    scale = 1.0 / np.sqrt(np.maximum(np.diag(info), 1e-300))
    w, vec = np.linalg.eigh(info * np.outer(scale, scale))
    w = np.maximum(w, 1e-12 * w.max())
    joint = (vec / w) @ vec.T * np.outer(scale, scale)
    cov: dict[str, np.ndarray] = {"bias": joint[-6:, -6:]}
    off = 0
    for gi in vg.inputs.gnss:
        if gi.name in vg.lever_keys:
            cov[f"lever:{gi.name}"] = joint[off:off + 3, off:off + 3]
            off += 3
    if vg.layout.dim:
        d = vg.layout.dim
        cov["c"] = joint[off:off + d, off:off + d]
    return cov, labels, joint


def correlated_pairs(labels: list[tuple[str, int]], joint: np.ndarray | None,
                  estimated: set[str]) -> list[tuple[str, str, float]]:
    """Return pairs of estimated calibration components with |ρ| > 0.9."""
    if joint is None:
        return []
    sd = np.sqrt(np.maximum(np.diag(joint), 1e-300))
    rho = joint / np.outer(sd, sd)
    out = []
    names = [lab for lab, _ in labels]
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            if names[i].split("[")[0] in estimated and names[j].split("[")[0] in estimated \
                    and abs(rho[i, j]) > 0.9:
                out.append((names[i], names[j], float(rho[i, j])))
    return out


def observability_notes(params: list[ParamEstimate]) -> list[str]:
    """Return a note for every estimated parameter whose sigma is not clearly below its prior."""
    notes = []
    for p in params:
        if p.estimated and p.observable is False and p.sigma is not None:
            ratio = np.max(np.asarray(p.sigma) / np.asarray(p.prior_sigma))
            hint = HINTS.get(p.name, "the log does not excite it")
            msg = (f"{p.key} is barely observable in this log: {hint} (posterior sigma is "
                   f"{ratio:.0%} of the prior)")
            p.note = (p.note + "; " if p.note else "") + "barely observable"
            notes.append(msg)
    return notes


def _lag_notes(vg: gr.VehicleGraph, params: list[ParamEstimate]) -> list[str]:
    """Flag a lever arm that moved far along x: a GNSS time lag looks the same when driving."""
    notes = []
    for gi in vg.inputs.gnss:
        if not gi.estimate:
            continue
        est = next(p for p in params if p.sensor == gi.name and p.name == "lever_arm")
        dx = float(est.value[0] - gi.lever_arm[0])
        if abs(dx) < 0.3:
            continue
        d = np.linalg.norm(np.diff(gi.enu[:, :2], axis=0), axis=1)
        speed = float(np.sum(d) / max(gi.t_s[-1] - gi.t_s[0], 1e-9))
        if speed > 0.1:
            notes.append(f"{gi.name}.lever_arm x moved {dx:+.2f} m from its initial value: at this "
                         f"log's mean speed ({speed:.1f} m/s) a GNSS stamp lag of "
                         f"{-dx / speed:+.2f} s fits the fixes the same way; check the fix "
                         f"stamps, or hold the lever arm fixed if it is known")
    return notes


# ----------------------------------------------------------------------------- entry point


MOUNT_STEP = math.radians(0.5)
PROFILE_ITERATIONS = 2  # LM iterations of each warm re-solve while profiling
MAX_PROFILE_KEYFRAMES = 15000  # about 25 min at 10 Hz: seven extra solves stay affordable


def _resolve(vg: gr.VehicleGraph, config: Config, values: gtsam.Values, r_bs: np.ndarray,
             iterations: int = 6) -> tuple[gr.VehicleGraph, LMResult]:
    """Rebuild the graph with another IMU rotation and re-solve, warm-started from ``values``."""
    inp = vg.inputs
    inp.imu.r_bs = r_bs
    rot, pos = poses_of(values)
    vel = gtsam.utilities.extractVectors(values, "v")
    series = np.array([values.atConstantBias(B(k)).vector() for k in range(vg.n_keyframes)])
    mean = series.mean(axis=0)
    new = gr.build(inp, config, rot, pos, vel, mean[3:], mean[:3])
    for k in range(new.n_keyframes):
        new.values.update(B(k), gtsam.imuBias.ConstantBias(series[k, :3], series[k, 3:]))
    for key in (*vg.lever_keys.values(), *([gr.C_KEY] if vg.layout.dim else [])):
        new.values.update(key, values.atVector(key) if key == gr.C_KEY else values.atPoint3(key))
    return new, levenberg_marquardt(new, iterations, 1e-6)


def _profile_round(vg: gr.VehicleGraph, res: LMResult, config: Config,
                   progress: Progress | None) -> tuple[np.ndarray, np.ndarray]:
    """Return a step and per-axis sigma from re-solves at ±0.5° about each base axis.

    One parabola per axis (cost = ½χ², so sigma = 1/√curvature): cross terms are left out
    because along weakly observed axes they drown in the inner solves' tolerance.
    """
    r0 = vg.inputs.imu.r_bs.copy()
    c0 = _resolve(vg, config, res.values, r0, iterations=PROFILE_ITERATIONS)[1].final_error
    h = MOUNT_STEP
    step, sigma = np.zeros(3), np.full(3, np.inf)
    for i in range(3):
        costs = []
        for sgn in (-1.0, 1.0):
            d = np.zeros(3)
            d[i] = sgn * h
            costs.append(_resolve(vg, config, res.values, geo.so3_exp(d) @ r0,
                                  iterations=PROFILE_ITERATIONS)[1].final_error)
            if progress:
                progress("mounting", (2 * i + (sgn > 0) + 1) / 6)
        curv = (costs[0] + costs[1] - 2.0 * c0) / h ** 2
        if curv > 0:
            sigma[i] = 1.0 / math.sqrt(curv)
            step[i] = float(np.clip(-(costs[1] - costs[0]) / (2 * h) / curv, -4 * h, 4 * h))
    return step, sigma


def refine_mounting(vg: gr.VehicleGraph, res: LMResult, config: Config,
                    progress: Progress | None = None, rounds: int = 2
                    ) -> tuple[gr.VehicleGraph, LMResult, np.ndarray, str]:
    """Refine the IMU rotation by profiling the solved cost over small rotations of it.

    The rotation is a fixed input of the IMU preintegration, so it cannot be a graph node;
    instead the graph is re-solved (warm) at six nearby rotations per round and a parabola
    per axis gives the step and, from its curvature, the sigma (profile likelihood: the rest
    of the graph is re-optimised at each point; the sigma is conditional on the other two
    axes). Directions the drive does not constrain (roll, for a vehicle that stays level)
    come out flat: large sigma, and the observability note says so.
    """
    total = np.zeros(3)
    sigma = np.full(3, np.inf)
    for _ in range(rounds):
        r_prev = vg.inputs.imu.r_bs.copy()
        step, sig = _profile_round(vg, res, config, progress)
        vg.inputs.imu.r_bs = r_prev  # the profile's re-solves leave their last rotation there
        vg1, res1 = _resolve(vg, config, res.values, geo.so3_exp(step) @ r_prev, iterations=20)
        if res1.final_error > res.final_error:
            vg.inputs.imu.r_bs = r_prev
            sigma = sig
            break
        vg, res, sigma = vg1, res1, sig
        total += step
        if not np.any((np.abs(step) > MOUNT_STEP) & (sig < MOUNT_STEP)):
            break  # a second round only when a well-observed axis moved more than the probe
    note = (f"IMU {vg.inputs.imu.name}: rotation_rpy refined by profiling the graph's cost over "
            f"small rotations of it (the preintegration needs it fixed, so it is not a graph "
            f"node): moved {np.degrees(total).round(2).tolist()} deg, sigma "
            f"{np.degrees(np.minimum(sigma, 1.0)).round(3).tolist()} deg")
    return vg, res, sigma, note


def initial_graph(stream: MeasurementStream, config: Config, step: Progress
                  ) -> tuple[gr.VehicleGraph, initmod.InitialGuess]:
    """Prepare the inputs, check the IMU mounting, guess the start and build the graph."""
    step("prepare", 0.0)
    inp = gr.prepare(stream, config)
    initmod.check_mounting(inp)
    guess = initmod.initial_guess(inp)
    step("build", 0.0)
    vg = gr.build(inp, config, guess.rot, guess.pos, guess.vel, guess.gyro_bias, guess.accel_bias)
    return vg, guess


def calibrate(stream: MeasurementStream, config: Config,
              progress: Progress | None = None) -> Solution:
    """Calibrate a log with a position source: build the vehicle graph, solve, report.

    Raises SolveError with a one-line explanation for logs that cannot be solved.
    """
    tic = time.perf_counter()
    step = progress or (lambda stage, frac: None)
    vg, guess = initial_graph(stream, config, step)
    inp = vg.inputs
    step("solve", 0.0)
    res = levenberg_marquardt(vg, config.solver.max_iterations, config.solver.relative_tolerance,
                              step)
    mounting_sigma = guess.mounting_sigma
    if "rotation_rpy" in inp.imu.estimate:
        if vg.n_keyframes <= MAX_PROFILE_KEYFRAMES:
            vg, res, prof_sigma, note = refine_mounting(vg, res, config, step)
            inp.notes.append(note)
            spec_sigma = np.asarray(SPECS[SensorKind.IMU].param("rotation_rpy").prior_sigma)
            mounting_sigma = np.where(np.isfinite(prof_sigma), prof_sigma, spec_sigma)
        else:
            inp.notes.append(f"IMU {inp.imu.name}: rotation_rpy kept from the pre-solve "
                             f"alignment: the log is too long to profile it (> "
                             f"{MAX_PROFILE_KEYFRAMES} keyframes); calibrate it on a shorter "
                             f"stretch")
    step("marginals", 0.0)
    try:
        cov, labels, joint = calibration_covariances(vg, res.linear)
    except RuntimeError as e:
        raise explain_failure(e, vg) from None
    bias = bias_table(vg, res.values)
    params = param_estimates(vg, res.values, bias, cov, mounting_sigma, config)
    residuals = gnss_residuals(vg, res.values)
    residuals.update(twist_residuals(vg, res.values))
    residuals[inp.imu.name] = imu_residuals(vg, res.values)
    notes = list(inp.notes)
    notes.extend(observability_notes(params))
    for name, r in residuals.items():
        if r.kind == "gnss" and r.downweighted:
            notes.append(f"{name}: {r.downweighted} of {len(r.table)} fixes down-weighted by the "
                         f"robust kernel (beyond {vg.inputs.gnss[0].robust_k:g} sigma)")
    notes.extend(_lag_notes(vg, params))
    estimated = {p.key for p in params if p.estimated}
    summary = SolverSummary(res.iterations, res.initial_error, res.final_error,
                            time.perf_counter() - tic, res.converged, vg.n_keyframes,
                            int(vg.nonlinear.size()) + vg.n_keyframes - 1,
                            "LevenbergMarquardt (hand-driven, explicit time ordering)")
    try:
        traj = trajectory_table(vg, res.values, res.linear)
    except RuntimeError:
        traj = trajectory_table(vg, res.values, None)
    step("done", 1.0)
    return Solution(params=params, trajectory=traj, residuals=residuals, solver=summary,
                    datum=inp.datum, bias_series=bias, notes=notes,
                    correlations=correlated_pairs(labels, joint, estimated),
                    extras=_extras(vg, res.values))


def _extras(vg: gr.VehicleGraph, values: gtsam.Values) -> dict[str, object]:
    """Return the vehicle graph's extras: keyframe count, field-norm spread if any."""
    extras: dict[str, object] = {"keyframes": vg.n_keyframes}
    spreads = field_norm_spreads(vg, values)
    if spreads:
        first = next(iter(spreads.values()))
        extras["field_norm_spread_before"] = first["before"]
        extras["field_norm_spread_after"] = first["after"]
        extras["field_norm_spread"] = spreads
    return extras


__all__ = ["calibrate", "levenberg_marquardt"]
