"""GNSS model: antenna position = p + R·lever_arm, in the local ENU frame at the datum.

Parameter ``lever_arm`` [m] is the antenna position in the base frame (defaults to the
sensor's ``position``). A robust kernel keeps a jumping fix from dragging the solution.

Parameter ``time_offset`` dt [s]: a fix stamped t is the antenna at IMU time τ = t − dt. With
dt = 0 and not estimated, each fix is a C++ ``GPSFactorArm(Calib)`` at its own keyframe (the
keyframes are laid at the fixes). Otherwise the fixes are numpy rows (:func:`antenna_rows`):
the pose at τ is interpolated between the keyframes j, j+1 around it,
p(τ) = p_j + s·(p_j+1 − p_j), R(τ) = R_j·Exp(s·φ_j), s = (τ − t_j)/Δ_j, φ_j = Log(R_jᵀR_j+1), so

    e = p(τ) + R(τ)·l − z,     ∂e/∂dt = −[(p_j+1 − p_j) + R(τ)·(φ_j × l)] / Δ_j,

the antenna's mean velocity over the interval. This holds for lags longer than the keyframe
spacing (real logs show up to a second), where a first-order step from the keyframe at the
stamp would not. A row touches (X_j, X_j+1, c0) only, so the lever arm and the offset both
live in c0 and the fixes ride in the interval factors the odometry already makes: no extra
factor, no extra key, one vectorised pass per iteration (about 2 ms per 10 000 fixes).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from roamcal import geometry as geo
from roamcal.errors import SolveError
from roamcal.kinds import SensorKind
from roamcal.models import factors as fx
from roamcal.models.sensor import (
    CalibEntry,
    CalibLayout,
    FactorSink,
    Frame,
    GraphState,
    LagFactors,
    Marginals,
    SensorBase,
    key_index,
    reading_sigmas,
    slice_rows,
)
from roamcal.models.spec import PLACEMENT, TIME_OFFSET, ModelSpec, NoiseSpec, ParamSpec, Physical

if TYPE_CHECKING:
    from collections.abc import Callable

    import gtsam

    from roamcal.config import Datum, SensorConfig
    from roamcal.solution import ParamEstimate, SensorResiduals
    from roamcal.stream import SensorData


@dataclass(frozen=True)
class GnssInput:
    """One GNSS sensor's fixes in ENU at the datum, with sigmas (m)."""

    name: str
    t_s: np.ndarray
    enu: np.ndarray
    sigma: np.ndarray
    robust: str
    robust_k: float
    lever_arm: np.ndarray
    estimate: bool
    time_offset: float = 0.0
    estimate_offset: bool = False

    @property
    def timed(self) -> bool:
        """True when the fixes need the time-offset model (dt estimated or non-zero)."""
        return self.estimate_offset or self.time_offset != 0.0


def gnss_enu(data: SensorData, datum: Datum) -> np.ndarray:
    """Return fixes as ENU metres at the datum (lat/lon/alt converted, x/y/z kept)."""
    if data.has("x", "y", "z"):
        return data.values("x", "y", "z")
    lat, lon, alt = (data.values("lat", "lon", "alt")[:, i] for i in range(3))
    return geo.geodetic_to_enu(lat, lon, alt, (datum.lat, datum.lon, datum.alt))


def gnss_sigma(data: SensorData, cfg: SensorConfig) -> np.ndarray:
    """Return per-fix ENU sigmas: the message covariance, or the config's noise."""
    noise = {**SPEC.noise_defaults, **cfg.noise}
    return reading_sigmas(data, ("var_e", "var_n", "var_u"),
                          [noise["position"], noise["position"], noise["vertical"]])


def prepare_input(d: SensorData, c: SensorConfig, t0: int, t_imu: np.ndarray,
                datum: Datum) -> GnssInput:
    """Return one GNSS sensor's finite fixes within the IMU's span (SolveError if < 5)."""
    noise = {**SPEC.noise_defaults, **c.noise}
    enu = gnss_enu(d, datum)
    ok = np.all(np.isfinite(enu), axis=1)
    ts = ((d.t_ns - t0).astype(np.float64) * 1e-9)[ok]
    inside = (ts >= t_imu[0]) & (ts <= t_imu[-1])
    if np.count_nonzero(inside) < 5:
        raise SolveError(f"GNSS sensor {d.name!r} has {np.count_nonzero(inside)} fixes within "
                         f"the IMU's time span: check that both come from the same run")
    return GnssInput(d.name, ts[inside], enu[ok][inside], gnss_sigma(d, c)[ok][inside],
                     c.robust, float(noise["robust_k"]), np.asarray(c.param("lever_arm"), float),
                     "lever_arm" in c.estimate, float(c.param("time_offset")),
                     "time_offset" in c.estimate)


