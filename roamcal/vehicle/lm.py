"""Levenberg–Marquardt driven by hand over the vehicle graph (C++ factors plus numpy rows).

Each iteration linearises the C++ factors with ``NonlinearFactorGraph.linearize``, adds every
sensor's numpy rows as one JacobianFactor per keyframe interval (built in chunks), and solves
with a two-level time ordering (calibration last), which keeps the cost linear in the log's
length. The damping λ·I sits on the poses, lever arms and IMU mounting, Marquardt-scaled on
the calibration vector; velocities and biases enter the cost quadratically once the poses are
fixed, so they take the Gauss–Newton step.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from roamcal.models import factors as fx
from roamcal.models.sensor import SensorBase
from roamcal.vehicle.graph import C_KEY, VehicleGraph, poses_of

Progress = Callable[[str, float], None]

CHUNK = 2000  # keyframe intervals per batch of linear factors (keeps temporaries small)
_WORK: list[np.ndarray] = []
_UNIT: dict[int, gtsam.noiseModel.Unit] = {}


def row_error(vg: VehicleGraph, values: gtsam.Values) -> float:
    """Return ½·Σ e² of every sensor's whitened numpy rows at the values."""
    rot, pos = poses_of(values)
    c = vg.cvec(values)
    return sum((s.row_error(rot, pos, c) for s in vg.sensors), 0.0)


def total_error(vg: VehicleGraph, values: gtsam.Values) -> float:
    """Return the graph's cost: the C++ factors' error plus the numpy rows'."""
    return vg.nonlinear.error(values) + row_error(vg, values)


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


def _unit(m: int) -> gtsam.noiseModel.Unit:
    """Return a cached unit noise model of dimension m."""
    if m not in _UNIT:
        _UNIT[m] = gtsam.noiseModel.Unit.Create(m)
    return _UNIT[m]


def row_factors(vg: VehicleGraph, values: gtsam.Values, lam: float, information: bool = False
                ) -> gtsam.GaussianFactorGraph:
    """Linearise the sensors' numpy rows (plus the damping) as GaussianFactors, one per interval.

    ``information``: the sensors' rows for the covariance (``information_source``), not the
    solve's.

    Built in chunks of :data:`CHUNK` intervals: large fresh arrays cost page faults that
    dominated the 1-hour solve, small ones are reused from the heap.
    """
    n = vg.n_keyframes
    nc = vg.layout.dim
    rot, pos = poses_of(values)
    c = vg.cvec(values)
    out = gtsam.GaussianFactorGraph()
    sources = [src for s in vg.sensors
               if (src := (s.information_source if information else s.row_source)(rot, pos, c))
               is not None]
    diag = 1.0 / np.asarray(vg.layout.prior_sigma) ** 2 if nc else np.zeros(0)
    for lo in range(0, n - 1, CHUNK):
        hi = min(n - 1, lo + CHUNK)
        parts = []
        for src in sources:
            r = src(lo, hi)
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
                                                   C_KEY, blk[:, 12:12 + nc],
                                                   blk[:, 12 + nc], _unit(e - a)))
            else:
                out.push_back(gtsam.JacobianFactor(X(k), blk[:, :6], X(k + 1), blk[:, 6:12],
                                                   blk[:, 12], _unit(e - a)))
    if lam > 0:
        sq = math.sqrt(lam)
        out.push_back(gtsam.JacobianFactor(X(n - 1), sq * np.eye(6), np.zeros(6), _unit(6)))
        for key in vg.lever_keys.values():
            out.push_back(gtsam.JacobianFactor(key, sq * np.eye(3), np.zeros(3), _unit(3)))
        if vg.imu.mounting_key is not None:
            out.push_back(gtsam.JacobianFactor(vg.imu.mounting_key, sq * np.eye(3), np.zeros(3),
                                               _unit(3)))
        if nc:
            # Marquardt scaling on c0: its entries span 1e-6 T to 1 and can be nearly collinear
            # (e.g. hard iron vs. the soft-iron column of a field that never tilts)
            lam_c = max(lam, 1e-6)
            out.push_back(gtsam.JacobianFactor(C_KEY, np.diag(np.sqrt(lam_c * diag)),
                                               np.zeros(nc), _unit(nc)))
    return out


def linear_system(vg: VehicleGraph, values: gtsam.Values, lam: float = 0.0
                  ) -> gtsam.GaussianFactorGraph:
    """Return the whole graph linearised at the values for its covariance (damped when ``lam``
    > 0), with the sensors' information rows."""
    g = gtsam.GaussianFactorGraph()
    g.push_back(vg.nonlinear.linearize(values))
    g.push_back(row_factors(vg, values, lam, information=True))
    return g


@dataclass
class LMResult:
    """Outcome of the Levenberg–Marquardt loop; ``linear`` serves the marginals."""

    values: gtsam.Values
    iterations: int
    initial_error: float
    final_error: float
    converged: bool
    linear: gtsam.GaussianFactorGraph
    trace: list[tuple[int, float, float, bool]]  # iteration, error tried, lambda, accepted


