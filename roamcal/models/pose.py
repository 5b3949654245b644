"""Absolute pose (PoseStamped, PoseWithCovarianceStamped, Odometry's pose, tf) with its covariance.

A reading is the pose of the source's frame S in the world: R_S = R_k·R_bs, p_S = p_k + R_k·t_bs,
with t_bs the ``lever_arm`` and R_bs = Rz(``yaw_offset``)·R(rotation_rpy) its placement in the
base frame. Sigmas are the message's covariance where it has one (``reading_sigmas``), else the
config's noise. Held placement and all six components: one PriorFactorPose3 per reading (C++).
An estimated placement (``estimate: [lever_arm, yaw_offset]``) or ``planar: true`` (only x, y
and yaw used: planar SLAM/amcl output, whose z, roll and pitch say nothing) turns the readings
into numpy rows over (X_k, c0), errors in the world frame:
[Log(R_k·R_bs·R_zᵀ), p_k + R_k·t_bs − p_z].
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from roamcal import geometry as geo
from roamcal.kinds import SensorKind
from roamcal.models.factors import IntervalRows
from roamcal.models.sensor import (
    FactorSink,
    Frame,
    GraphState,
    LagFactors,
    SensorBase,
    key_index,
    reading_sigmas,
)
from roamcal.models.spec import PLACEMENT, Bound, ModelSpec, NoiseSpec, ParamSpec, Physical

if TYPE_CHECKING:
    from collections.abc import Callable

    import gtsam

    from roamcal.config import SensorConfig
    from roamcal.models.sensor import CalibEntry, CalibLayout, Marginals
    from roamcal.solution import ParamEstimate, SensorResiduals
    from roamcal.stream import SensorData


#: A pose source is planar (2-D SLAM, amcl) when its z spans less than this over the log...
PLANAR_Z_M = 0.02
#: ...and its roll and pitch stay within this.
PLANAR_TILT_RAD = float(np.radians(0.5))


def planar_reason(z: np.ndarray, quat: np.ndarray) -> str | None:
    """Say why a pose series looks planar (z flat, roll and pitch level), or None."""
    ok = np.isfinite(z) & np.isfinite(quat).all(axis=1)
    if ok.sum() < 2:
        return None
    z_span = float(np.ptp(z[ok]))
    tilt = float(np.abs(geo.matrix_to_rpy(geo.quat_to_matrix(quat[ok]))[:, :2]).max())
    if z_span >= PLANAR_Z_M or tilt >= PLANAR_TILT_RAD:
        return None
    return (f"planar: over the log z spans {z_span * 100:.2g} cm and |roll|, |pitch| stay "
            f"within {np.degrees(tilt):.2g} deg (a 2-D source: amcl or 2-D SLAM), so only x, y "
            f"and yaw are used; set false for a source that measures height and tilt")


def planar_source(data: SensorData) -> str | None:
    """Say why a pose sensor's readings look planar (:func:`planar_reason`), or None."""
    if not len(data):
        return None
    return planar_reason(data.table["z"].to_numpy(dtype=float),
                         data.values("qw", "qx", "qy", "qz"))


@dataclass(frozen=True)
class PoseInput:
    """One absolute-pose sensor's readings: x y z qw qx qy qz and [roll pitch yaw x y z] sigmas."""

    name: str
    t_s: np.ndarray
    values: np.ndarray
    sigma: np.ndarray
    config: SensorConfig


def prepare_input(d: SensorData, c: SensorConfig, t0: int, t_imu: np.ndarray) -> PoseInput:
    """Return one pose sensor's finite readings within the IMU's span, with sigmas."""
    noise = {**SPEC.noise_defaults, **c.noise}
    vals = d.values("x", "y", "z", "qw", "qx", "qy", "qz")
    sig = reading_sigmas(d, ("var_roll", "var_pitch", "var_yaw", "var_x", "var_y", "var_z"),
                         [noise["rotation"]] * 3 + [noise["position"]] * 3)
    ts = (d.t_ns - t0).astype(np.float64) * 1e-9
    inside = (ts >= t_imu[0]) & (ts <= t_imu[-1]) & np.all(np.isfinite(vals), axis=1)
    return PoseInput(c.name, ts[inside], vals[inside], sig[inside], c)


