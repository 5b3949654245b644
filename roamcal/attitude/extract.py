"""Assemble the Solution: parameters with sigmas, orientation track, bias series, residuals, notes.

Sigmas are marginals of the graph the estimate is assessed on; the gyro bias reported is the
mean of the bias nodes. Extras: the reading sigmas chosen and the field-norm spread figures.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pandas as pd
from gtsam.symbol_shorthand import B, R, S

from roamcal import diagnostics as dg
from roamcal import geomag
from roamcal.attitude.base import AttitudeError
from roamcal.attitude.graph import MagGate, bias_series, mag_errors
from roamcal.attitude.initial import MagInit
from roamcal.attitude.prepare import Inputs, MagInputs
from roamcal.attitude.solve import Solved
from roamcal.models import SPECS
from roamcal.models import magnetometer as mag
from roamcal.solution import ParamEstimate, SensorResiduals, Solution, SolverSummary
from roamcal.stream import SensorKind

#: What the attitude-only graph advises for a barely observable parameter.
ADVICE = "turn the sensor through more orientations"
WORLD_NOTE = ("attitude-only graph (no GNSS or pose): positions are not estimated; the "
              "world frame is gravity-aligned with y towards magnetic north")


def extract(inputs: Inputs, solved: Solved) -> Solution:
    """Return the Solution of a finished solve; raise AttitudeError if a covariance is singular."""
    graph, result = solved.built.graph, solved.values
    try:
        marginals = gtsam.Marginals(graph, result)
    except RuntimeError as err:
        why = (str(err).strip().splitlines() or [type(err).__name__])[0]
        raise AttitudeError(f"attitude-only solve: the covariances are singular ({why}); the "
                            f"log does not observe every estimated parameter: turn the sensor "
                            f"through more orientations or estimate fewer") from None
    params = imu_params(inputs, solved, marginals)
    for m, init in zip(inputs.mags, solved.mags, strict=True):
        params.extend(mag_params(m, init, result, marginals))
    summary = SolverSummary(
        iterations=solved.iterations, initial_error=float(graph.error(solved.initial)),
        final_error=float(graph.error(result)), seconds=solved.seconds,
        converged=solved.iterations < inputs.max_iterations * 3,
        n_keyframes=inputs.imu.n_kf, n_factors=int(graph.size()),
        method="LevenbergMarquardt (attitude-only graph)")
    residuals = {inputs.imu.name: tilt_residuals(inputs, solved)}
    for m, init, gate in zip(inputs.mags, solved.mags, solved.gates, strict=True):
        residuals[m.name] = mag_residuals(inputs, m, init, gate, solved)
    notes = [*inputs.notes, *solved.notes, *dg.observability_notes(params, advice=ADVICE),
             WORLD_NOTE]
    return Solution(params=params, trajectory=trajectory(inputs, result), residuals=residuals,
                    solver=summary, datum=None, bias_series=bias_table(inputs, result, marginals),
                    notes=notes, correlations=correlations(inputs, solved, marginals),
                    extras=extras(inputs, solved))


def extras(inputs: Inputs, solved: Solved) -> dict[str, object]:
    """Return the pipeline name, reading sigmas and the field-norm spread of each magnetometer."""
    out: dict[str, object] = {"pipeline": "attitude-only",
                              "mag_reading_sigma": {m.name: g.sigma
                                                    for m, g in zip(inputs.mags, solved.gates,
                                                                    strict=True)}}
    spreads: dict[str, dict[str, object]] = {}
    for m, init, gate in zip(inputs.mags, solved.mags, solved.gates, strict=True):
        s, mm, _ = init.params.values_from(solved.values)
        corrected = mag.corrected_field(m.z, s, mm)
        spreads[m.name] = {
            **mag.spread_summary(m.t, m.z, corrected, gate.keep),
            "initial_guess": mag.norm_spread(mag.corrected_field(
                m.z[gate.keep], init.hard_iron, init.soft_iron)),
            "after_1s_means": windowed_spread(m.t[gate.keep], corrected[gate.keep]),
        }
    if spreads:
        first = spreads[inputs.mags[0].name]
        out["field_norm_spread_before"] = first["before"]
        out["field_norm_spread_after"] = first["after"]
        out["field_norm_spread"] = spreads
    return out


def windowed_spread(t: np.ndarray, vectors: np.ndarray, window_s: float = 1.0) -> float:
    """Return std/mean of the norms averaged over ``window_s`` windows (noise averaged out)."""
    if len(t) == 0:
        return float("nan")
    norms = np.linalg.norm(vectors, axis=1)
    bins = np.floor((t - t[0]) / window_s).astype(np.int64)
    sums = np.bincount(bins, weights=norms)
    counts = np.bincount(bins)
    means = sums[counts > 0] / counts[counts > 0]
    return float(means.std() / means.mean())


def imu_params(inputs: Inputs, solved: Solved,
               marginals: gtsam.Marginals) -> list[ParamEstimate]:
    """Return gyro bias (mean of the nodes), gyro scale and the IMU values held fixed."""
    imu, opt = inputs.imu, inputs.options
    keys = gtsam.KeyVector([B(j) for j in range(imu.n_bias)])
    joint = marginals.jointMarginalCovariance(keys).fullMatrix()
    avg = np.kron(np.full((1, imu.n_bias), 1.0 / imu.n_bias), np.eye(3))
    mean = bias_series(solved.values, imu.n_bias).mean(axis=0)
    sigma = np.sqrt(np.diag(avg @ joint @ avg.T))
    spec = SPECS[SensorKind.IMU]
    prior = np.asarray(spec.param("gyro_bias").prior_sigma, float)
    est = ParamEstimate(imu.name, "gyro_bias", mean, sigma, "rad/s", True, prior_sigma=prior,
                        observable=bool(np.all(sigma < 0.5 * prior)),
                        note=f"mean of {imu.n_bias} bias node(s), "
                             f"{opt.bias_interval_s:g} s apart")
    fixed = [ParamEstimate(imu.name, p, np.asarray(imu.cfg.param(p), float), None,
                           spec.param(p).unit, False,
                           note="not estimated by the attitude-only graph")
             for p in ("accel_bias", "rotation_rpy")]
    return [est, gyro_scale_param(inputs, solved, marginals), *fixed]


def gyro_scale_param(inputs: Inputs, solved: Solved,
                     marginals: gtsam.Marginals) -> ParamEstimate:
    """Return the gyro scale: estimated on the axes turned enough, else held."""
    imu, opt = inputs.imu, inputs.options
    scale = np.array(solved.nominal.scale)
    if solved.scale_sigma is None:
        return ParamEstimate(imu.name, "gyro_scale", scale, None, "1", False,
                             note="held at its configured value (add gyro_scale to estimate: "
                                  "to calibrate it)")
    if imu.scale_in_full:
        sig = np.sqrt(np.diag(marginals.marginalCovariance(S(0))))
    else:
        sig = solved.scale_sigma
    axes = imu.scale_axes
    prior_s = np.full(3, opt.gyro_scale_prior_sigma)
    held = ["xyz"[i] for i in range(3) if not axes[i]]
    sig = np.where(axes, sig, 0.0)
    obs = bool(np.all(sig[axes] < 0.5 * prior_s[axes]))
    note = "true rate = gyro_scale ∘ (reading − gyro_bias)"
    if held:
        values = ", ".join(f"{scale[i]:g}" for i in range(3) if not axes[i])
        note += (f"; held at {values} on {', '.join(held)}: the log turns less than "
                 f"{opt.gyro_scale_min_turn_rad / (2 * np.pi):g} full turns about "
                 f"{'it' if len(held) == 1 else 'them'}")
    if not obs:
        note += "; barely observable: rotate about every axis"
    if axes.any():
        return ParamEstimate(imu.name, "gyro_scale", scale, sig, "1", True, prior_sigma=prior_s,
                             observable=obs, note=note)
    return ParamEstimate(imu.name, "gyro_scale", scale, None, "1", False, note=note)


def mag_params(m: MagInputs, init: MagInit, result: gtsam.Values,
               marginals: gtsam.Marginals) -> list[ParamEstimate]:
    """Return hard iron, soft iron and field with sigmas (held ones without)."""
    out = []
    p = init.params
    s, mm, h = p.values_from(result)
    for name, key, value in (("hard_iron", p.hard_iron_key, s),
                             ("soft_iron", p.soft_iron_key, mm),
                             ("field", p.field_key, h)):
        unit = "1" if name == "soft_iron" else m.unit
        if key is None:
            out.append(ParamEstimate(m.name, name, value, None, unit, False,
                                     note="held fixed at the configured value"))
            continue
        cov = marginals.marginalCovariance(key)
        sigma = np.sqrt(np.clip(np.diag(cov), 0, None)).reshape(value.shape)
        prior = init.prior[name].reshape(value.shape)
        note = ""
        observable = bool(np.all(sigma < 0.5 * prior))
        if name == "soft_iron" and init.diagonal and init.excitation is not None:
            held = init.excitation.held()
            sigma = np.where(held, 0.0, sigma)
            observable = bool(np.all(sigma[~held] < 0.5 * prior[~held]))
            note = mag.held_note(init.excitation)
        if name == "hard_iron" and init.diagonal and init.excitation is not None:
            axis = int(np.argmax(np.abs(init.excitation.axis)))
            along = float(np.median(mag.corrected_field(m.z, s, mm)[:, axis]))
            note = mag.hard_iron_axis_note(init.excitation, mm, along, m.unit)
        if name == "field":
            note = ("east component fixed to 0 (world yaw is unobservable without a "
                    "position source)")
            if p.soft_iron_key is not None:
                source = (f"the World Magnetic Model's ({m.earth.model})" if m.earth is not None
                          else "the median reading norm after hard-iron removal")
                note += (f"; norm fixed to {init.field_norm:.6g} {m.unit}, {source} (only "
                         f"M·|h| is observable)")
            if m.earth is not None:
                note += (f"; dip prior {np.degrees(m.earth.dip_rad):.2f} ± "
                         f"{np.degrees(geomag.DIP_SIGMA_RAD):g} deg from the model")
            observable = bool(np.all(sigma[1:] < 0.5 * prior[1:]))
        if not observable:
            note = (note + "; " if note else "") + (
                f"{name} is barely observable in this log: turn the sensor through more "
                f"orientations")
        out.append(ParamEstimate(m.name, name, value, sigma, unit, True,
                                 prior_sigma=prior, observable=observable, note=note))
    return out


def correlations(inputs: Inputs, solved: Solved,
                 marginals: gtsam.Marginals) -> list[tuple[str, str, float]]:
    """Return pairs of magnetometer parameters of different kinds correlated beyond 0.9."""
    labels: list[str] = []
    keys: list[int] = []
    for m, init in zip(inputs.mags, solved.mags, strict=True):
        for name, key, n in (("hard_iron", init.params.hard_iron_key, 3),
                             ("soft_iron", init.params.soft_iron_key, 9),
                             ("field", init.params.field_key, 3)):
            if key is not None:
                keys.append(key)
                labels.extend(f"{m.name}.{name}[{i}]" for i in range(n))
    if len(keys) < 2:
        return []
    cov = marginals.jointMarginalCovariance(gtsam.KeyVector(keys)).fullMatrix()
    return dg.correlated_pairs(labels, cov, across_params_only=True)


def trajectory(inputs: Inputs, result: gtsam.Values) -> pd.DataFrame:
    """Return the base frame's orientation at every keyframe (positions NaN: not estimated)."""
    imu = inputs.imu
    to_base = gtsam.Rot3(imu.r_bi.T)
    quats = []
    for k in range(imu.n_kf):
        q = result.atRot3(R(k)).compose(to_base).toQuaternion()
        quats.append((q.w(), q.x(), q.y(), q.z()))
    q = np.array(quats)
    t_ns = imu.t0_ns + np.round(imu.t_kf * 1e9).astype(np.int64)
    nan = np.full(imu.n_kf, np.nan)
    return pd.DataFrame({"t": t_ns * 1e-9, "t_ns": t_ns, "x": nan, "y": nan, "z": nan,
                         "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2], "qz": q[:, 3]})


def bias_table(inputs: Inputs, result: gtsam.Values, marginals: gtsam.Marginals) -> pd.DataFrame:
    """Return each gyro-bias node with its sigma, stamped at the middle of its interval."""
    imu = inputs.imu
    b = bias_series(result, imu.n_bias)
    sig = np.array([np.sqrt(np.diag(marginals.marginalCovariance(B(j))))
                    for j in range(imu.n_bias)])
    t = imu.t0_ns * 1e-9 + (np.arange(imu.n_bias) + 0.5) * imu.bias_interval_s
    cols = {"t": np.minimum(t, imu.t0_ns * 1e-9 + imu.t[-1])}
    for i, a in enumerate("xyz"):
        cols[f"gyro_bias_{a}"] = b[:, i]
        cols[f"sigma_gyro_bias_{a}"] = sig[:, i]
    return pd.DataFrame(cols)


def tilt_residuals(inputs: Inputs, solved: Solved) -> SensorResiduals:
    """Return the IMU's tilt residual (body frame, rad) at every keyframe."""
    imu = inputs.imu
    gravity = solved.built.gravity
    up = np.array([0.0, 0.0, 1.0])
    tilt, white, down = [], [], []
    for k in range(imu.n_kf):
        a, sigma = gravity.accel[k], gravity.sigma[k]
        pred = solved.values.atRot3(R(k)).matrix().T @ up
        err = np.cross(a / np.linalg.norm(a), pred)  # small-angle tilt error, rad, body frame
        tilt.append(err)
        white.append(err / sigma)
        down.append(np.linalg.norm(err) / sigma > inputs.options.tilt_huber_k)
    tilt_a, white_a = np.array(tilt), np.array(white)
    table = pd.DataFrame({"t_ns": imu.t0_ns + np.round(imu.t_kf * 1e9).astype(np.int64)})
    for i, a in enumerate("xyz"):
        table[f"tilt_{a}"] = tilt_a[:, i]
    for i, a in enumerate("xyz"):
        table[f"w_tilt_{a}"] = white_a[:, i]
    table["downweighted"] = np.array(down)
    return SensorResiduals(imu.name, "imu", ("tilt_x", "tilt_y", "tilt_z"),
                           ("rad", "rad", "rad"), table, int(np.sum(down)))


def mag_residuals(inputs: Inputs, m: MagInputs, init: MagInit, gate: MagGate,
                  solved: Solved) -> SensorResiduals:
    """Return every reading's residual; gated-out readings are marked as outliers."""
    err = mag_errors(m, init, imu=inputs.imu, values=solved.values, nominal=solved.nominal)
    keep = gate.keep
    white = err / gate.sigma
    table = pd.DataFrame({"t_ns": inputs.imu.t0_ns + np.round(m.t * 1e9).astype(np.int64)})
    for i, a in enumerate("xyz"):  # component names as the vehicle graph's
        table[a] = err[:, i]
    for i, a in enumerate("xyz"):
        table[f"w_{a}"] = white[:, i]
    k = m.robust_k
    down = (np.linalg.norm(white, axis=1) > k) & keep if k else np.zeros(len(err), bool)
    table["downweighted"] = down
    table["outlier"] = ~keep
    return SensorResiduals(m.name, "magnetometer", ("x", "y", "z"),
                           (m.unit,) * 3, table, int(down.sum()))