SPEC = ModelSpec(
    kind="gnss",
    params=(ParamSpec("lever_arm", (3,), "m", [0.0, 0.0, 0.0], [0.5] * 3, "antenna position",
                      PLACEMENT,
                      # an antenna on the vehicle: no ground vehicle is 10 m from its base frame
                      Physical("an antenna outside any ground vehicle", -10.0, 10.0)),
            TIME_OFFSET),
    noise=(
        NoiseSpec("position", "m", 1.0, "fix sigma when the message has no covariance"),
        NoiseSpec("vertical", "m", 2.0, "vertical sigma when the message has no covariance"),
        NoiseSpec("robust_k", "sigma", 3.0, "robust kernel threshold, in sigmas"),
    ),
    unit_keys=("position",),
)


def noise_model(sigma: np.ndarray, robust: str, k: float) -> gtsam.noiseModel.Base:
    """Return the fix's Gaussian model, wrapped in a Huber or Cauchy kernel when asked."""
    import gtsam

    base = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigma, dtype=float))
    if robust == "huber":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(k), base)
    if robust == "cauchy":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(k), base)
    return base


def add_factors(graph: gtsam.NonlinearFactorGraph, pose_keys: list[int], enu: np.ndarray,
                sigma: np.ndarray, robust: str, k: float, lever_key: int | None,
                lever_arm: np.ndarray) -> None:
    """Add one GPS factor per fix at its own keyframe: antenna = p + R·lever_arm."""
    import gtsam

    for key, z, s in zip(pose_keys, enu, sigma, strict=True):
        model = noise_model(s, robust, k)
        if lever_key is None:
            graph.add(gtsam.GPSFactorArm(key, z, lever_arm, model))
        else:
            graph.add(gtsam.GPSFactorArmCalib(key, lever_key, z, model))


@dataclass(frozen=True)
class AntennaAt:
    """The antenna predicted at the fixes' IMU times τ = t − dt, with its derivatives.

    ``interval``/``frac``: the keyframe interval j of each τ and s in it; ``pred`` (n, 3) the
    antenna; ``jp0``/``jp1`` (n, 3, 6) ∂pred/∂X_j, ∂pred/∂X_j+1 (Pose3 tangent, rotation
    first); ``jl`` (n, 3, 3) ∂pred/∂lever; ``jdt`` (n, 3) ∂pred/∂dt.
    """

    interval: np.ndarray
    frac: np.ndarray
    pred: np.ndarray
    jp0: np.ndarray
    jp1: np.ndarray
    jl: np.ndarray
    jdt: np.ndarray


def antenna_at(frame: Frame, rot: np.ndarray, pos: np.ndarray, t_s: np.ndarray,
               lever: np.ndarray, dt: float) -> AntennaAt:
    """Return the antenna at IMU times t_s − dt, interpolated between keyframes (module doc)."""
    tau = t_s - dt
    j, s = frame.interval_of(tau)
    span = frame.t_key[j + 1] - frame.t_key[j]
    rt, d0, d1 = fx.interpolate_rotation(rot, j, s)
    dp = pos[j + 1] - pos[j]
    rl = rt @ lever
    pred = pos[j] + s[:, None] * dp + rl
    m = -rt @ geo.hat(lever)  # d(R(τ)·l)/dε, R(τ) ← R(τ)·Exp(ε)
    n = len(tau)
    jp0 = np.zeros((n, 3, 6))
    jp1 = np.zeros((n, 3, 6))
    jp0[:, :, :3] = m @ d0
    jp1[:, :, :3] = m @ d1
    jp0[:, :, 3:] = (1.0 - s)[:, None, None] * rot[j]
    jp1[:, :, 3:] = s[:, None, None] * rot[j + 1]
    phi = geo.so3_log(np.swapaxes(rot[j], 1, 2) @ rot[j + 1])
    jdt = -(dp + np.einsum("nij,nj->ni", rt, np.cross(phi, lever))) / span[:, None]
    return AntennaAt(j, s, pred, jp0, jp1, rt, jdt)


def robust_weights(d: np.ndarray, robust: str, k: float) -> tuple[np.ndarray, np.ndarray]:
    """Return (row weight √w, cost ρ) per whitened fix norm d, as GTSAM's kernels define them."""
    if robust == "huber":
        big = d > k
        return (np.where(big, np.sqrt(k / np.maximum(d, 1e-300)), 1.0),
                np.where(big, k * d - 0.5 * k * k, 0.5 * d * d))
    if robust == "cauchy":
        q = 1.0 + (d / k) ** 2
        return 1.0 / np.sqrt(q), 0.5 * k * k * np.log(q)
    return np.ones_like(d), 0.5 * d * d


