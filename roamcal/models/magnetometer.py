"""Magnetometer model (ROAMFREE's vector field): z = M·R_Sᵀ·h + s, as vectorised GTSAM factors.

M is the soft-iron matrix, s the hard-iron offset, h the local field in world ENU; R_S is the
sensor's orientation in the world, R_S = R_WB(t)·R_BS. Values keep the reading's unit (tesla for
sensor_msgs/MagneticField, or the config's ``units.mag``); :func:`default_sigma` converts the
kind's tesla default into that unit.

A reading is used at its own time: R_WB(t) = R_WB(k)·ΔR(k→t), where k is the keyframe at or
before t and ΔR the body rotation from the keyframe to the reading, integrated from the gyro
(:func:`gyro_delta_rotations`, with a fixed nominal bias: a bias error b over an interval Δt
rotates by |b|·Δt, 1e-4 rad for 1e-3 rad/s over 0.1 s). ΔR is a constant of the factor, so the
factor touches only keyframe rotations and the estimated parameters.

One :class:`gtsam.CustomFactor` holds a whole chunk of readings (several keyframes' worth,
``chunk`` readings at most) and evaluates them with numpy, so a 50 Hz magnetometer costs a few
Python calls per iteration, not one per sample.

Builder for the graph code::

    add_magnetometer_factors(
        graph,                 # gtsam.NonlinearFactorGraph to add to
        rot_keys,              # sequence of keys, one per keyframe (Rot3 or Pose3 values)
        kf_index,              # (n,) int: the keyframe each reading attaches to
        delta_R,               # (n, 3, 3): body rotation from that keyframe to the reading
        readings,              # (n, 3): z, in the reading's unit
        sigma,                 # float, (3,) or (n, 3): reading sigma, same unit
        params=MagParams(...), # keys of estimated s, M (9-vector, row-major), h; fixed values
        R_BS=np.eye(3),        # magnetometer orientation in the body frame
        pose_keys=False,       # True when rot_keys hold Pose3 (Jacobian 3×6, rotation first)
        chunk=256,             # readings per factor at most
        robust_k=None,         # Huber threshold on each reading's whitened norm, or None
    ) -> list[MagChunk]        # the chunks (keep them to compute residuals)

Parameter values live in the gtsam.Values as plain vectors (``values.insert(key, vec)``,
read with ``atVector``): s and h length 3, M length 9 row-major.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from roamcal import geometry as geo
from roamcal.geomag import DIP_SIGMA_RAD, NORM_SIGMA_FRACTION, EarthField
from roamcal.kinds import SensorKind
from roamcal.models import factors as fx
from roamcal.models.sensor import (
    CalibEntry,
    CalibLayout,
    Frame,
    GraphState,
    LagFactors,
    Marginals,
    SensorBase,
)
from roamcal.models.spec import FIELD_VALUE, Bound, ModelSpec, NoiseSpec, ParamSpec, Physical
from roamcal.units import FIELD_UNITS

if TYPE_CHECKING:
    import gtsam

    from roamcal.config import SensorConfig
    from roamcal.solution import ParamEstimate, SensorResiduals
    from roamcal.stream import SensorData

_EYE = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]

SPEC = ModelSpec(
    kind="magnetometer",
    params=(
        ParamSpec("hard_iron", (3,), "field unit", [0.0, 0.0, 0.0], [1.0] * 3, "offset s",
                  FIELD_VALUE,
                  # an offset larger than the Earth's field swamps it: the fit absorbed motion
                  # or a magnet, not the vehicle's iron
                  Physical("an offset larger than the field it measures", below_field=True)),
        ParamSpec("soft_iron", (3, 3), "1", _EYE, [[0.2] * 3] * 3, "matrix M",
                  Bound(-1e3, 1e3, "a soft-iron matrix element"),
                  # det <= 0 is a reflection; a condition number > 10 squashes one axis tenfold
                  Physical("a reflection or an axis squashed tenfold", max_condition=10.0)),
        ParamSpec("field", (3,), "field unit", [0.0, 0.0, 0.0], [1.0] * 3, "h in world ENU",
                  FIELD_VALUE),
    ),
    noise=(NoiseSpec("mag", "field unit", 1.0e-7, "reading sigma, in the reading's unit"),),
    unit_keys=("mag",),
)

#: The noise default above is in tesla; :func:`default_sigma` scales it to the reading's unit.
SPEC_NOISE_UNIT = "T"


def default_sigma(unit: str, configured: float | None = None) -> float:
    """Return the reading sigma in the reading's unit: the configured one, else 1e-7 T converted."""
    if configured is not None:
        return float(configured)
    scale = FIELD_UNITS.get(unit, 1.0)
    return SPEC.noise_defaults["mag"] * FIELD_UNITS[SPEC_NOISE_UNIT] / scale


def prior_sigmas(field_norm: float) -> dict[str, np.ndarray]:
    """Return weak prior sigmas of s, M, h for a field of this norm (in the reading's unit).

    The spec's "field unit" sigmas are read as fractions of the field norm, so the same prior
    holds whether readings are in tesla or microtesla.
    """
    return {
        "hard_iron": np.asarray(SPEC.param("hard_iron").prior_sigma, float) * field_norm,
        "soft_iron": np.asarray(SPEC.param("soft_iron").prior_sigma, float).reshape(9),
        "field": np.asarray(SPEC.param("field").prior_sigma, float) * field_norm,
    }


@dataclass(frozen=True)
class MagParams:
    """Keys of the estimated parameters (None = fixed) and the fixed values of the others."""

    hard_iron_key: int | None = None
    soft_iron_key: int | None = None
    field_key: int | None = None
    hard_iron: np.ndarray | None = None  # (3,) used when hard_iron_key is None
    soft_iron: np.ndarray | None = None  # (3, 3) used when soft_iron_key is None
    field: np.ndarray | None = None  # (3,) used when field_key is None

    def param_keys(self) -> list[int]:
        """Return the estimated parameter keys in factor order: s, M, h."""
        return [k for k in (self.hard_iron_key, self.soft_iron_key, self.field_key)
                if k is not None]

    def values_from(self, values: gtsam.Values) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return (s, M, h) from the graph values, or the fixed ones."""
        s = (values.atVector(self.hard_iron_key) if self.hard_iron_key is not None
             else _fixed(self.hard_iron, "hard_iron", (3,)))
        m = (values.atVector(self.soft_iron_key).reshape(3, 3) if self.soft_iron_key is not None
             else _fixed(self.soft_iron, "soft_iron", (3, 3)))
        h = (values.atVector(self.field_key) if self.field_key is not None
             else _fixed(self.field, "field", (3,)))
        return np.asarray(s, float), np.asarray(m, float), np.asarray(h, float)


def _fixed(value: np.ndarray | None, name: str, shape: tuple[int, ...]) -> np.ndarray:
    if value is None:
        raise ValueError(f"magnetometer {name} is neither estimated nor given a fixed value")
    return np.asarray(value, float).reshape(shape)


@dataclass
class MagChunk:
    """One factor's readings: keyframe keys touched, per-reading constants and noise."""

    keys: list[int]  # distinct keyframe keys, factor order
    local: np.ndarray  # (n,) index into keys of each reading's keyframe
    c: np.ndarray  # (n, 3, 3): R_BSᵀ·ΔRᵀ, so that w = c·R_kᵀ·h
    z: np.ndarray  # (n, 3)
    sigma: np.ndarray  # (n, 3)
    rows: np.ndarray  # (n,) index of each reading in the builder's input
    robust_k: float | None = None