SPEC = ModelSpec(
    kind="pose",
    params=(
        ParamSpec("lever_arm", (3,), "m", [0.0, 0.0, 0.0], [0.5] * 3,
                  "position of the pose's frame in the base frame (starts at position:)",
                  PLACEMENT,
                  # a tracked frame on the robot (marker, camera, laser): within 10 m of the base
                  Physical("a tracked frame outside any ground vehicle", -10.0, 10.0)),
        ParamSpec("yaw_offset", (), "rad", 0.0, 0.5,
                  "yaw of the pose's frame in the base frame, on top of rotation_rpy",
                  Bound(-7.0, 7.0, "an angle in radians"),
                  Physical("more than a half turn: the frames are mixed up", -3.2, 3.2)),
    ),
    noise=(
        NoiseSpec("position", "m", 0.1, "position sigma when the message has none"),
        NoiseSpec("rotation", "rad", 0.05, "rotation sigma when the message has none"),
    ),
)


def add_factors(graph: gtsam.NonlinearFactorGraph, pose_keys: list[int], poses: np.ndarray,
                sigma: np.ndarray, t_bs: gtsam.Pose3) -> None:
    """Add a pose prior per reading; ``poses`` (n, 7) = x y z qw qx qy qz of the sensor frame.

    ``sigma`` (n, 6) is [roll, pitch, yaw, x, y, z] (GTSAM's Pose3 tangent order).
    """
    import gtsam

    inv = t_bs.inverse()
    for key, row, s in zip(pose_keys, poses, sigma, strict=True):
        meas = gtsam.Pose3(gtsam.Rot3.Quaternion(*row[3:7]), row[:3]).compose(inv)
        graph.add(gtsam.PriorFactorPose3(key, meas, gtsam.noiseModel.Diagonal.Sigmas(s)))


#: Components of a pose reading's residual (world frame), in the order of its rows.
COMPONENTS = ("roll", "pitch", "yaw", "x", "y", "z")
#: The components ``planar: true`` keeps.
PLANAR = (2, 3, 4)
#: Sigma of the fixed-lag prior on the components a planar source does not give.
LOOSE = 1e3


