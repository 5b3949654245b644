"""The two-stage solve: gyro + gravity, then the full graph, re-gating readings between passes.

Stage one (gyro + gravity, world yaw pinned) gives gyro bias, scale and tilt from a
gyro-integrated start. The full graph starts from stage one turned so that the mean field
points north. Each full pass maps one :class:`PassState` to the next: solve, adopt the solved
bias and scale as the nominal (refreshing the readings' ΔR), re-estimate reading sigmas and
disturbance gates from the residuals; the passes stop when neither moved.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, R, S

from roamcal.attitude.base import AttitudeError, Nominal, Progress, readonly
from roamcal.attitude.graph import (
    Built,
    MagGate,
    bias_series,
    full_graph,
    mag_errors,
    stage_one_graph,
)
from roamcal.attitude.initial import MagInit, MagStart, full_values, initial_rotations, start_mags
from roamcal.attitude.prepare import Inputs
from roamcal.models import magnetometer as mag


@dataclass(frozen=True)
class StageOne:
    """Stage one's solution: keyframe tilt (yaw pinned), gyro bias nodes and scale."""

    values: gtsam.Values
    initial: gtsam.Values  # its starting point
    nominal: Nominal  # the solved bias nodes and scale
    scale_sigma: np.ndarray | None  # gyro-scale marginal sigma (None: scale not estimated)
    iterations: int
    notes: tuple[str, ...]


@dataclass(frozen=True)
class PassState:
    """The full graph's estimate between passes, and what the next pass builds its graph at."""

    values: gtsam.Values
    nominal: Nominal
    gates: tuple[MagGate, ...]  # per magnetometer, in input order
    built: Built | None  # the graph ``values`` were solved on (None before the first pass)
    iterations: int  # LM iterations so far, stage one's included
    passes: int
    settled: bool  # the last pass moved neither the nominal gyro nor the gates


@dataclass(frozen=True)
class Solved:
    """The final estimate with everything extraction needs."""

    values: gtsam.Values
    initial: gtsam.Values  # the final stage's starting point
    built: Built  # the graph the estimate is assessed on (errors, marginals)
    nominal: Nominal  # the gyro the readings' rotations are taken at
    mags: tuple[MagInit, ...]
    gates: tuple[MagGate, ...]
    scale_sigma: np.ndarray | None
    iterations: int
    passes: int
    settled: bool
    notes: tuple[str, ...]
    seconds: float


def solve(inputs: Inputs, progress: Progress | None = None) -> Solved:
    """Run stage one and the full passes; return the final estimate."""
    report = progress or (lambda stage, frac: None)
    start = time.perf_counter()
    one = stage_one(inputs, report)
    if not inputs.mags:
        built = full_graph(inputs, one.nominal, mags=(), gates=(),
                           rot0=one.values.atRot3(R(0)).matrix())
        return Solved(values=one.values, initial=one.initial, built=built, nominal=one.nominal,
                      mags=(), gates=(), scale_sigma=one.scale_sigma,
                      iterations=one.iterations, passes=0, settled=True,
                      notes=(*one.notes,
                             "no magnetometer: world yaw pinned at the first keyframe"),
                      seconds=time.perf_counter() - start)
    mags = start_mags(inputs.imu, inputs.mags, rotations=one.values, nominal=one.nominal,
                      options=inputs.options)
    state = first_state(inputs, one, mags)
    initial = state.values
    for _ in range(inputs.options.max_passes):
        state = full_pass(inputs, mags, state, report)
        if state.settled:
            break
    values, flip_notes = physical_values(inputs, mags, state.values)
    state = replace(state, values=values)
    notes = [*one.notes, *mags.notes, *gate_notes(inputs, state.gates), *flip_notes]
    return Solved(values=state.values, initial=initial, built=final_graph(inputs, mags, state),
                  nominal=state.nominal, mags=mags.mags, gates=state.gates,
                  scale_sigma=one.scale_sigma, iterations=state.iterations,
                  passes=state.passes, settled=state.settled, notes=tuple(notes),
                  seconds=time.perf_counter() - start)