def predict(chunk: MagChunk, rots: np.ndarray, s: np.ndarray, m: np.ndarray,
            h: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (prediction (n,3), u = R_kᵀh per keyframe (K,3), w = R_Sᵀh per reading (n,3))."""
    u = np.einsum("kba,b->ka", rots, h)
    w = np.einsum("nab,nb->na", chunk.c, u[chunk.local])
    return w @ m.T + s, u, w


def chunk_error(chunk: MagChunk, rots: np.ndarray, s: np.ndarray, m: np.ndarray,
                h: np.ndarray) -> np.ndarray:
    """Return prediction − reading, (n, 3), in the reading's unit."""
    pred, _, _ = predict(chunk, rots, s, m, h)
    return pred - chunk.z


def huber_scale(whitened: np.ndarray, k: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Return per-reading (error scale, Jacobian scale) of a Huber kernel on whitened norms."""
    n = len(whitened)
    if k is None:
        return np.ones(n), np.ones(n)
    r = np.linalg.norm(whitened, axis=1)
    big = r > k
    err = np.ones(n)
    jac = np.ones(n)
    rb = r[big]
    err[big] = np.sqrt(np.maximum(2.0 * k * rb - k * k, 0.0)) / rb
    jac[big] = np.sqrt(k / rb)
    return err, jac


def _evaluate(chunk: MagChunk, params: MagParams, pose_keys: bool,
              this: gtsam.CustomFactor, values: gtsam.Values,
              jacobians: list[np.ndarray] | None) -> np.ndarray:
    """Whitened stacked error of one chunk, with Jacobians when asked."""
    if pose_keys:
        rots = np.array([values.atPose3(k).rotation().matrix() for k in chunk.keys])
    else:
        rots = np.array([values.atRot3(k).matrix() for k in chunk.keys])
    s, m, h = params.values_from(values)
    pred, u, w = predict(chunk, rots, s, m, h)
    white = (pred - chunk.z) / chunk.sigma
    e_scale, j_scale = huber_scale(white, chunk.robust_k)
    if jacobians is not None:
        n = len(chunk.z)
        inv = (j_scale[:, None] / chunk.sigma)[:, :, None]  # (n, 3, 1) row scaling
        a = np.einsum("ab,nbc->nac", m, chunk.c)  # M·R_BSᵀ·ΔRᵀ
        d_rot = np.einsum("nab,nbc->nac", a, geo.hat(u[chunk.local]))  # A·[u_k]×
        i = 0
        width = 6 if pose_keys else 3
        for j in range(len(chunk.keys)):
            jac = np.zeros((n, 3, width))
            sel = chunk.local == j
            jac[sel, :, :3] = d_rot[sel]
            jacobians[i] = (jac * inv).reshape(3 * n, width)
            i += 1
        if params.hard_iron_key is not None:
            jacobians[i] = (np.broadcast_to(np.eye(3), (n, 3, 3)) * inv).reshape(3 * n, 3)
            i += 1
        if params.soft_iron_key is not None:
            jm = np.zeros((n, 3, 9))
            for r in range(3):
                jm[:, r, 3 * r:3 * r + 3] = w
            jacobians[i] = (jm * inv).reshape(3 * n, 9)
            i += 1
        if params.field_key is not None:
            jh = np.einsum("nab,ncb->nac", a, rots[chunk.local])  # A·R_kᵀ
            jacobians[i] = (jh * inv).reshape(3 * n, 3)
    return (white * e_scale[:, None]).reshape(-1)


def make_chunks(rot_keys: Sequence[int], kf_index: np.ndarray, delta_r: np.ndarray,
                readings: np.ndarray, sigma: float | np.ndarray, r_bs: np.ndarray,
                chunk: int = 256, robust_k: float | None = None) -> list[MagChunk]:
    """Split readings into chunks of whole keyframes (at most ``chunk`` readings each)."""
    n = len(readings)
    kf_index = np.asarray(kf_index, dtype=np.int64)
    z = np.asarray(readings, float).reshape(n, 3)
    sig = np.broadcast_to(np.asarray(sigma, float), (n, 3)).astype(float)
    ok = np.all(np.isfinite(z), axis=1) & np.all(sig > 0, axis=1)
    order = np.flatnonzero(ok)[np.argsort(kf_index[ok], kind="stable")]
    c_all = np.einsum("ba,ncb->nac", np.asarray(r_bs, float), np.asarray(delta_r, float))
    chunks: list[MagChunk] = []
    start = 0
    while start < len(order):
        stop = min(start + chunk, len(order))
        # extend or cut to a keyframe boundary so one keyframe's readings stay together
        if stop < len(order):
            kf_last = kf_index[order[stop - 1]]
            cut = stop
            while cut > start and kf_index[order[cut - 1]] == kf_last:
                cut -= 1
            stop = cut if cut > start else stop
        rows = order[start:stop]
        kfs, local = np.unique(kf_index[rows], return_inverse=True)
        chunks.append(MagChunk(keys=[int(rot_keys[k]) for k in kfs], local=local,
                               c=c_all[rows], z=z[rows], sigma=sig[rows], rows=rows,
                               robust_k=robust_k))
        start = stop
    return chunks


def add_magnetometer_factors(
    graph: gtsam.NonlinearFactorGraph, rot_keys: Sequence[int], kf_index: np.ndarray,
    delta_R: np.ndarray, readings: np.ndarray, sigma: float | np.ndarray, *,
    params: MagParams, R_BS: np.ndarray | None = None, pose_keys: bool = False,
    chunk: int = 256, robust_k: float | None = None,
) -> list[MagChunk]:
    """Add chunked magnetometer factors z = M·(R_k·ΔR·R_BS)ᵀ·h + s to ``graph``; return chunks."""
    r_bs = np.eye(3) if R_BS is None else np.asarray(R_BS, float)
    chunks = make_chunks(rot_keys, kf_index, delta_R, readings, sigma, r_bs, chunk, robust_k)
    for ch in chunks:
        graph.add(make_factor(ch, params, pose_keys))
    return chunks


def make_factor(ch: MagChunk, params: MagParams, pose_keys: bool = False) -> gtsam.CustomFactor:
    """Return the CustomFactor of one chunk (unit noise: the error comes whitened)."""
    import gtsam

    keys = gtsam.KeyVector([*ch.keys, *params.param_keys()])
    noise = gtsam.noiseModel.Unit.Create(3 * len(ch.z))
    return gtsam.CustomFactor(noise, keys, partial(_evaluate, ch, params, pose_keys))


def chunk_residuals(chunks: Sequence[MagChunk], params: MagParams, values: gtsam.Values,
                    pose_keys: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Return (rows, prediction − reading) of all chunks' readings at ``values``."""
    rows, errs = [], []
    s, m, h = params.values_from(values)
    for ch in chunks:
        if pose_keys:
            rots = np.array([values.atPose3(k).rotation().matrix() for k in ch.keys])
        else:
            rots = np.array([values.atRot3(k).matrix() for k in ch.keys])
        rows.append(ch.rows)
        errs.append(chunk_error(ch, rots, s, m, h))
    if not rows:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 3))
    return np.concatenate(rows), np.concatenate(errs)