def decrease_of(old: float, new: float) -> float:
    """Return the relative decrease of the cost."""
    return (old - new) / max(old, 1e-300)


def levenberg_marquardt(vg: VehicleGraph, max_iterations: int = 100, rel_tol: float = 1e-6,
                        progress: Progress | None = None, *, verbose: bool = False,
                        polish: bool = True) -> LMResult:
    """Minimise the graph's cost from ``vg.values`` (see the module docstring).

    Stops when a step lowers the cost by less than ``rel_tol`` (relative), after three steps
    in a row below ten times that, or when no damping finds a lower cost. ``verbose`` (the
    config's ``solver.verbose``) prints one line per iteration to stderr. ``polish``: once
    converged, take the instrumental-variable steps of :func:`instrument_polish`.
    """
    values = vg.values
    # without a position source the dead-reckoned track is ill-conditioned along its heading
    # and distance drift (5 min drive: smallest eigenvalue 1e-3 of the whitened system):
    # Cholesky's pivot test refuses it, QR solves it (0.2 s a step)
    qr = vg.inputs.dead_reckoned
    err = total_error(vg, values)
    err0 = err
    lam = 1e-4
    converged = False
    it = 0
    trace: list[tuple[int, float, float, bool]] = []
    slow = 0
    for it in range(1, max_iterations + 1):
        lin = vg.nonlinear.linearize(values)
        accepted = False
        while lam < 1e12:
            g = gtsam.GaussianFactorGraph()
            g.push_back(lin)
            g.push_back(row_factors(vg, values, lam))
            try:
                delta = g.optimize(vg.ordering, gtsam.EliminateQR) if qr else \
                    g.optimize(vg.ordering)
            except RuntimeError as e:
                if "ndeterminant" in str(e) and lam < 1e6:
                    lam *= 10.0
                    continue
                raise vg.explain(e) from None
            new = values.retract(delta)
            new_err = total_error(vg, new)
            ok = bool(np.isfinite(new_err) and new_err <= err)
            trace.append((it, float(new_err), lam, ok))
            if ok:
                accepted = True
                break
            if np.isfinite(new_err) and new_err - err <= rel_tol * err:
                # the step changes the cost by less than the tolerance: at the minimum, up to
                # rounding; raising λ until a step "lowers" it took up to 9 more solves
                break
            lam *= 10.0
        if not accepted:
            if verbose:
                print(f"roamcal: LM iteration {it}: error {err:.6g}; no damping lowers it, "
                      f"stopping", file=sys.stderr, flush=True)
            converged = True
            break
        if verbose:
            print(f"roamcal: LM iteration {it}: error {err:.6g} -> {new_err:.6g} "
                  f"(lambda {lam:.0e})", file=sys.stderr, flush=True)
        decrease = decrease_of(err, new_err)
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
    # the marginals need the undamped system at the final values: the last step's damped one
    # (reused here before) made weakly observed sigmas up to 17x too small (hard iron on a
    # 60 s drive: 4.6e-9 T against 7.7e-8 T undamped), and path-dependent
    lin = g = None  # one linear system alive at a time (about 0.4 GB per hour of log)
    if converged and polish:
        values, err = instrument_polish(vg, values, err, verbose)
    final = linear_system(vg, values)
    return LMResult(values, it, err0, err, converged, final, trace)


#: Gauss-Newton steps on the information rows after convergence, and the cost rise a step may
#: bring (½χ² units: a move well inside the estimate's own sigmas) before it is refused.
POLISH_STEPS = 1
POLISH_MAX_RISE = 2.0


def instrument_polish(vg: VehicleGraph, values: gtsam.Values, err: float, verbose: bool = False
                      ) -> tuple[gtsam.Values, float]:
    """Return the converged values moved to where the information rows' gradient vanishes.

    Where a sensor's information rows differ from its solve rows (the odometry time-offset
    column from smoothed readings: ``TwistSensor.rows``), the exact cost's minimum carries the
    errors-in-variables bias of differentiating noisy readings (on 60 s drives about 1 ms, 1σ,
    towards early). Steps with the smoothed column are the instrumental-variable estimate
    (Jᵢᵀ·r = 0): near the minimum they raise the cost a little, so they are taken outside LM's
    descent test (and kept out of LM's trace), up to :data:`POLISH_MAX_RISE` each; nothing
    moves when no sensor has such rows.
    """
    if not any(type(s).information_source is not SensorBase.information_source
               for s in vg.sensors):
        return values, err
    for _ in range(POLISH_STEPS):
        try:
            delta = linear_system(vg, values).optimize(vg.ordering)
        except RuntimeError:
            break
        new = values.retract(delta)
        new_err = total_error(vg, new)
        ok = bool(np.isfinite(new_err) and new_err - err <= POLISH_MAX_RISE)
        if verbose:
            print(f"roamcal: instrument step: error {err:.6g} -> {new_err:.6g} "
                  f"({'taken' if ok else 'refused'})", file=sys.stderr, flush=True)
        if not ok:
            break
        values, err = new, new_err
    return values, err
