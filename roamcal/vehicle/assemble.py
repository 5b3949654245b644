"""The one post-solve assembly: a solved vehicle graph to a :class:`~roamcal.solution.Solution`.

Shared by ``calibrate`` and ``track``: marginals, every sensor's parameters and residuals,
notes, correlations, the trajectory with its sigmas and the bias series. What differs between
the two use cases is spelled out in :class:`Reporting`.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from roamcal import diagnostics as dg
from roamcal.errors import SolveError
from roamcal.solution import ParamEstimate, Solution, SolverSummary
from roamcal.vehicle import extract as ex
from roamcal.vehicle.graph import VehicleGraph
from roamcal.vehicle.inputs import Inputs
from roamcal.vehicle.lm import LMResult, linear_system


@dataclass(frozen=True)
class Reporting:
    """What a use case reports beyond the shared core.

    ``every_sigma``: position sigmas at every keyframe (a track reports its gaps) rather than
    sampled and interpolated; ``sigmas``: any at all. ``calibration_notes``: notes on
    down-weighted fixes and GNSS lag (where time_offset is not estimated). ``field_spread``:
    the magnetometers' field-norm spreads. ``effective_sigmas``: the calibration's sigmas at
    each GNSS and odometry sensor's effective noise (:func:`at_effective_noise`).
    """

    method: str
    sigmas: bool = True
    every_sigma: bool = False
    calibration_notes: bool = True
    field_spread: bool = True
    effective_sigmas: bool = True


def lag_notes(inp: Inputs, params: list[ParamEstimate]) -> list[str]:
    """Return a GNSS-lag note per estimated lever arm that moved far along x.

    None for a sensor whose time_offset is estimated: its estimate is the answer.
    """
    notes = []
    for gi in inp.gnss:
        if not gi.estimate or gi.estimate_offset:
            continue
        est = next(p for p in params if p.sensor == gi.name and p.name == "lever_arm")
        note = dg.lag_note(gi.name, float(est.value[0] - gi.lever_arm[0]), gi.enu, gi.t_s)
        if note is not None:
            notes.append(note)
    return notes


def assemble(vg: VehicleGraph, res: LMResult, reporting: Reporting, *, started: float,
             notes: Sequence[str] = ()) -> Solution:
    """Return the solution of a solved graph (SolveError when its system is degenerate).

    ``started`` is the run's ``time.perf_counter()`` at its start; ``notes`` come after the
    graph's own (e.g. the mounting refinement's).
    """
    marginals, labels, joint = ex.calibration_covariances(vg, res.linear, res.values)
    state = vg.state(res.values)
    params = ex.param_estimates(vg, state, marginals)
    residuals = ex.residuals(vg, state)
    all_notes = [*vg.notes, *notes]
    if reporting.effective_sigmas:
        factors = ex.noise_factors(vg, residuals)
        widened = at_effective_noise(vg, res, params, factors)
        if widened is not params:
            params = widened
            all_notes.extend(ex.noise_notes(factors, "calibration sigmas"))
    all_notes.extend(dg.observability_notes(params))
    if reporting.calibration_notes:
        robust_k = vg.inputs.gnss[0].robust_k if vg.inputs.gnss else 0.0
        all_notes.extend(dg.downweighted_notes(residuals, robust_k))
        all_notes.extend(lag_notes(vg.inputs, params))
    estimated = {p.key for p in params if p.estimated}
    summary = SolverSummary(res.iterations, res.initial_error, res.final_error,
                            time.perf_counter() - started, res.converged, vg.n_keyframes,
                            int(vg.nonlinear.size()) + vg.n_keyframes - 1, reporting.method)
    traj = ex.trajectory_table(vg, res.values, res.linear if reporting.sigmas else None,
                               None if reporting.every_sigma else 1000)
    extras = ex.extras(vg, state) if reporting.field_spread else {"keyframes": vg.n_keyframes}
    return Solution(params=params, trajectory=traj, residuals=residuals, solver=summary,
                    datum=vg.inputs.datum, bias_series=vg.imu.bias_table(res.values),
                    notes=all_notes, correlations=dg.correlated_pairs(labels, joint, estimated),
                    extras=extras)


def at_effective_noise(vg: VehicleGraph, res: LMResult, params: list[ParamEstimate],
                       factors: dict[str, np.ndarray]) -> list[ParamEstimate]:
    """Return the parameters with their sigmas at the sensors' effective noise.

    A GNSS or odometry sensor whose residuals are correlated in time, or larger than its noise
    setting, informs less than as many independent readings (:func:`ex.noise_factors`): its
    sigmas times its factor give the calibration's marginals, linearised at the solution (the
    estimate itself is unchanged). A sigma never shrinks. ``params`` itself comes back when no
    factor exceeds 1 or the system is degenerate at the effective noise.
    """
    if not any(np.any(f > 1.0) for f in factors.values()):
        return params
    cov = ex.effective_noise_graph(vg, factors)
    try:
        marginals, _, _ = ex.calibration_covariances(cov, linear_system(cov, res.values),
                                                     res.values)
    except SolveError:
        return params
    wide = {p.key: p for p in ex.param_estimates(cov, cov.state(res.values), marginals)}
    out = []
    for p in params:
        w = wide.get(p.key)
        if p.sigma is None or w is None or w.sigma is None:
            out.append(p)
            continue
        out.append(replace(p, sigma=np.maximum(p.sigma, w.sigma), observable=(
            p.observable if w.observable is None else w.observable and bool(p.observable))))
    return out