def optimize(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, *, stage: str,
             inputs: Inputs, progress: Progress) -> tuple[gtsam.Values, int]:
    """Run Levenberg-Marquardt from ``values``; return the result and its iteration count."""
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(inputs.max_iterations)
    params.setRelativeErrorTol(inputs.relative_tolerance)
    params.setAbsoluteErrorTol(1e-9)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    progress(stage, None)
    try:
        result = optimizer.optimize()
    except RuntimeError as err:
        raise AttitudeError(f"attitude-only solve failed in {stage}: "
                            f"{str(err).splitlines()[0]}; the log may not turn the sensor "
                            f"through enough orientations") from None
    return result, optimizer.iterations()


def stage_one(inputs: Inputs, progress: Progress) -> StageOne:
    """Solve gyro + gravity: tilt and gyro bias, world yaw pinned at the first keyframe."""
    imu = inputs.imu
    notes: tuple[str, ...] = ()
    b0 = imu.bias_prior
    if imu.still_bias is not None:
        b0 = imu.still_bias
        notes = (f"initial gyro bias from still periods: "
                 f"{np.array2string(b0, precision=5)} rad/s",)
    guess = Nominal(biases=readonly(np.tile(b0, (imu.n_bias, 1))), scale=imu.scale)
    rots = initial_rotations(imu, guess)
    built = stage_one_graph(imu, guess, rots[0], inputs.options)
    values = gtsam.Values()
    for k in range(imu.n_kf):
        values.insert(R(k), gtsam.Rot3(rots[k]))
    for j in range(imu.n_bias):
        values.insert(B(j), guess.biases[j])
    if imu.scale_in_stage_one:
        values.insert(S(0), np.array(imu.scale))
    result, iterations = optimize(built.graph, values, stage="gyro and gravity", inputs=inputs,
                                  progress=progress)
    nominal = Nominal(biases=readonly(bias_series(result, imu.n_bias)),
                      scale=adopted_scale(result, imu.scale, estimated=imu.scale_in_stage_one))
    sigma = None
    if imu.scale_in_stage_one:  # its marginal in the gyro + gravity graph
        check = stage_one_graph(imu, nominal, result.atRot3(R(0)).matrix(), inputs.options)
        cov = gtsam.Marginals(check.graph, result).marginalCovariance(S(0))
        sigma = readonly(np.sqrt(np.diag(cov)))
    return StageOne(values=result, initial=values, nominal=nominal, scale_sigma=sigma,
                    iterations=iterations, notes=notes)


def adopted_scale(values: gtsam.Values, previous: np.ndarray, *, estimated: bool) -> np.ndarray:
    """Return the solved gyro scale as the next nominal (``previous`` when not estimated)."""
    return readonly(np.asarray(values.atVector(S(0)), float)) if estimated else previous


def first_state(inputs: Inputs, one: StageOne, mags: MagStart) -> PassState:
    """Return the state before the first full pass: initial values, gates from their residuals."""
    values = full_values(inputs.imu, one.values, one.nominal, mags)
    every = tuple(MagGate(sigma=m.sigma, keep=readonly(np.ones(len(m.z), dtype=bool)))
                  for m in inputs.mags)
    gates, _ = regate(inputs, mags.mags, every, values=values, nominal=one.nominal)
    return PassState(values=values, nominal=one.nominal, gates=gates, built=None,
                     iterations=one.iterations, passes=0, settled=False)


def full_pass(inputs: Inputs, mags: MagStart, state: PassState,
              progress: Progress) -> PassState:
    """Solve the full graph built at the state's nominal and gates; return the next state."""
    imu = inputs.imu
    built = full_graph(inputs, state.nominal, mags=mags.mags, gates=state.gates,
                       rot0=state.values.atRot3(R(0)).matrix())
    result, iterations = optimize(built.graph, state.values,
                                  stage=f"full attitude graph, pass {state.passes + 1}",
                                  inputs=inputs, progress=progress)
    biases = readonly(bias_series(result, imu.n_bias))
    scale = adopted_scale(result, state.nominal.scale, estimated=imu.scale_in_full)
    # rotation error the old nominal bias and scale leave in the readings' ΔR
    drift = (np.abs(biases - state.nominal.biases).max()
             + float(np.abs(scale - state.nominal.scale).max()) * imu.max_rate) * imu.kf_dt
    stale = drift > inputs.options.stale_rotation_rad
    nominal = Nominal(biases=biases, scale=scale)
    gates, regated = regate(inputs, mags.mags, state.gates, values=result, nominal=nominal)
    return PassState(values=result, nominal=nominal, gates=gates, built=built,
                     iterations=state.iterations + iterations, passes=state.passes + 1,
                     settled=not regated and not stale)