def _field_gauge_error(norm: float | None, east: bool, sigma: float, this: gtsam.CustomFactor,
                       values: gtsam.Values, jacobians: list[np.ndarray] | None) -> np.ndarray:
    h = values.atVector(this.keys()[0])
    rows, err = [], []
    if east:
        rows.append(np.array([1.0, 0.0, 0.0]))
        err.append(h[0])
    if norm is not None:
        length = float(np.linalg.norm(h))
        rows.append(h / length if length > 0 else np.zeros(3))
        err.append(length - norm)
    if jacobians is not None:
        jacobians[0] = np.array(rows) / sigma
    return np.array(err) / sigma


def field_gauge_factor(key: int, norm: float | None, sigma: float,
                       east: bool = True) -> gtsam.CustomFactor:
    """Return a factor pinning h_east = 0 (world yaw gauge) and, if given, |h| = norm (scale).

    Without a position source the world yaw is unobservable, and with both M and h estimated
    only the product M·|h| is: these two constraints fix both gauges.
    """
    import gtsam

    dim = int(east) + int(norm is not None)
    if dim == 0:
        raise ValueError("a field gauge factor needs east=True or a norm")
    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(dim), gtsam.KeyVector([key]),
                              partial(_field_gauge_error, norm, east, sigma))


def _field_model_error(norm: float, dip: float, sigma_norm: float, sigma_dip: float,
                       this: gtsam.CustomFactor, values: gtsam.Values,
                       jacobians: list[np.ndarray] | None) -> np.ndarray:
    e, jac = field_model_rows(values.atVector(this.keys()[0]), norm, dip, sigma_norm, sigma_dip)
    if jacobians is not None:
        jacobians[0] = jac
    return e


def field_model_rows(h: np.ndarray, norm: float, dip: float, sigma_norm: float,
                     sigma_dip: float) -> tuple[np.ndarray, np.ndarray]:
    """Return the whitened (|h| − norm, dip(h) − dip) and its Jacobian (2, 3) on h (ENU).

    The World Magnetic Model prior (:mod:`roamcal.geomag`): it fixes the M·|h| gauge and the
    sign of h when soft iron is estimated, and holds the dip where the motion cannot see it.
    """
    from roamcal.geomag import norm_dip

    n, d, jac = norm_dip(h)
    scale = np.array([1.0 / sigma_norm, 1.0 / sigma_dip])
    return np.array([n - norm, d - dip]) * scale, jac * scale[:, None]


def field_model_factor(key: int, norm: float, dip: float, sigma_norm: float,
                       sigma_dip: float) -> gtsam.CustomFactor:
    """Return a prior on the field's norm and dip (key: the field's 3-vector, ENU)."""
    import gtsam

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(2), gtsam.KeyVector([key]),
                              partial(_field_model_error, norm, dip, sigma_norm, sigma_dip))


# --- physical soft iron and excitation ----------------------------------------------------------

#: Prior sigma that holds a soft-iron element at its value (off-diagonals in the fallback).
HELD_SIGMA = 1e-6
#: Smallest eigenvalue of the direction spread (:func:`excitation`) below which the log is taken
#: as turning about one axis only: an RMS tilt of that axis under 2.6°. Simulated drives on
#: hills and bumps give 7e-3 (and estimate the full soft iron), the Phidgets bag 4e-5.
ONE_AXIS_EXCITATION = 2e-3
OFF_DIAGONAL = ~np.eye(3, dtype=bool)


@dataclass(frozen=True)
class Excitation:
    """How the motion spreads world directions in the sensor frame (eigenvalues ascending).

    ``values`` are the eigenvalues of I − R̄ᵀR̄ (R̄ the mean sensor→world rotation over the
    readings): the summed variance of the world axes seen in the sensor frame along each
    eigenvector. Turning about one axis n leaves n's variance at 0; full rotations give 1.
    """

    values: np.ndarray  # (3,)
    axis: np.ndarray  # (3,) sensor-frame eigenvector of the smallest value: the turning axis

    @property
    def one_axis(self) -> bool:
        """Tell whether only one axis is turned about (the full soft iron is not observable)."""
        return bool(self.values[0] < ONE_AXIS_EXCITATION)

    def axis_name(self) -> str:
        """Return the turning axis as text: 'z' when within 15° of a sensor axis, else a vector."""
        i = int(np.argmax(np.abs(self.axis)))
        if abs(self.axis[i]) >= np.cos(np.radians(15.0)):
            return "xyz"[i]
        return np.array2string(self.axis, precision=2)

    def held(self) -> np.ndarray:
        """Return the soft-iron elements (3, 3) bool the one-axis fallback holds fixed.

        The off-diagonals, and the scale along the turning axis when it is a sensor axis: the
        field along that axis never changes, so its scale cannot be told from hard iron.
        """
        out = OFF_DIAGONAL.copy()
        name = self.axis_name()
        if name in ("x", "y", "z"):
            i = "xyz".index(name)
            out[i, i] = True
        return out

    def reason(self) -> str:
        """Return why the full model is not estimated, for notes."""
        name = self.axis_name()
        along = (f" nor the {name} scale from hard iron {name}" if name in ("x", "y", "z")
                 else "")
        return (f"the log turns the sensor about one axis only ({name}; spread of the other "
                f"directions along it {self.values[0]:.1e}, below {ONE_AXIS_EXCITATION:g}), "
                f"so the off-diagonal soft iron is not observable{along}")