@dataclass
class GnssSensor(SensorBase):
    """A GNSS receiver in the vehicle graph (see the module docstring for its two forms).

    Without a time offset: one GPSFactorArm per fix at its own keyframe, ``lever_key`` the
    lever arm's node (``l<index>``) when it is estimated, else None. With one (``timed``):
    numpy rows, the estimated lever arm and offset in c0 (``slots``), no node of its own.
    """

    GROUP: ClassVar[int] = 1
    LAG_GROUP: ClassVar[int] = 2

    name: str
    kind: SensorKind
    source: GnssInput
    kidx: np.ndarray
    lever_key: int | None
    frame: Frame | None = None
    slots: tuple[CalibEntry | None, CalibEntry | None] = (None, None)  # lever arm, offset
    n_calib: int = 0

    @classmethod
    def create(cls, source: GnssInput, frame: Frame, *, index: int) -> GnssSensor:
        """Return the sensor; ``index`` numbers the GNSS sensors (its lever arm's key)."""
        import gtsam

        kidx = key_index(frame.t_key, source.t_s)
        lk = gtsam.Symbol("l", index).key() if source.estimate and not source.timed else None
        return cls(source.name, SensorKind.GNSS, source, kidx, lk, frame)

    @property
    def timed(self) -> bool:
        """True when the fixes are numpy rows with a time offset (module docstring)."""
        return self.source.timed

    def add_factors(self, sink: FactorSink, values: gtsam.Values) -> None:
        """Add the lever arm's node and prior (when estimated) and the fixes' factors."""
        import gtsam
        from gtsam.symbol_shorthand import X

        src = self.source
        if self.timed:
            return
        if self.lever_key is not None:
            values.insert(self.lever_key, src.lever_arm)
            sig = np.asarray(SPEC.param("lever_arm").prior_sigma, float)
            sink.to(self.name, "lever_prior").add(gtsam.PriorFactorPoint3(
                self.lever_key, src.lever_arm, gtsam.noiseModel.Diagonal.Sigmas(sig)))
        add_factors(sink.to(self.name, "fixes"), [X(int(k)) for k in self.kidx], src.enu,
                    src.sigma, src.robust, src.robust_k, self.lever_key, src.lever_arm)

    # ------------------------------------------------------------------ timed: rows in c0

    def calibration(self) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """Return the lever arm and offset it estimates in c0 (timed form only)."""
        if not self.timed:
            return []
        src, out = self.source, []
        if src.estimate:
            out.append(("lever_arm", src.lever_arm,
                        np.asarray(SPEC.param("lever_arm").prior_sigma, float)))
        if src.estimate_offset:
            out.append(("time_offset", np.asarray(src.time_offset, float),
                        np.asarray(TIME_OFFSET.prior_sigma, float)))
        return out

    def bind(self, layout: CalibLayout) -> None:
        """Take its slots in c0."""
        self.slots = (layout.find(self.name, "lever_arm"), layout.find(self.name, "time_offset"))
        self.n_calib = layout.dim

    def params(self, c: np.ndarray) -> tuple[np.ndarray, float]:
        """Return (lever arm, time offset) at c0 (the configured values where fixed)."""
        lev, off = self.slots
        lever = c[lev.start:lev.start + 3] if lev is not None else self.source.lever_arm
        dt = float(c[off.start]) if off is not None else self.source.time_offset
        return np.asarray(lever, float), dt

    def _frame(self) -> Frame:
        """Return the keyframe times it was built against."""
        assert self.frame is not None
        return self.frame

    def rows(self, rot: np.ndarray, pos: np.ndarray, c: np.ndarray) -> fx.IntervalRows:
        """Return one whitened 3-row block per fix, robust-weighted (module docstring)."""
        src = self.source
        lever, dt = self.params(c)
        at = antenna_at(self._frame(), rot, pos, src.t_s, lever, dt)
        e = (at.pred - src.enu) / src.sigma
        sw = robust_weights(np.linalg.norm(e, axis=1), src.robust, src.robust_k)[0]
        w = (sw[:, None] / src.sigma)[:, :, None]
        jc = np.zeros((len(e), 3, self.n_calib))
        lev, off = self.slots
        if lev is not None:
            jc[:, :, lev.start:lev.start + 3] = at.jl
        if off is not None:
            jc[:, :, off.start] = at.jdt
        return fx.IntervalRows(at.interval, e * sw[:, None], at.jp0 * w, at.jp1 * w, jc * w)

    def row_source(self, rot: np.ndarray, pos: np.ndarray, c: np.ndarray
                   ) -> Callable[[int, int], fx.IntervalRows] | None:
        """Return a slicer of its rows (timed form), else None (C++ factors)."""
        if not self.timed:
            return None
        whole = self.rows(rot, pos, c)
        return lambda lo, hi: slice_rows(whole, lo, hi)

    def row_error(self, rot: np.ndarray, pos: np.ndarray, c: np.ndarray) -> float:
        """Return Σ ρ of its fixes' whitened norms (timed form; 0 otherwise)."""
        if not self.timed:
            return 0.0
        src = self.source
        lever, dt = self.params(c)
        at = antenna_at(self._frame(), rot, pos, src.t_s, lever, dt)
        d = np.linalg.norm((at.pred - src.enu) / src.sigma, axis=1)
        return float(np.sum(robust_weights(d, src.robust, src.robust_k)[1]))

    # ------------------------------------------------------------------ after the solve

    def lever(self, values: gtsam.Values, c: np.ndarray | None = None) -> np.ndarray:
        """Return the lever arm at the values (the configured one when fixed).

        In the timed form it lives in c0: ``c`` when given, else the graph's ``c0`` value.
        """
        if self.timed:
            if self.slots[0] is None:
                return self.source.lever_arm
            if c is None:
                import gtsam

                c = values.atVector(gtsam.Symbol("c", 0).key())
            return self.params(c)[0]
        if self.lever_key is None:
            return self.source.lever_arm
        return values.atPoint3(self.lever_key)

    def predicted(self, state: GraphState) -> np.ndarray:
        """Return the antenna predicted for each fix at the state (at t − dt when timed)."""
        if self.timed:
            lever, dt = self.params(state.c)
            return antenna_at(state.frame, state.rot, state.pos, self.source.t_s, lever,
                              dt).pred
        kidx = self.kidx
        return state.pos[kidx] + state.rot[kidx] @ self.lever(state.values)

    def residuals(self, state: GraphState) -> SensorResiduals:
        """Return per-fix residuals (antenna prediction − fix) in ENU, whitened, with outliers."""
        import pandas as pd

        from roamcal.solution import SensorResiduals

        src = self.source
        r = self.predicted(state) - src.enu
        w = r / src.sigma
        d = np.linalg.norm(w, axis=1)
        down = d > src.robust_k if src.robust != "none" else np.zeros(len(d), bool)
        tab = pd.DataFrame({"t_ns": state.frame.stamps(src.t_s),
                            "e": r[:, 0], "n": r[:, 1], "u": r[:, 2],
                            "w_e": w[:, 0], "w_n": w[:, 1], "w_u": w[:, 2], "downweighted": down})
        return SensorResiduals(self.name, "gnss", ("e", "n", "u"), ("m", "m", "m"), tab,
                               int(np.count_nonzero(down)))

    def estimates(self, state: GraphState, marginals: Marginals) -> list[ParamEstimate]:
        """Return the lever arm and time offset, with marginal sigmas where estimated."""
        from roamcal.solution import ParamEstimate

        p = SPEC.param("lever_arm")
        csig = (np.sqrt(np.diag(marginals.calib)) if marginals.calib is not None else None)
        lev, off = self.slots
        if self.timed:
            est = lev is not None
            sig = csig[lev.start:lev.start + 3] if est and csig is not None else None
        else:
            est = self.lever_key is not None
            cov = marginals.lever.get(self.name)
            sig = np.sqrt(np.diag(cov)) if est and cov is not None else None
        lever = np.asarray(self.lever(state.values, state.c if self.timed else None))
        dt = self.params(state.c)[1] if self.timed else self.source.time_offset
        osig = (np.array(csig[off.start]) if off is not None and csig is not None else None)
        return [ParamEstimate(self.name, "lever_arm", lever, sig, p.unit, est,
                              np.asarray(p.prior_sigma, float)),
                ParamEstimate(self.name, "time_offset", np.array(dt), osig, TIME_OFFSET.unit,
                              off is not None, np.asarray(TIME_OFFSET.prior_sigma, float))]

    def fixed_lag_factors(self, state: GraphState) -> LagFactors:
        """Return keyframe k → GPS factors of the fixes at k (calibration held at the state's).

        In the timed form each fix is first moved to where the antenna was at its stamp (by
        the state's antenna motion over dt), so the replay keeps one factor per fix.
        """
        import gtsam
        from gtsam.symbol_shorthand import X

        src = self.source
        lever = np.asarray(self.lever(state.values, state.c if self.timed else None), float)
        enu = src.enu
        if self.timed:
            at_stamp = antenna_at(state.frame, state.rot, state.pos, src.t_s, lever, 0.0).pred
            enu = enu + at_stamp - self.predicted(state)
        g = gtsam.NonlinearFactorGraph()
        add_factors(g, [X(int(k)) for k in self.kidx], enu, src.sigma, src.robust,
                    src.robust_k, None, lever)
        out: LagFactors = {}
        for i, k in enumerate(self.kidx.tolist()):
            out.setdefault(int(k), []).append(g.at(i))
        return out