def regate(inputs: Inputs, mags: tuple[MagInit, ...], gates: tuple[MagGate, ...], *,
           values: gtsam.Values, nominal: Nominal) -> tuple[tuple[MagGate, ...], bool]:
    """Re-estimate reading sigmas and disturbance gates from residuals; tell if any changed."""
    opt = inputs.options
    changed = False
    out = []
    for m, init, gate in zip(inputs.mags, mags, gates, strict=True):
        err = mag_errors(m, init, imu=inputs.imu, values=values, nominal=nominal)
        comp = err[gate.keep & np.all(np.isfinite(err), axis=1)]
        if len(comp) < opt.min_mag_readings:
            raise AttitudeError(f"magnetometer {m.name!r} ({m.source}): the solve lost the "
                                f"field (too few usable readings)")
        robust_sd = float(1.4826 * np.median(np.abs(comp - np.median(comp, axis=0))))
        sigma = gate.sigma
        if not m.sigma_given and robust_sd > 0:
            if abs(robust_sd / sigma - 1.0) > 0.1:
                changed = True
            sigma = robust_sd
        bound = opt.mag_gate_sigmas * max(robust_sd, sigma)
        centre = np.nanmedian(comp, axis=0)  # an unsolved offset is not a disturbance
        keep = np.linalg.norm(err - centre, axis=1) <= bound
        if keep.sum() < opt.min_mag_readings:
            raise AttitudeError(
                f"magnetometer {m.name!r} ({m.source}): only {int(keep.sum())} of {len(keep)} "
                f"readings fit one field; the log may be magnetically disturbed throughout, "
                f"or the sensor not turned through enough orientations")
        if np.count_nonzero(keep != gate.keep) > max(2, 0.005 * len(keep)):
            changed = True
        out.append(MagGate(sigma=sigma, keep=readonly(keep)))
    return tuple(out), changed


def final_graph(inputs: Inputs, mags: MagStart, state: PassState) -> Built:
    """Return the graph to assess the estimate on (errors, marginals).

    That is the last pass's graph when the passes settled, else one built at the last
    nominal and gates.
    """
    if state.settled and state.built is not None:
        return state.built
    return full_graph(inputs, state.nominal, mags=mags.mags, gates=state.gates,
                      rot0=state.values.atRot3(R(0)).matrix())


def gate_notes(inputs: Inputs, gates: tuple[MagGate, ...]) -> list[str]:
    """Return the notes on readings gated out and on reading sigmas taken from residuals."""
    notes = []
    for m, gate in zip(inputs.mags, gates, strict=True):
        rejected = int(np.count_nonzero(~gate.keep))
        if rejected:
            notes.append(f"{m.name}: {rejected} of {len(gate.keep)} readings rejected as "
                         f"magnetic disturbance (residual above "
                         f"{inputs.options.mag_gate_sigmas:g} sigma)")
        if not m.sigma_given:
            notes.append(f"{m.name}: reading sigma {gate.sigma:.3g} {m.unit} estimated from "
                         f"residuals (noise.mag not set)")
    return notes


def physical_values(inputs: Inputs, mags: MagStart, values: gtsam.Values
                    ) -> tuple[gtsam.Values, list[str]]:
    """Return the values with every soft iron's det > 0, and notes on any that was not.

    A reflection (det M < 0) with the field estimated and no World Magnetic Model prior (which
    fixes the sign of h) is the mirror of (−M, −h), which predicts the same readings: that one
    is kept. Otherwise it is reported as physically impossible.
    """
    out = values  # copied only when a soft iron is flipped
    notes = []
    for m, init in zip(inputs.mags, mags.mags, strict=True):
        p = init.params
        if p.soft_iron_key is None:
            continue
        soft = values.atVector(p.soft_iron_key).reshape(3, 3)
        det = float(np.linalg.det(soft))
        if det > 0:
            continue
        free = p.field_key if m.earth is None else None
        h = None if free is None else values.atVector(free)
        soft, h, flipped = mag.physical_soft_iron(soft, h)
        if flipped and free is not None and h is not None:
            out = gtsam.Values(out) if out is values else out
            out.update(p.soft_iron_key, soft.reshape(9))
            out.update(free, h)
        notes.append(mag.reflection_note(m.name, det, flipped))
    return out, notes
