"""Initial guesses: keyframe rotations from the gyro, hard/soft iron and field from the readings.

Stage one starts from gyro-integrated rotations tilted by the first 0.2 s of accelerometer.
The full graph starts from stage one's rotations turned about world z so that the mean field
points north, and from the hard/soft iron guess (configured or ellipsoid fit) whose corrected
readings, turned into the world, scatter least.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, F, H, M, R, S

from roamcal import geometry as geo
from roamcal.attitude.base import AttitudeOptions, Nominal, readonly
from roamcal.attitude.prepare import ImuInputs, MagInputs
from roamcal.models import magnetometer as mag


@dataclass(frozen=True)
class MagInit:
    """One magnetometer's graph keys, priors and initial s, M, h (reading unit, world ENU)."""

    params: mag.MagParams  # keys of the estimated parameters, configured values of the others
    hard_iron: np.ndarray  # (3,) initial s
    soft_iron: np.ndarray  # (3, 3) initial M
    field: np.ndarray  # (3,) initial h
    field_norm: float  # |h| gauge: the WMM's norm, else median |z − s| (or corrected readings)
    prior: Mapping[str, np.ndarray]  # prior sigmas of hard_iron, soft_iron (flat), field
    excitation: mag.Excitation | None = None  # of the stage-one rotations at the readings
    diagonal: bool = False  # one axis turned only: soft iron held diagonal (per-axis scale)


@dataclass(frozen=True)
class MagStart:
    """Every magnetometer's initial guess; the world yaw turning the first one's field north."""

    mags: tuple[MagInit, ...]
    yaw: float
    notes: tuple[str, ...]


def tilt_rotation(a: np.ndarray) -> np.ndarray:
    """Return a rotation R (body→world) with R·a/|a| = up and no yaw."""
    up = a / np.linalg.norm(a)
    roll = np.arctan2(up[1], up[2])
    pitch = np.arctan2(-up[0], np.hypot(up[1], up[2]))
    return geo.rpy_to_matrix([roll, pitch, 0.0])


def initial_rotations(imu: ImuInputs, nominal: Nominal) -> np.ndarray:
    """Return keyframe rotations (K, 3, 3): the gyro integrated from a gravity-levelled start."""
    q = geo.integrate_gyro(imu.t, imu.rates(nominal), np.zeros(3), imu.t_kf)
    rel = geo.quat_to_matrix(q)
    head = imu.t <= imu.t[0] + 0.2
    r0 = tilt_rotation(imu.accel[head].mean(axis=0))
    return np.einsum("ab,nbc->nac", r0, rel)


def world_scatter(r_s: np.ndarray, z: np.ndarray, s0: np.ndarray, m0: np.ndarray) -> float:
    """Return the median spread of the corrected readings turned into the world, |h|-relative.

    The right s and M make R_S·M⁻¹(z − s) one constant vector (up to slow yaw drift), which a
    plain ellipsoid fit over too few orientations cannot tell from a flattened ellipsoid.
    """
    try:
        w = np.einsum("nab,nb->na", r_s, mag.corrected_field(z, s0, m0))
    except np.linalg.LinAlgError:
        return float("inf")
    dev = np.linalg.norm(w - np.median(w, axis=0), axis=1)
    return float(np.median(dev) / np.median(np.linalg.norm(w, axis=1)))


def start_mags(imu: ImuInputs, mags: tuple[MagInputs, ...], *, rotations: gtsam.Values,
               nominal: Nominal, options: AttitudeOptions) -> MagStart:
    """Guess s, M and h of every magnetometer and pick its keys and priors.

    ``rotations`` are stage one's keyframes (yaw pinned at the first); ``nominal`` its gyro,
    which turns each reading from its keyframe.
    """
    rots = np.array([rotations.atRot3(R(k)).matrix() for k in range(imu.n_kf)])
    rates = imu.rates(nominal)
    notes: list[str] = []
    inits = []
    yaw = 0.0
    for m in mags:
        est = set(m.cfg.effective_estimate)
        if m.cfg.field_unset and m.cfg.field_note() not in notes:
            notes.append(m.cfg.field_note())
        idx, d_r = mag.gyro_delta_rotations(imu.t_kf, imu.t, rates, np.zeros(3), m.t)
        r_s = np.einsum("nab,nbc->nac", rots[idx], d_r) @ m.r_is
        excited = mag.excitation(r_s)
        diagonal = excited.one_axis and "soft_iron" in est
        if diagonal:
            notes.append(f"{m.name}: hard iron and per-axis scale (diagonal soft iron) only: "
                         f"{excited.reason()}")
        s0, m0, norm, corrected = _iron_guess(m, r_s, est, options,
                                              excited if excited.one_axis else None)
        world = np.einsum("nab,nb->na", r_s, corrected)
        heading = float(np.median(np.arctan2(world[:, 0], world[:, 1])))
        h_cfg = np.asarray(m.cfg.param("field"), float)
        if m.index == 0:
            yaw = heading if "field" in est else float(heading - np.arctan2(h_cfg[0], h_cfg[1]))
        if "field" in est and m.earth is not None and not np.any(h_cfg):
            h0 = m.earth.magnetic_frame(m.unit)  # world y is magnetic north here
        elif "field" in est:  # the mean field in the world turned by the first one's yaw
            h0 = gtsam.Rot3.Rz(yaw).matrix() @ np.median(world, axis=0)
            h0 *= norm / np.linalg.norm(h0)
        else:
            h0 = h_cfg
        inits.append(_mag_init(m, est, s0, m0, h0, norm, excited, diagonal))
    return MagStart(mags=tuple(inits), yaw=yaw, notes=tuple(notes))