def excitation(r_s: np.ndarray) -> Excitation:
    """Return the excitation of sensor→world rotations (n, 3, 3) at the readings."""
    mean = np.asarray(r_s, float).mean(axis=0)
    vals, vecs = np.linalg.eigh(np.eye(3) - mean.T @ mean)
    return Excitation(values=np.clip(vals, 0.0, None), axis=vecs[:, 0])


def diagonal_sigmas(sigmas: np.ndarray, held: np.ndarray = OFF_DIAGONAL) -> np.ndarray:
    """Return soft-iron prior sigmas (9, row-major) with the ``held`` (3, 3) elements held."""
    out = np.asarray(sigmas, float).reshape(3, 3).copy()
    out[held] = HELD_SIGMA
    return out.reshape(9)


def one_axis_guess(readings: np.ndarray, axis: np.ndarray,
                   hard_iron: np.ndarray) -> np.ndarray:
    """Return a hard-iron start for readings turned about ``axis`` only (sensor frame).

    The readings lie on a circle about the axis: its centre gives the hard iron across the
    axis; along it the offset cannot be told from the field's component, so it keeps the
    configured value (a sphere fit puts it anywhere: 335 µT on a 40 µT field).
    """
    z = np.asarray(readings, float)
    z = z[np.all(np.isfinite(z), axis=1)]
    n = np.asarray(axis, float) / np.linalg.norm(axis)
    basis = np.linalg.svd(np.eye(3) - np.outer(n, n))[0][:, :2]  # the plane across the axis
    flat = _spread_evenly(z) @ basis
    design = np.column_stack([2 * flat, np.ones(len(flat))])
    coef, *_ = np.linalg.lstsq(design, (flat * flat).sum(axis=1), rcond=None)
    s = np.asarray(hard_iron, float)
    return basis @ coef[:2] + n * float(n @ s)


def held_note(excited: Excitation) -> str:
    """Return the soft-iron note of the one-axis fallback: what is held, and why."""
    held = excited.held()
    diag = [f"[{i},{i}]" for i in range(3) if held[i, i]]
    what = "the off-diagonal elements" + (f" and {diag[0]}" if diag else "")
    return (f"per-axis scale only: {what} are held fixed at their configured values (sigma 0, "
            f"not estimated), because {excited.reason()}")


def hard_iron_axis_note(excited: Excitation, soft: np.ndarray, along: float, unit: str) -> str:
    """Return the hard-iron note of the fallback: its axis component rests on the held scale.

    ``along`` is the mean field component along the turning axis (sensor frame): a scale error
    d there moves hard iron along it by d·along.
    """
    held = excited.held()
    axis = [i for i in range(3) if held[i, i]]
    if not axis:
        return ""
    i = axis[0]
    return (f"its {'xyz'[i]} component assumes soft_iron[{i},{i}] = {soft[i, i]:.4g} (held): a "
            f"scale error d moves it by d × {abs(along):.3g} {unit}")


def physical_soft_iron(m: np.ndarray, h: np.ndarray | None
                       ) -> tuple[np.ndarray, np.ndarray | None, bool]:
    """Return (M, h) with det M > 0, flipping (M, h) → (−M, −h) if needed; and whether it did.

    The two predict the same readings (M·R_Sᵀ·h), so with h estimated a reflection is only the
    wrong one of two equal solutions. With h fixed (None) nothing is flipped.
    """
    m = np.asarray(m, float)
    if h is None or np.linalg.det(m) > 0:
        return m, h, False
    return -m, -np.asarray(h, float), True


def reflection_note(sensor: str, det: float, flipped: bool) -> str:
    """Return the note on a soft iron whose determinant came out negative."""
    if flipped:
        return (f"{sensor}.soft_iron: the solve ended at a reflection (det {det:.3g}); the "
                f"equivalent (−M, −h), which predicts the same readings, is reported")
    return (f"{sensor}.soft_iron: det {det:.3g} <= 0 is a reflection, physically impossible, "
            f"with the field held fixed: check params.field and the magnetometer's "
            f"rotation_rpy")


# --- rotations at reading times ---------------------------------------------------------------

def keyframe_index(t_kf: np.ndarray, t_read: np.ndarray) -> np.ndarray:
    """Return the index of the keyframe at or before each reading (clipped to the ends)."""
    return np.clip(np.searchsorted(t_kf, t_read, side="right") - 1, 0, len(t_kf) - 1)