def placement(cfg: SensorConfig, lever: np.ndarray | None = None,
              yaw: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Return (R_bs, t_bs) of the pose's frame in the base frame (config or given values)."""
    t_bs = np.asarray(cfg.param("lever_arm") if lever is None else lever, float)
    psi = float(cfg.param("yaw_offset")) if yaw is None else yaw
    r_rpy = geo.rpy_to_matrix(np.asarray(cfg.rotation_rpy, float))
    return geo.rpy_to_matrix(np.array([0.0, 0.0, psi])) @ r_rpy, t_bs


def pose_errors(rot: np.ndarray, pos: np.ndarray, r_bs: np.ndarray, t_bs: np.ndarray,
                values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return world-frame errors (n, 6) [Log(R·R_bs·R_zᵀ), p + R·t_bs − p_z] and Jl⁻¹ (n, 3, 3).

    ``rot``/``pos`` are the base poses at the readings, ``values`` (n, 7) x y z qw qx qy qz.
    """
    r_z = geo.quat_to_matrix(values[:, 3:7])
    e_r = geo.so3_log(rot @ r_bs @ np.swapaxes(r_z, 1, 2))
    e_p = pos + rot @ t_bs - values[:, :3]
    return np.hstack([e_r, e_p]), geo.so3_jr_inv(-e_r)


@dataclass
class PoseSensor(SensorBase):
    """An absolute-pose source in the vehicle graph: a pose prior at each reading's keyframe.

    Readings more than 2 ms from a keyframe (a source faster than the keyframes) are skipped.
    As numpy rows (see the module docstring) when its placement is estimated or it is planar.
    """

    GROUP: ClassVar[int] = 2
    LAG_GROUP: ClassVar[int] = 2

    name: str
    kind: SensorKind
    source: PoseInput
    kidx: np.ndarray
    near: np.ndarray
    slots: tuple[CalibEntry | None, ...] = (None, None)
    n_calib: int = 0

    @classmethod
    def create(cls, source: PoseInput, frame: Frame) -> PoseSensor:
        """Return the sensor with each reading's keyframe."""
        kidx = key_index(frame.t_key, source.t_s)
        near = np.abs(frame.t_key[kidx] - source.t_s) < 2e-3
        return cls(source.name, SensorKind.POSE, source, kidx, near)

    @property
    def planar(self) -> bool:
        """True when only x, y and yaw of the readings are used (``planar: true``)."""
        return bool(getattr(self.source.config, "planar", False))

    @property
    def as_rows(self) -> bool:
        """True when the readings are numpy rows (placement estimated, or planar)."""
        est = self.source.config.estimate
        return self.planar or "lever_arm" in est or "yaw_offset" in est

    @property
    def components(self) -> tuple[int, ...]:
        """The indices of COMPONENTS it uses."""
        return PLANAR if self.planar else tuple(range(6))

    def calibration(self) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """Return its estimated placement parameters, in spec order."""
        c = self.source.config
        return [(p.name, np.asarray(c.param(p.name), float), np.asarray(p.prior_sigma, float))
                for p in SPEC.params if p.name in c.estimate]

    def bind(self, layout: CalibLayout) -> None:
        """Take its slots in c0."""
        self.slots = (layout.find(self.name, "lever_arm"), layout.find(self.name, "yaw_offset"))
        self.n_calib = layout.dim

    def placement_at(self, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return (R_bs, t_bs) at the calibration vector (estimated entries read from c0)."""
        lev, yaw = self.slots
        return placement(self.source.config,
                         None if lev is None else c[lev.start:lev.start + 3],
                         None if yaw is None else float(c[yaw.start]))

    def rows(self, rot: np.ndarray, pos: np.ndarray, c: np.ndarray) -> IntervalRows:
        """Return whitened rows per reading at a keyframe, over (X_k, c0).

        A reading at keyframe k < N−1 sits in interval k on X_k; one at the last keyframe in
        interval N−2 on X_{k+1}.
        """
        n = len(rot)
        sel = np.flatnonzero(self.near)
        k = self.kidx[sel]
        r_bs, t_bs = self.placement_at(c)
        rk, pk = rot[k], pos[k]
        e, jl = pose_errors(rk, pk, r_bs, t_bs, self.source.values[sel])
        m = len(sel)
        jx = np.zeros((m, 6, 6))
        jx[:, :3, :3] = jl @ rk
        jx[:, 3:, :3] = -rk @ geo.hat(t_bs)
        jx[:, 3:, 3:] = rk
        jc = np.zeros((m, 6, self.n_calib))
        lev, yaw = self.slots
        if lev is not None:
            jc[:, 3:, lev.start:lev.start + 3] = rk
        if yaw is not None:
            jc[:, :3, yaw.start] = np.einsum("nij,nj->ni", jl, rk[:, :, 2])
        comp = list(self.components)
        w = 1.0 / self.source.sigma[sel][:, comp]
        e, jx, jc = e[:, comp] * w, jx[:, comp] * w[:, :, None], jc[:, comp] * w[:, :, None]
        last = k >= n - 1
        interval = np.where(last, n - 2, k)
        zero = np.zeros_like(jx)
        jx0 = np.where(last[:, None, None], zero, jx)
        jx1 = np.where(last[:, None, None], jx, zero)
        order = np.argsort(interval, kind="stable")
        return IntervalRows(interval[order], e[order], jx0[order], jx1[order], jc[order])

    def row_source(self, rot: np.ndarray, pos: np.ndarray, c: np.ndarray
                   ) -> Callable[[int, int], IntervalRows] | None:
        """Return a slicer of its rows (None when its readings are C++ pose priors)."""
        if not self.as_rows:
            return None
        from roamcal.models.sensor import slice_rows

        whole = self.rows(rot, pos, c)
        return lambda lo, hi: slice_rows(whole, lo, hi)

    def row_error(self, rot: np.ndarray, pos: np.ndarray, c: np.ndarray) -> float:
        """Return ½·Σ e² of its rows (0 as C++ factors)."""
        if not self.as_rows:
            return 0.0
        e = self.rows(rot, pos, c).e
        return 0.5 * float(np.sum(e * e))

    def residuals(self, state: GraphState) -> SensorResiduals:
        """Return per-reading residuals (prediction − reading, world frame) and whitened ones.

        Every reading near a keyframe; a planar source's unused components are reported too
        (their whitened values are NaN: they do not enter the solve).
        """
        import pandas as pd

        from roamcal.solution import SensorResiduals

        sel = np.flatnonzero(self.near)
        k = self.kidx[sel]
        r_bs, t_bs = self.placement_at(state.c)
        e, _ = pose_errors(state.rot[k], state.pos[k], r_bs, t_bs, self.source.values[sel])
        w = e / self.source.sigma[sel]
        unused = [i for i in range(6) if i not in self.components]
        w[:, unused] = np.nan
        cols: dict[str, object] = {"t_ns": state.frame.stamps(self.source.t_s[sel])}
        for i, name in enumerate(COMPONENTS):
            cols[name] = e[:, i]
        for i, name in enumerate(COMPONENTS):
            cols[f"w_{name}"] = w[:, i]
        cols["downweighted"] = np.zeros(len(sel), bool)
        return SensorResiduals(self.name, "pose", COMPONENTS, ("rad",) * 3 + ("m",) * 3,
                               pd.DataFrame(cols), 0)

    def estimates(self, state: GraphState, marginals: Marginals) -> list[ParamEstimate]:
        """Return its placement parameters, with sigmas where estimated."""
        from roamcal.solution import ParamEstimate

        csig = np.sqrt(np.diag(marginals.calib)) if marginals.calib is not None else None
        lev, yaw = self.slots
        c = self.source.config
        out = []
        for p, slot in zip(SPEC.params, (lev, yaw), strict=True):
            if slot is not None:
                val = state.c[slot.start:slot.start + slot.size]
                sig = None if csig is None else csig[slot.start:slot.start + slot.size]
            else:
                val, sig = np.asarray(c.param(p.name), float), None
            val = np.asarray(val, float).reshape(p.shape)
            sig = None if sig is None else np.asarray(sig).reshape(p.shape)
            out.append(ParamEstimate(self.name, p.name, val, sig, p.unit, slot is not None,
                                     np.asarray(p.prior_sigma, float)))
        return out

    def _into(self, graph: object, c: np.ndarray | None = None) -> list[int]:
        """Add the pose priors to anything with ``add``; return their keyframes.

        The placement is the config's, or the one at ``c``; a planar source's priors leave
        z, roll and pitch loose (:data:`LOOSE`), about right for a vehicle near level.
        """
        import gtsam
        from gtsam.symbol_shorthand import X

        r_bs, t = (placement(self.source.config) if c is None else self.placement_at(c))
        t_bs = gtsam.Pose3(gtsam.Rot3(r_bs), t)
        keys = [int(k) for k in self.kidx[self.near]]
        sigma = self.source.sigma[self.near].copy()
        if self.planar:
            sigma[:, [0, 1, 5]] = LOOSE
        add_factors(graph, [X(k) for k in keys], self.source.values[self.near], sigma, t_bs)
        return keys

    def add_factors(self, sink: FactorSink, values: gtsam.Values) -> None:
        """Add one pose prior per reading at a keyframe (none when it gives numpy rows)."""
        if not self.as_rows:
            self._into(sink.to(self.name, "poses"))

    def fixed_lag_factors(self, state: GraphState) -> LagFactors:
        """Return keyframe k → the pose priors at k (placement held at the state's)."""
        import gtsam

        g = gtsam.NonlinearFactorGraph()
        out: LagFactors = {}
        for i, k in enumerate(self._into(g, state.c if self.as_rows else None)):
            out.setdefault(k, []).append(g.at(i))
        return out