def _iron_guess(m: MagInputs, r_s: np.ndarray, est: set[str], options: AttitudeOptions,
                one_axis: mag.Excitation | None = None
                ) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """Return initial s, M, the |h| gauge and the readings corrected with them.

    Candidates: the configured values and a plain ellipsoid fit; the one whose corrected
    readings, turned into the world with ``r_s``, scatter least wins. Turned about one axis
    only, the readings lie on a circle: its centre across the axis, the configured hard iron
    along it, and the configured soft iron's diagonal. The |h| gauge is the World Magnetic
    Model's norm where there is one, else the median |z − s|.
    """
    s_cfg = np.asarray(m.cfg.param("hard_iron"), float)
    m_cfg = np.asarray(m.cfg.param("soft_iron"), float)
    if one_axis is not None:
        s0 = mag.one_axis_guess(m.z, one_axis.axis, s_cfg) if "hard_iron" in est else s_cfg
        m0 = np.diag(np.diag(m_cfg)) if "soft_iron" in est else m_cfg
    else:
        candidates = [(s_cfg, m_cfg)]
        try:
            start = mag.fit_ellipsoid(m.z)
            candidates.append((start.hard_iron if "hard_iron" in est else s_cfg,
                               start.soft_iron if "soft_iron" in est else m_cfg))
        except ValueError:
            pass
        scores = [world_scatter(r_s, m.z, s0, m0)
                  if np.linalg.cond(m0) <= options.max_soft_iron_condition else np.inf
                  for s0, m0 in candidates]
        scores[0] = min(scores[0], np.inf)  # the configured guess always stays a candidate
        s0, m0 = candidates[int(np.argmin(scores))]
    norm = float(np.median(np.linalg.norm(m.z - s0, axis=1)))
    b0 = mag.corrected_field(m.z, s0, m0)
    if "soft_iron" in est and "field" in est:  # scale gauge: |h| = the model's, or median |z − s|
        if m.earth is not None:
            norm = float(np.linalg.norm(m.earth.in_unit(m.unit)))
        ratio = float(np.median(np.linalg.norm(b0, axis=1))) / norm
        m0 = np.where(one_axis.held(), m0, m0 * ratio) if one_axis is not None else m0 * ratio
        b0 = mag.corrected_field(m.z, s0, m0)
    else:
        norm = float(np.median(np.linalg.norm(b0, axis=1)))
    return s0, m0, norm, b0


def _mag_init(m: MagInputs, est: set[str], s0: np.ndarray, m0: np.ndarray, h0: np.ndarray,
              norm: float, excited: mag.Excitation | None = None,
              diagonal: bool = False) -> MagInit:
    """Return the keys of what ``est`` lists (configured values for the rest) and the guess.

    ``diagonal``: the soft iron's off-diagonal elements are held at 0 by their prior.
    """
    i = m.index
    params = mag.MagParams(hard_iron_key=H(i) if "hard_iron" in est else None,
                           soft_iron_key=M(i) if "soft_iron" in est else None,
                           field_key=F(i) if "field" in est else None,
                           hard_iron=np.asarray(m.cfg.param("hard_iron"), float),
                           soft_iron=np.asarray(m.cfg.param("soft_iron"), float),
                           field=np.asarray(m.cfg.param("field"), float))
    prior = mag.prior_sigmas(norm)
    if diagonal:
        prior["soft_iron"] = mag.diagonal_sigmas(prior["soft_iron"], excited.held())
    return MagInit(params=params, hard_iron=readonly(s0), soft_iron=readonly(m0),
                   field=readonly(h0), field_norm=norm,
                   prior=MappingProxyType({k: readonly(v) for k, v in prior.items()}),
                   excitation=excited, diagonal=diagonal)


def full_values(imu: ImuInputs, stage_one: gtsam.Values, nominal: Nominal,
                start: MagStart) -> gtsam.Values:
    """Return the full graph's initial values: stage one turned by ``start.yaw``, plus s, M, h."""
    turn = gtsam.Rot3.Rz(start.yaw)
    values = gtsam.Values()
    for k in range(imu.n_kf):
        values.insert(R(k), turn.compose(stage_one.atRot3(R(k))))
    for j in range(imu.n_bias):
        values.insert(B(j), nominal.biases[j])
    if imu.scale_in_full:
        values.insert(S(0), np.array(nominal.scale, float))
    for m in start.mags:
        if m.params.hard_iron_key is not None:
            values.insert(m.params.hard_iron_key, np.asarray(m.hard_iron, float))
        if m.params.soft_iron_key is not None:
            values.insert(m.params.soft_iron_key, np.asarray(m.soft_iron, float).reshape(9))
        if m.params.field_key is not None:
            values.insert(m.params.field_key, np.asarray(m.field, float))
    return values