def gyro_delta_rotations(t_kf: np.ndarray, t_gyro: np.ndarray, gyro: np.ndarray,
                         bias: np.ndarray, t_read: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (keyframe index, ΔR (n,3,3)) of each reading, from the bias-corrected gyro.

    Times in seconds on one clock (subtract a common origin before converting from ns).
    """
    idx = keyframe_index(t_kf, t_read)
    rates = np.asarray(gyro, float) - np.asarray(bias, float)
    return idx, geo.gyro_turns(t_gyro, rates, np.asarray(t_kf, float)[idx],
                               np.asarray(t_read, float))


def fresh_mask(readings: np.ndarray) -> np.ndarray:
    """Return a mask keeping the first of each run of identical readings.

    Many IMUs sample the magnetometer slower than the gyro and repeat the last value (sample
    and hold): a held reading carries a stale time, which at 200 deg/s is several degrees off.
    """
    z = np.asarray(readings, float)
    keep = np.ones(len(z), dtype=bool)
    if len(z) > 1:
        keep[1:] = np.any(z[1:] != z[:-1], axis=1)
    return keep


# --- initial guess ----------------------------------------------------------------------------

@dataclass(frozen=True)
class EllipsoidFit:
    """Hard iron s, symmetric soft iron M and field norm from a least-squares ellipsoid fit."""

    hard_iron: np.ndarray
    soft_iron: np.ndarray
    field_norm: float


def _spread_evenly(z: np.ndarray, cells: int = 40) -> np.ndarray:
    """Return one mean reading per occupied voxel, so long still periods do not dominate a fit."""
    lo, hi = z.min(axis=0), z.max(axis=0)
    size = max(float((hi - lo).max()) / cells, 1e-300)
    vox = np.floor((z - lo) / size).astype(np.int64)
    _, inverse, counts = np.unique(vox, axis=0, return_inverse=True, return_counts=True)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse.reshape(-1), z)
    return sums / counts[:, None]


def _sphere_centre(z: np.ndarray) -> np.ndarray:
    """Least-squares sphere centre: |z|² = 2·zᵀc + k."""
    design = np.column_stack([2 * z, np.ones(len(z))])
    coef, *_ = np.linalg.lstsq(design, (z * z).sum(axis=1), rcond=None)
    return coef[:3]


def fit_ellipsoid(readings: np.ndarray) -> EllipsoidFit:
    """Fit (z−s)ᵀA(z−s) = 1 by linear least squares; return s and M = A^(−1/2)/|h|.

    Readings are first thinned to one per voxel (a still sensor repeats one reading thousands
    of times). |h| is the median norm of the readings after hard-iron removal (the scale
    gauge), so M is near the identity when the readings lie on a sphere of that radius. When
    the readings do not pin an ellipsoid (too few orientations), a sphere fit gives s, M = I.
    """
    z_all = np.asarray(readings, float)
    z_all = z_all[np.all(np.isfinite(z_all), axis=1)]
    if len(z_all) < 12:
        raise ValueError("an ellipsoid fit needs at least 12 finite magnetometer readings")
    z = _spread_evenly(z_all)
    if len(z) < 12:
        raise ValueError("the magnetometer readings barely change; turn the sensor through "
                         "many orientations")
    mu = z.mean(axis=0)
    scale = float(np.median(np.linalg.norm(z - mu, axis=1))) or 1.0
    x, y, w = ((z - mu) / scale).T
    design = np.column_stack([x * x, y * y, w * w, 2 * x * y, 2 * x * w, 2 * y * w,
                              2 * x, 2 * y, 2 * w])
    coef, *_ = np.linalg.lstsq(design, np.ones(len(x)), rcond=None)
    a, b, c, d, e, f, g, hh, i = coef
    q = np.array([[a, d, e], [d, b, f], [e, f, c]])
    evals = np.linalg.eigvalsh(q)
    if np.all(evals > 0):
        centre = -np.linalg.solve(q, np.array([g, hh, i]))
        k = 1.0 + centre @ q @ centre
        evals, evecs = np.linalg.eigh(q / k)  # (u−c)ᵀ A (u−c) = 1, scaled coordinates
    if np.all(evals > 0):
        s = mu + scale * centre
        a_inv_half = scale * (evecs * (1.0 / np.sqrt(evals))) @ evecs.T  # A^(-1/2), raw units
    else:
        s = _sphere_centre(z)
        a_inv_half = np.eye(3)
    norm = float(np.median(np.linalg.norm(z_all - s, axis=1)))
    soft = a_inv_half / norm if np.all(evals > 0) else np.eye(3)
    return EllipsoidFit(hard_iron=s, soft_iron=soft, field_norm=norm)


def corrected_field(readings: np.ndarray, hard_iron: np.ndarray,
                    soft_iron: np.ndarray) -> np.ndarray:
    """Return M⁻¹·(z − s): the readings with hard and soft iron removed (sensor frame)."""
    return np.linalg.solve(np.asarray(soft_iron, float),
                           (np.asarray(readings, float) - hard_iron).T).T


def norm_spread(vectors: np.ndarray) -> float:
    """Return std/mean of the vectors' norms (finite rows only)."""
    v = np.asarray(vectors, float)
    n = np.linalg.norm(v[np.all(np.isfinite(v), axis=1)], axis=1)
    return float(n.std() / n.mean()) if len(n) else float("nan")


# --- headline numbers: field-norm spread before and after, on the same readings ---------------

#: Readings whose raw norm about a robust sphere fit lies this many scaled MADs from its radius
#: or further are treated as disturbed when the spread is reported (not in the solve).
UNDISTURBED_MADS = 3.0
UNDISTURBED_GAP_S = 2.0
UNDISTURBED_RULE = (f"raw |z - c| within {UNDISTURBED_MADS:g} MAD of r (c, r: robust sphere fit "
                    f"of the raw readings), and not in a gap under {UNDISTURBED_GAP_S:g} s "
                    f"between readings outside")


def fit_sphere(readings: np.ndarray, robust: bool = False) -> tuple[np.ndarray, float]:
    """Fit a sphere |z − c| = r to the readings (hard iron only); return (c, r).

    Geometric least squares, from the algebraic fit: it minimises the spread of |z − c|, so it
    is the yardstick a full calibration has to beat. ``robust`` fits one mean reading per voxel
    with a Cauchy loss scaled to the residuals' MAD, so long still or disturbed stretches
    barely move c and r.
    """
    from scipy.optimize import least_squares

    z = np.asarray(readings, float)
    z = z[np.all(np.isfinite(z), axis=1)]
    if len(z) < 4:
        raise ValueError("a sphere fit needs at least 4 finite magnetometer readings")
    if robust:  # one reading per voxel: still periods, disturbed or not, do not dominate
        z = _spread_evenly(z)
    c0 = _sphere_centre(z)
    x0 = np.append(c0, np.median(np.linalg.norm(z - c0, axis=1)))

    def residual(x: np.ndarray) -> np.ndarray:
        return np.linalg.norm(z - x[:3], axis=1) - x[3]

    x = x0
    for _ in range(3 if robust else 1):  # rescale the loss to the residuals of the last fit
        dev = residual(x)
        scale = 1.4826 * float(np.median(np.abs(dev - np.median(dev))))
        loss = "cauchy" if robust and scale > 0 else "linear"
        sol = least_squares(residual, x, loss=loss, f_scale=scale if scale > 0 else 1.0,
                            x_scale=np.full(4, max(x0[3], 1e-300)))
        x = sol.x
    return sol.x[:3], float(sol.x[3])


def undisturbed_mask(readings: np.ndarray, t_s: np.ndarray | None = None,
                     mads: float = UNDISTURBED_MADS,
                     gap_s: float = UNDISTURBED_GAP_S) -> np.ndarray:
    """Return the readings that look undisturbed by :data:`UNDISTURBED_RULE` (raw data only).

    The rule sees the raw readings alone, never a calibration result, so the set is the same
    for the raw, sphere-fit and calibrated figures. A disturbance that changes the reading's
    direction but not its norm is not seen; soft iron spreads the raw norm, which widens the
    MAD and so the band, rather than cutting one side of the ellipsoid off.
    """
    z = np.asarray(readings, float)
    ok = np.all(np.isfinite(z), axis=1)
    centre, radius = fit_sphere(z[ok], robust=True)
    dev = np.linalg.norm(z - centre, axis=1) - radius
    mad = 1.4826 * float(np.median(np.abs(dev[ok] - np.median(dev[ok]))))
    quiet = ok & (np.abs(dev - np.median(dev[ok])) <= mads * mad)
    if t_s is None or not np.any(~quiet):
        return quiet
    t = np.asarray(t_s, float)
    flagged = t[~quiet]
    nxt = np.searchsorted(flagged, t)  # readings in a short gap inside a disturbed stretch
    after = np.where(nxt < len(flagged), flagged[np.minimum(nxt, len(flagged) - 1)], np.inf)
    before = np.where(nxt > 0, flagged[np.maximum(nxt - 1, 0)], -np.inf)
    return quiet & (after - before > gap_s)


def noise_floor(t_s: np.ndarray, vectors: np.ndarray, keep: np.ndarray,
                window_s: float = 2.0) -> float:
    """Return the median norm spread within short windows: what sensor noise alone gives."""
    norms = np.linalg.norm(vectors, axis=1)
    bins = np.floor((t_s - t_s[0]) / window_s).astype(np.int64)
    spreads = [norms[sel].std() / norms[sel].mean()
               for b in np.unique(bins) if (sel := (bins == b) & keep).sum() >= 10]
    return float(np.median(spreads)) if spreads else float("nan")


def _set_spread(raw: np.ndarray, corrected: np.ndarray) -> dict[str, float | int]:
    """Return raw, calibrated and sphere-fit norm spread over one set of readings."""
    try:
        centre, _ = fit_sphere(raw)
        sphere = norm_spread(raw - centre)
    except ValueError:
        sphere = float("nan")
    return {"before": norm_spread(raw), "after": norm_spread(corrected),
            "sphere_fit": sphere, "count": len(raw)}


def spread_summary(t_s: np.ndarray, raw: np.ndarray, corrected: np.ndarray,
                   used: np.ndarray | None = None) -> dict[str, object]:
    """Return the field-norm spread figures of one magnetometer (``extras.field_norm_spread``).

    ``all`` and ``undisturbed`` each hold ``before`` (raw), ``after`` (calibrated) and
    ``sphere_fit`` (hard iron only, fitted to that set) over one identical set of readings,
    and its ``count``; ``undisturbed`` also its ``rule`` (:func:`undisturbed_mask`). ``used``
    marks the readings the solve kept (False: rejected by its residual gate); ``before`` and
    ``after`` at the top are the all-readings pair, ``after_inliers`` the calibrated spread on
    the solve's kept readings only.
    """
    raw = np.asarray(raw, float)
    corrected = np.asarray(corrected, float)
    used = np.ones(len(raw), dtype=bool) if used is None else np.asarray(used, bool)
    quiet = undisturbed_mask(raw, t_s)
    every = _set_spread(raw, corrected)
    clean = {**_set_spread(raw[quiet], corrected[quiet]), "rule": UNDISTURBED_RULE}
    return {
        "before": every["before"], "after": every["after"],
        "after_all": every["after"],
        "before_inliers": norm_spread(raw[used]),
        "after_inliers": norm_spread(corrected[used]),
        "noise_floor": noise_floor(t_s, corrected, used),
        "readings": len(raw), "rejected": int(np.count_nonzero(~used)),
        "all": every, "undisturbed": clean,
    }


# ----------------------------------------------------------------------------- vehicle graph


@dataclass
class MagSensor(SensorBase):
    """A magnetometer in the vehicle graph: z = M·R_Sᵀ·h + s, R_S at each reading from the gyro.

R_S(t) follows the gyro from the keyframe before the reading (``Frame.turns``), not the chord
between keyframes: on bumps that rock the vehicle at 0.3-1 Hz the chord biased hard iron z by
47 nT on a noiseless 300 s drive (a 2σ error).

    Rows are grouped by keyframe interval (three per reading); M, s and h are read from c0
    where estimated, else the fixed values. An all-zero configured field starts from the data:
    the mean of R(t)·R_bs·M⁻¹(z − s) over the readings at the initial attitude.
    """

    GROUP: ClassVar[int] = 4
    LAG_GROUP: ClassVar[int] = 3

    name: str
    kind: SensorKind
    config: SensorConfig
    t_s: np.ndarray
    z: np.ndarray
    interval: np.ndarray
    frac: np.ndarray
    turn: np.ndarray | None  # the gyro's rotation from t_k to each reading (Frame.turns)
    turn_end: np.ndarray | None  # ... and from t_k to t_k+1, per reading
    r_bs: np.ndarray
    sigma: float
    unit: str
    fixed: dict[str, np.ndarray]
    prior: dict[str, np.ndarray]
    slots: dict[str, CalibEntry | None] = field(default_factory=dict)
    n_calib: int = 0
    earth: EarthField | None = None  # the World Magnetic Model: norm and dip prior on h
    excited: Excitation | None = None  # of the initial attitude at the readings
    diagonal: bool = False  # one axis turned only: the soft iron's off-diagonals are held
    setup_notes: list[str] = field(default_factory=list)  # and the solve's (det > 0) after it

    @classmethod
    def create(cls, data: SensorData, cfg: SensorConfig, frame: Frame,
               datum: tuple[float, float, float] | None = None) -> MagSensor:
        """Return the sensor over its finite readings in the keyframe span (SolveError if few).

        ``datum`` (lat, lon, alt): where the World Magnetic Model is taken, at the date of the
        log's first stamp, for an estimated field; None (or the x/y/z placeholder) = no model.
        """
        from roamcal.errors import SolveError
        from roamcal.geomag import field_at

        t_key = frame.t_key
        t_s = frame.seconds(data.t_ns)
        z = data.values("mag_x", "mag_y", "mag_z")
        ok = np.all(np.isfinite(z), axis=1) & (t_s >= t_key[0]) & (t_s < t_key[-1])
        t_s, z = t_s[ok], z[ok]
        if len(z) < 10:
            raise SolveError(f"magnetometer {cfg.name!r} ({cfg.source_label}) has {len(z)} "
                             f"finite readings within the IMU's time span: check its topic or "
                             f"drop it")
        r_bs = geo.rpy_to_matrix(np.asarray(cfg.rotation_rpy, float))
        unit = data.units.get("mag", cfg.units.get("mag", "T"))
        init = {"hard_iron": np.asarray(cfg.param("hard_iron"), float).reshape(3),
                "soft_iron": np.asarray(cfg.param("soft_iron"), float).reshape(3, 3),
                "field": np.asarray(cfg.param("field"), float).reshape(3)}
        k, frac = frame.interval_of(t_s)
        turn, turn_end = frame.turns(t_s, k)
        rt, _, _ = fx.interpolate_rotation(frame.rot, k, frac, turn, turn_end)
        est = set(cfg.effective_estimate)
        earth, notes = None, []
        if "field" in est:
            earth, note = field_at(cfg.name, datum, frame.t0_ns)
            notes.append(note)
        if not np.any(init["field"]):
            if earth is not None:
                init["field"] = earth.in_unit(unit)
            else:
                local = np.linalg.solve(init["soft_iron"], (z - init["hard_iron"]).T).T
                init["field"] = np.einsum("nij,jk,nk->ni", rt, r_bs, local).mean(axis=0)
        prior = prior_sigmas(float(np.linalg.norm(init["field"])))
        excited = excitation(rt @ r_bs)
        diagonal = excited.one_axis and "soft_iron" in est
        if diagonal:
            prior["soft_iron"] = diagonal_sigmas(prior["soft_iron"], excited.held())
            notes.append(f"{cfg.name}: hard iron and per-axis scale (diagonal soft iron) only: "
                         f"{excited.reason()}")
        return cls(name=cfg.name, kind=cfg.kind, config=cfg, t_s=t_s, z=z, interval=k,
                   frac=frac, turn=turn, turn_end=turn_end, r_bs=r_bs,
                   sigma=default_sigma(unit, cfg.noise.get("mag")), unit=unit,
                   fixed=init, prior=prior, earth=earth, excited=excited, diagonal=diagonal,
                   setup_notes=notes)

    def calibration(self) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """Return s, M (row-major), h where estimated (an unset field always is)."""
        return [(name, self.fixed[name], self.prior[name])
                for name in ("hard_iron", "soft_iron", "field")
                if name in self.config.effective_estimate]

    def bind(self, layout: CalibLayout) -> None:
        """Take its slots in c0."""
        self.slots = {nm: layout.find(self.name, nm) for nm in self.fixed}
        self.n_calib = layout.dim

    def notes(self) -> list[str]:
        """Return the notes on its field (unset, model), one-axis fallback and soft iron."""
        return [*([self.config.field_note()] if self.config.field_unset else []),
                *self.setup_notes]

    def field_model_rows(self, cvec: np.ndarray) -> fx.IntervalRows | None:
        """Return the World Magnetic Model's norm and dip prior as one row block, or None.

        A numpy row (attached to interval 0, no pose Jacobian) rather than a C++ factor, so
        that every stage that fits c0 from the rows sees it: the M·|h| gauge is flat but for it.
        """
        slot = self.slots.get("field")
        if self.earth is None or slot is None:
            return None
        norm = float(np.linalg.norm(self.earth.in_unit(self.unit)))
        e, jac = field_model_rows(cvec[slot.start:slot.start + 3], norm, self.earth.dip_rad,
                                  NORM_SIGMA_FRACTION * norm, DIP_SIGMA_RAD)
        jc = np.zeros((1, 3, self.n_calib))
        jc[0, :2, slot.start:slot.start + 3] = jac
        return fx.IntervalRows(np.zeros(1, dtype=np.int64), np.append(e, 0.0)[None, :],
                               np.zeros((1, 3, 6)), np.zeros((1, 3, 6)), jc)

    def params(self, cvec: np.ndarray) -> dict[str, np.ndarray]:
        """Return hard_iron (3), soft_iron (3, 3), field (3) at c0."""
        out = {}
        for name, val in self.fixed.items():
            e = self.slots.get(name)
            out[name] = cvec[e.start:e.start + e.size].reshape(val.shape) if e else val
        return out

    def predict_at(self, rot: np.ndarray, cvec: np.ndarray, sel: slice = slice(None),
                   jacobians: bool = True) -> tuple[np.ndarray, ...]:
        """Return (prediction, R(t), dε/dθ_k, dε/dθ_k+1, u = R_Sᵀh) per reading of ``sel``
        (the two derivatives None without ``jacobians``)."""
        p = self.params(cvec)
        turn = None if self.turn is None else self.turn[sel]
        turn_end = None if self.turn_end is None else self.turn_end[sel]
        rt, d0, d1 = fx.interpolate_rotation(rot, self.interval[sel], self.frac[sel], turn,
                                             turn_end, jacobians)
        u = np.einsum("ji,nkj,k->ni", self.r_bs, rt, p["field"])
        return u @ p["soft_iron"].T + p["hard_iron"], rt, d0, d1, u

    def row_error(self, rot: np.ndarray, pos: np.ndarray, c: np.ndarray,
                  chunk: int = 20000) -> float:
        """Return ½·Σ of the squared whitened errors (in chunks: no large temporaries)."""
        total = 0.0
        for a in range(0, len(self.z), chunk):
            sel = slice(a, a + chunk)
            e = (self.predict_at(rot, c, sel, jacobians=False)[0] - self.z[sel]) / self.sigma
            total += 0.5 * float(np.sum(e * e))
        model = self.field_model_rows(c)
        return total + (0.5 * float(np.sum(model.e ** 2)) if model is not None else 0.0)

    def readings_in(self, lo: int, hi: int) -> slice:
        """Return the slice of readings whose interval is in [lo, hi)."""
        return slice(int(np.searchsorted(self.interval, lo)),
                     int(np.searchsorted(self.interval, hi)))

    def row_source(self, rot: np.ndarray, pos: np.ndarray, c: np.ndarray
                   ) -> Callable[[int, int], fx.IntervalRows]:
        """Return its rows per range of intervals (built per range: no large temporaries).

        The range holding interval 0 also carries the field model's prior rows, if any.
        """
        model = self.field_model_rows(c)

        def source(lo: int, hi: int) -> fx.IntervalRows:
            rows = self.rows(rot, pos, c, self.readings_in(lo, hi))
            if model is None or lo > 0:
                return rows
            return fx.IntervalRows(*(np.concatenate([a, b]) for a, b in
                                     zip((model.interval, model.e, model.jx0, model.jx1,
                                          model.jc),
                                         (rows.interval, rows.e, rows.jx0, rows.jx1, rows.jc),
                                         strict=True)))

        return source

    def rows(self, rot: np.ndarray, pos: np.ndarray, cvec: np.ndarray,
             sel: slice = slice(None)) -> fx.IntervalRows:
        """Return whitened rows (3 per reading of ``sel``) with Jacobians on the poses and c0."""
        p = self.params(cvec)
        pred, rt, d0, d1, u = self.predict_at(rot, cvec, sel)
        w = 1.0 / self.sigma
        e = (pred - self.z[sel]) * w
        n = len(e)
        rth = np.einsum("nji,j->ni", rt, p["field"])
        dde = (p["soft_iron"] @ self.r_bs.T) @ geo.hat(rth) * w
        jx0 = np.zeros((n, 3, 6))
        jx1 = np.zeros((n, 3, 6))
        jx0[:, :, :3] = dde @ d0
        jx1[:, :, :3] = dde @ d1
        jc = np.zeros((n, 3, self.n_calib))
        if self.slots.get("hard_iron"):
            st = self.slots["hard_iron"].start
            jc[:, :, st:st + 3] = np.eye(3) * w
        if self.slots.get("soft_iron"):
            st = self.slots["soft_iron"].start
            for a in range(3):
                jc[:, a, st + 3 * a:st + 3 * a + 3] = u * w
        if self.slots.get("field"):
            st = self.slots["field"].start
            rs = rt @ self.r_bs
            jc[:, :, st:st + 3] = p["soft_iron"] @ np.swapaxes(rs, 1, 2) * w
        return fx.IntervalRows(self.interval[sel], e, jx0, jx1, jc)

    def residuals(self, state: GraphState) -> SensorResiduals:
        """Return per-reading residuals (prediction − reading) in the reading's unit."""
        import pandas as pd

        from roamcal.solution import SensorResiduals

        r = self.predict_at(state.rot, state.c, jacobians=False)[0] - self.z
        wr = r / self.sigma
        tab = pd.DataFrame({"t_ns": state.frame.stamps(self.t_s),
                            "x": r[:, 0], "y": r[:, 1], "z": r[:, 2], "w_x": wr[:, 0],
                            "w_y": wr[:, 1], "w_z": wr[:, 2],
                            "downweighted": np.zeros(len(r), bool)})
        return SensorResiduals(self.name, "magnetometer", ("x", "y", "z"), (self.unit,) * 3,
                               tab, 0)

    def estimates(self, state: GraphState, marginals: Marginals) -> list[ParamEstimate]:
        """Return s, M and h, with sigmas and priors where estimated."""
        from roamcal.solution import ParamEstimate

        mp = self.params(state.c)
        out = []
        for p in SPEC.params:
            slot = self.slots.get(p.name)
            shape = np.shape(mp[p.name])
            sig = (np.sqrt(np.diag(marginals.calib))[slot.start:slot.start + slot.size]
                   .reshape(shape) if slot is not None and marginals.calib is not None
                   else None)
            prior = np.asarray(self.prior[p.name], float).reshape(shape) if slot else None
            note = ""
            if p.name == "soft_iron" and self.diagonal and sig is not None:
                sig = np.where(self.excited.held(), 0.0, sig)
                note = held_note(self.excited)
            if p.name == "hard_iron" and self.diagonal and slot is not None:
                u = self.predict_at(state.rot, state.c, jacobians=False)[4]
                axis = int(np.argmax(np.abs(self.excited.axis)))
                note = hard_iron_axis_note(self.excited, mp["soft_iron"],
                                           float(np.mean(u[:, axis])), self.unit)
            if p.name == "field" and self.earth is not None and slot is not None:
                note = (f"norm and dip prior from the {self.earth.describe(self.unit)} (sigma "
                        f"{100 * NORM_SIGMA_FRACTION:g} %, {np.degrees(DIP_SIGMA_RAD):g} deg)")
            out.append(ParamEstimate(self.name, p.name, np.asarray(mp[p.name]), sig,
                                     self.unit if p.unit == "field unit" else p.unit,
                                     slot is not None, prior, note=note))
        return self._physical(out)

    def _physical(self, out: list[ParamEstimate]) -> list[ParamEstimate]:
        """Return the estimates with det(soft iron) > 0 where (−M, −h) is an equal solution.

        With the field estimated and no model prior on its sign, a reflection M and its h
        predict exactly what −M and −h do: that pair is reported (with a note). Otherwise a
        det <= 0 is noted as physically impossible (the quality checks fail it).
        """
        by = {pe.name: pe for pe in out}
        soft, fld = by["soft_iron"], by["field"]
        if not soft.estimated:
            return out
        det = float(np.linalg.det(np.asarray(soft.value, float)))
        if det > 0:
            return out
        free = fld.estimated and self.earth is None
        _, _, flipped = physical_soft_iron(soft.value, fld.value if free else None)
        note = reflection_note(self.name, det, flipped)
        if note not in self.setup_notes:
            self.setup_notes.append(note)
        if flipped:
            soft.value, fld.value = -np.asarray(soft.value), -np.asarray(fld.value)
        return out

    def extras(self, state: GraphState) -> dict[str, object]:
        """Return its field-norm spread figures (raw, calibrated, sphere fit).

        Every reading in the keyframe span is used by the vehicle graph (no residual gate), so
        ``rejected`` is 0; the undisturbed set is chosen from the raw readings alone.
        """
        p = self.params(state.c)
        corrected = corrected_field(self.z, p["hard_iron"], p["soft_iron"])
        return {"field_norm_spread": spread_summary(self.t_s, self.z, corrected)}

    def fixed_lag_factors(self, state: GraphState) -> LagFactors:
        """Return update k → MagPoseFactorPose3 of interval k−1's readings, corrected.

        Readings are corrected with the calibration and averaged onto the nearer of their
        interval's two keyframes: all known at the interval's end.
        """
        import gtsam
        from gtsam.symbol_shorthand import X

        p = self.params(state.c)
        h = np.asarray(p["field"], float)
        norm = float(np.linalg.norm(h))
        out: LagFactors = {}
        if norm <= 0:
            return out
        u = np.linalg.solve(p["soft_iron"], (self.z - p["hard_iron"]).T).T  # = R_Sᵀ h
        late = (self.frac > 0.5).astype(np.int64)
        group = 2 * self.interval + late  # (interval, nearer end)
        sensor = gtsam.Pose3(gtsam.Rot3(self.r_bs), np.zeros(3))
        n_grp = 2 * len(state.frame.t_key)
        sums = np.zeros((n_grp, 3))
        np.add.at(sums, group, u)
        cnt = np.bincount(group, minlength=n_grp)
        sig = float(np.max(np.abs(np.linalg.inv(p["soft_iron"])))) * float(self.sigma)
        for j in np.flatnonzero(cnt).tolist():
            interval, target = j // 2, j // 2 + j % 2
            model = gtsam.noiseModel.Isotropic.Sigma(3, sig / np.sqrt(cnt[j]))
            f = gtsam.MagPoseFactorPose3(X(target), sums[j] / cnt[j], norm, h / norm,
                                         np.zeros(3), model, sensor)
            out.setdefault(interval + 1, []).append(f)
        return out
