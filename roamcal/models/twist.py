"""The base of the odometry-type kinds (ackermann, diff_drive, odometry): a planar twist model.

A kind module gives its ``SPEC``, the reading ``COLUMNS`` and ``MODEL``, a function
``(*readings, *params) -> (v, ω, dv/dθ, dω/dθ)``; this base does the rest. Readings at 50 Hz are
not per-sample factors: they are integrated per keyframe interval with numpy
(:mod:`roamcal.models.factors`) into whitened rows [x, y, z, yaw] over (X_k, X_k+1, c0), which
the solver re-linearises in bulk each iteration. Every kind has a ``time_offset`` (last in its
SPEC, not a MODEL argument): each reading's hold period moves to its IMU time, stamp − offset
(:meth:`TwistSensor.pieces_at`). In the fixed-lag replay the calibrated motion
of an interval becomes one BetweenFactorPose3.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from roamcal import geometry as geo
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
    slice_rows,
)
from roamcal.models.spec import TIME_OFFSET, ModelSpec

if TYPE_CHECKING:
    import pandas as pd

    from roamcal.config import SensorConfig
    from roamcal.solution import ParamEstimate, SensorResiduals
    from roamcal.stream import SensorData

#: The largest odometry lag :meth:`TwistSensor.yaw_rate_lag` looks for (s), and the weakest
#: yaw-rate correlation it trusts.
MAX_LAG_S = 1.0
MIN_LAG_CORRELATION = 0.7
#: Sigma on the odometer's relative roll/pitch in the fixed-lag factor (the model says nothing).
LOOSE_TILT_RAD = 0.1
#: The time-offset column is taken from readings smoothed over this long (s; see ``rows``).
SHIFT_SMOOTH_S = 0.3
COMPONENTS = ("speed", "yaw_rate", "lateral", "vertical")


def smoothed(t_s: np.ndarray, x: np.ndarray, span_s: float | None = None) -> np.ndarray:
    """Return a per-reading series smoothed over about ``span_s`` (Savitzky-Golay, quadratic).

    ``span_s`` None: :data:`SHIFT_SMOOTH_S`. As it is for a span of 0 or when there are too
    few readings for a window of five.
    """
    from scipy.signal import savgol_filter

    span_s = SHIFT_SMOOTH_S if span_s is None else span_s
    if len(t_s) < 6 or span_s <= 0:
        return x
    period = float(np.median(np.diff(t_s)))
    n = max(5, int(span_s / period) | 1)  # odd, at least five readings
    if n >= len(x):
        return x
    return savgol_filter(x, n, 2, axis=0)


@dataclass
class TwistSensor(SensorBase):
    """An odometry-type sensor integrated per keyframe interval (subclassed per kind)."""

    SPEC: ClassVar[ModelSpec]
    COLUMNS: ClassVar[tuple[str, ...]]
    MODEL: ClassVar[Callable[..., tuple[np.ndarray, ...]]]
    GROUP: ClassVar[int] = 3
    LAG_GROUP: ClassVar[int] = 1

    name: str
    kind: SensorKind
    config: SensorConfig
    t_s: np.ndarray
    z: tuple[np.ndarray, ...]
    fixed: np.ndarray
    r_bs: np.ndarray
    t_bs: np.ndarray
    sigma: np.ndarray  # per reading: speed, lateral, vertical, yaw_rate
    pieces: fx.TwistPieces  # at the configured time offset dt0
    t_key: np.ndarray
    dt0: float = 0.0
    slip_var: np.ndarray | None = None  # (n_int, 4): the slip noise's variance per interval
    slots: tuple[CalibEntry | None, ...] = ()
    n_calib: int = 0
    _cache: list[tuple[float, fx.TwistPieces]] = field(default_factory=list, repr=False)

    # ------------------------------------------------------------------ per-kind model

    @classmethod
    def readings(cls, data: SensorData) -> tuple[np.ndarray, ...]:
        """Return the reading columns the kind's model takes (all rows, as recorded)."""
        vals = data.values(*cls.COLUMNS)
        return tuple(vals[:, i] for i in range(vals.shape[1]))

    @classmethod
    def finite_readings(cls, data: SensorData) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
        """Return the mask of readings whose every column is finite, and those readings."""
        z = cls.readings(data)
        ok = np.all(np.isfinite(np.column_stack(z)), axis=1)
        return ok, tuple(a[ok] for a in z)

    @classmethod
    def reverse_speed(cls, z: tuple[np.ndarray, ...], th: np.ndarray) -> np.ndarray:
        """Return the signed speed the initial guess tests for reversing (< −0.3 m/s).

        ``th`` is in SPEC order; its last entry, the time offset, does not enter the model.
        """
        return cls.speed(z, th)

    @classmethod
    def n_model(cls) -> int:
        """Return how many of the SPEC's parameters the MODEL takes (all but ``time_offset``)."""
        names = cls.SPEC.param_names
        assert names[-1] == TIME_OFFSET.name, f"{cls.SPEC.kind}: time_offset must come last"
        return len(names) - 1

    @classmethod
    def yaw_rate_lag(cls, data: SensorData, cfg: SensorConfig, t_s: np.ndarray,
                     t_imu: np.ndarray, gyro_yaw: np.ndarray) -> tuple[float, float] | None:
        """Return (lag s, correlation) of the odometry's yaw rate behind the gyro's, or None.

        The start of an estimated ``time_offset``: a reading stamped t shows the motion at
        t − lag. Both yaw rates are put on a 100 Hz grid and cross-correlated (FFT) over
        ±:data:`MAX_LAG_S` as a partial correlation given the odometry's speed (unequal start
        radii put speed into its yaw rate); the peak is refined by a parabola. None when the
        drive barely turns or the peak is weak (correlation under
        :data:`MIN_LAG_CORRELATION`): the offset then starts at its configured value. On the
        simulator's smooth paths the start is within about 20 ms (LM refines it); it matters
        for lags of tenths of a second and more, as CAN and phone logs have.
        """
        from scipy.signal import correlate, correlation_lags

        ok, z = cls.finite_readings(data)
        th = [float(cfg.param(p)) for p in cls.SPEC.param_names[:cls.n_model()]]
        v_odo, w_odo = cls.MODEL(*z, *th)[:2]
        t_odo = t_s[ok]
        lo, hi = max(t_odo[0], t_imu[0]) + MAX_LAG_S, min(t_odo[-1], t_imu[-1]) - MAX_LAG_S
        if hi - lo < 10.0 or len(t_odo) < 50:
            return None
        step = 0.01
        grid = np.arange(lo, hi, step)
        a = np.interp(grid, t_imu, gyro_yaw)
        b = np.interp(grid, t_odo, w_odo)
        v = np.interp(grid, t_odo, v_odo)
        a, b, v = a - a.mean(), b - b.mean(), v - v.mean()
        if a.std() < 0.02 or b.std() < 0.02:  # rad/s: hardly any turning to align
            return None
        na, nb, nv = (max(float(np.linalg.norm(x)), 1e-12) for x in (a, b, v))
        k = correlation_lags(len(b), len(a), mode="full")  # the odometry shifted by k steps
        near = np.abs(k) <= round(MAX_LAG_S / step)
        r_ab = correlate(b, a, mode="full", method="fft")[near] / (na * nb)
        r_av = correlate(v, a, mode="full", method="fft")[near] / (na * nv)
        r_bv = float(b @ v) / (nb * nv)
        # partial correlation given the speed: unequal start radii put speed into the
        # odometry's yaw rate, which would otherwise pull the peak
        cc = (r_ab - r_av * r_bv) / np.sqrt(np.clip((1 - r_av ** 2) * (1 - r_bv ** 2), 1e-12,
                                                     None))
        kk = k[near]
        i = int(np.argmax(cc))
        corr = float(cc[i])
        if corr < MIN_LAG_CORRELATION or i == 0 or i == len(cc) - 1:
            return None
        y0, y1, y2 = cc[i - 1], cc[i], cc[i + 1]
        frac = 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2) if y0 - 2 * y1 + y2 != 0 else 0.0
        return float((kk[i] + frac) * step), corr

    @classmethod
    def speed(cls, z: tuple[np.ndarray, ...], th: np.ndarray) -> np.ndarray:
        """Return the forward speed (m/s) of readings ``z`` at parameters ``th`` (SPEC order)."""
        return cls.MODEL(*z, *th[:cls.n_model()])[0]

    @classmethod
    def predicted_speed(cls, table: pd.DataFrame, value: Callable[[str], float]
                        ) -> np.ndarray:
        """Return the forward speed (m/s) of logged readings at the given parameter values."""
        z = tuple(table[c].to_numpy(float) for c in cls.COLUMNS)
        return cls.speed(z, np.array([value(p) for p in cls.SPEC.param_names[:cls.n_model()]]))

    # ------------------------------------------------------------------ building

    @classmethod
    def create(cls, data: SensorData, cfg: SensorConfig, frame: Frame) -> TwistSensor:
        """Return the sensor over its finite readings, cut into the keyframe intervals."""
        spec = cls.SPEC
        noise = {**spec.noise_defaults, **cfg.noise}
        t_s = frame.seconds(data.t_ns)
        ok, z = cls.finite_readings(data)
        dt0 = float(cfg.param(TIME_OFFSET.name))
        timed = dt0 != 0.0 or TIME_OFFSET.name in cfg.estimate
        cut = fx.linear_pieces if timed else fx.twist_pieces
        fixed = np.array([float(cfg.param(p)) for p in spec.param_names])
        pieces = cut(t_s[ok] - dt0, frame.t_key)
        slip = None
        if noise["slip"] > 0 or noise["slip_yaw"] > 0:
            speed = cls.speed(z, fixed)
            slip = slip_variance(pieces, speed, noise["slip"], noise["slip_yaw"])
        return cls(name=cfg.name, kind=cfg.kind, config=cfg, t_s=t_s[ok],
                   z=z, fixed=fixed,
                   r_bs=geo.rpy_to_matrix(np.asarray(cfg.rotation_rpy, float)),
                   t_bs=np.asarray(cfg.position, float),
                   sigma=np.array([noise["speed"], noise["lateral"], noise["vertical"],
                                   noise["yaw_rate"]]),
                   pieces=pieces, slip_var=slip, t_key=frame.t_key, dt0=dt0)

    def interval_variance(self, pieces: fx.TwistPieces) -> np.ndarray:
        """Return each interval's variance [speed, lateral, vertical, yaw]: held readings' white
        noise (:func:`fx.twist_variance`) plus the slip noise of the distance driven."""
        return self.with_slip(fx.twist_variance(pieces, self.sigma))

    def with_slip(self, var: np.ndarray) -> np.ndarray:
        """Return per-interval reading variances plus the slip noise (fixed at the configured
        parameters and offset), if any is configured."""
        return var if self.slip_var is None else var + self.slip_var

    def calibration(self) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """Return the kind's parameters listed under ``estimate:``, in spec order."""
        return [(p.name, np.asarray(self.config.param(p.name), float),
                 np.asarray(p.prior_sigma, float))
                for p in self.SPEC.params if p.name in self.config.estimate]

    def bind(self, layout: CalibLayout) -> None:
        """Take its slots in c0."""
        self.slots = tuple(layout.find(self.name, p) for p in self.SPEC.param_names)
        self.n_calib = layout.dim

    # ------------------------------------------------------------------ model at c0

    def params(self, cvec: np.ndarray) -> np.ndarray:
        """Return the model's parameters, estimated ones read from c0."""
        out = self.fixed.copy()
        for i, s in enumerate(self.slots):
            if s is not None:
                out[i] = cvec[s.start]
        return out

    def twist(self, cvec: np.ndarray) -> tuple[np.ndarray, ...]:
        """Return (v, ω, dv/dθ, dω/dθ) per reading at the current parameters (θ: the MODEL's)."""
        return self.MODEL(*self.z, *self.params(cvec)[:self.n_model()])

    def time_offset(self, cvec: np.ndarray) -> float:
        """Return the time offset dt at c0 (the configured one when fixed)."""
        return float(self.params(cvec)[self.n_model()])

    def pieces_at(self, dt: float) -> fx.TwistPieces:
        """Return the readings' hold pieces with every reading moved to its IMU time t − dt.

        A reading stamped t describes the motion at t − time_offset, so its hold period moves
        with it and the keyframes cut the moved periods (the last two offsets are cached: a
        line search asks for the same one again). Moving the readings, unlike resampling them
        at their stamps + dt, keeps each interval's noise: resampling averages neighbouring
        readings, which lowers the cost at half-period shifts and pulled a 50 Hz estimate 5 ms
        off. With an offset the twist is linear between readings (:func:`fx.linear_pieces`);
        without one the readings hold, as before.
        """
        if dt == self.dt0:
            return self.pieces
        for d, p in self._cache:
            if d == dt:
                return p
        p = fx.linear_pieces(self.t_s - dt, self.t_key)
        self._cache[:] = [*self._cache[-1:], (dt, p)]
        return p

    def motion(self, cvec: np.ndarray) -> np.ndarray:
        """Return the integrated motion [x, y, yaw] per interval in the sensor frame."""
        v, w, dv, dw = self.twist(cvec)
        return fx.preintegrate_twist(self.pieces_at(self.time_offset(cvec)), v, w, dv, dw)[0]

    def rows(self, rot: np.ndarray, pos: np.ndarray, cvec: np.ndarray,
             information: bool = False) -> fx.IntervalRows:
        """Return whitened [x, y, z, yaw] rows per covered interval (see ``fx.twist_rows``).

        The calibration Jacobian's columns follow the SPEC; the last, the time offset's,
        comes from moving the pieces (``fx.preintegrate_twist(shift=True)``). That column is
        the readings' rate of change: from raw readings the noise of their differences (0.02
        m/s per 50 Hz sample: 1.4 m/s²) outweighs the vehicle's own accelerations, so J'J
        counted the noise as information and the offset's sigma came out about half its true
        error (errors in variables). With ``information`` (rows for the covariance) it comes
        from the readings smoothed over :data:`SHIFT_SMOOTH_S`; the solve keeps the exact
        derivative of its cost (smoothed, its steps stalled near the minimum: a 10-minute
        drive stopped 1.3 above the optimum after 20 rejected dampings).
        With an offset (linear pieces) the whitening follows it: each interval's variance
        Σcᵢ²σ² depends on where the keyframes cut the moved readings (``fx.linear_variance``),
        and a whitening
        held at the configured offset let the solver lower the cost by moving the cuts to
        noisier places (a +1–2 ms bias at 10 Hz keyframes). An interval the moved readings
        no longer cover, or the configured offset's did not, is left out.
        """
        v, w, dv, dw = self.twist(cvec)
        pieces = self.pieces_at(self.time_offset(cvec))
        delta, jd = fx.preintegrate_twist(pieces, v, w, dv, dw, shift=True)
        if information and self.slots[self.n_model()] is not None:
            vs, ws = smoothed(self.t_s, v), smoothed(self.t_s, w)
            jd[:, :, -1] = fx.preintegrate_twist(pieces, vs, ws, dv, dw, shift=True)[1][:, :, -1]
        jfull = np.zeros((len(delta), 3, self.n_calib))
        for i, s in enumerate(self.slots):
            if s is not None:
                jfull[:, :, s.start] = jd[:, :, i]
        noise = self.pieces  # coverage: that of the configured offset and of the moved pieces
        if pieces is not noise:
            noise = replace(pieces, covered=noise.covered & pieces.covered)
        if pieces.reading2 is None:  # held readings (no offset): as before
            return fx.twist_rows(rot, pos, self.r_bs, self.t_bs, noise, delta, jfull,
                                 self.sigma, self.interval_variance(noise))
        var, dvar = fx.linear_variance(pieces, self.sigma)
        var = self.with_slip(var)
        s = self.slots[self.n_model()]
        return fx.twist_rows(rot, pos, self.r_bs, self.t_bs, noise, delta, jfull, self.sigma,
                             var, dvar, None if s is None else s.start)

    def row_source(self, rot: np.ndarray, pos: np.ndarray, c: np.ndarray
                   ) -> Callable[[int, int], fx.IntervalRows]:
        """Return a slicer of its rows (integrated once over the whole log)."""
        whole = self.rows(rot, pos, c)
        return lambda lo, hi: slice_rows(whole, lo, hi)

    def information_source(self, rot: np.ndarray, pos: np.ndarray, c: np.ndarray
                           ) -> Callable[[int, int], fx.IntervalRows]:
        """Return a slicer of its rows for the covariance (time-offset column smoothed)."""
        whole = self.rows(rot, pos, c, information=True)
        return lambda lo, hi: slice_rows(whole, lo, hi)

    def row_error(self, rot: np.ndarray, pos: np.ndarray, c: np.ndarray) -> float:
        """Return ½·Σ e² of its rows."""
        e = self.rows(rot, pos, c).e
        return 0.5 * float(np.sum(e * e))

    # ------------------------------------------------------------------ after the solve

    def residuals(self, state: GraphState) -> SensorResiduals:
        """Return per-reading residuals [speed, yaw_rate, lateral, vertical] at the state."""
        import pandas as pd

        from roamcal.solution import SensorResiduals

        rot, vel, t_key = state.rot, state.vel, state.frame.t_key
        t_imu = self.t_s - self.time_offset(state.c)  # each reading at its own IMU time
        ok = (t_imu >= t_key[0]) & (t_imu < t_key[-1])
        t = t_imu[ok]
        k, frac = state.frame.interval_of(t)
        rt, _, _ = fx.interpolate_rotation(rot, k, frac, jacobians=False)
        w_int = geo.so3_log(np.swapaxes(rot[:-1], 1, 2) @ rot[1:]) / np.diff(t_key)[:, None]
        w_b = w_int[k]
        v_w = vel[k] * (1 - frac[:, None]) + vel[k + 1] * frac[:, None]
        v_b = np.einsum("nji,nj->ni", rt, v_w) + np.cross(w_b, self.t_bs)
        v_s = v_b @ self.r_bs
        w_s = w_b @ self.r_bs
        v, w, _, _ = self.twist(state.c)
        v, w = v[ok], w[ok]
        sg = self.sigma
        r = np.column_stack([v_s[:, 0] - v, w_s[:, 2] - w, v_s[:, 1], v_s[:, 2]])
        wr = r / np.array([sg[0], sg[3], sg[1], sg[2]])
        tab = pd.DataFrame({"t_ns": state.frame.stamps(self.t_s[ok]),  # the reading's stamp
                            "speed": r[:, 0], "yaw_rate": r[:, 1], "lateral": r[:, 2],
                            "vertical": r[:, 3], "w_speed": wr[:, 0], "w_yaw_rate": wr[:, 1],
                            "w_lateral": wr[:, 2], "w_vertical": wr[:, 3],
                            "downweighted": np.zeros(len(t), bool)})
        return SensorResiduals(self.name, self.kind.value, COMPONENTS,
                               ("m/s", "rad/s", "m/s", "m/s"), tab, 0)

    def estimates(self, state: GraphState, marginals: Marginals) -> list[ParamEstimate]:
        """Return every model parameter, with its sigma where estimated."""
        from roamcal.solution import ParamEstimate

        csig = np.sqrt(np.diag(marginals.calib)) if marginals.calib is not None else None
        th = self.params(state.c)
        out = []
        for i, p in enumerate(self.SPEC.params):
            slot = self.slots[i]
            sig = np.array(csig[slot.start]) if (slot is not None and csig is not None) else None
            out.append(ParamEstimate(self.name, p.name, np.array(th[i]), sig, p.unit,
                                     slot is not None, np.asarray(p.prior_sigma, float)))
        return out

    def fixed_lag_factors(self, state: GraphState) -> LagFactors:
        """Return update k+1 → BetweenFactorPose3(X(k), X(k+1)) of interval k's motion.

        The interval's calibrated motion of the odometer frame, forward/lateral/vertical and
        yaw from the readings' sigmas, roll and pitch left loose as the batch model does.
        """
        import gtsam
        from gtsam.symbol_shorthand import X

        delta = self.motion(state.c)
        pieces = self.pieces_at(self.time_offset(state.c))
        sd = np.sqrt(self.interval_variance(pieces))  # speed, lateral, vertical, yaw
        ok = pieces.covered & np.all(sd > 0, axis=1)
        t_bs = gtsam.Pose3(gtsam.Rot3(self.r_bs), self.t_bs)
        ad = t_bs.AdjointMap()
        inv = t_bs.inverse()
        out: LagFactors = {}
        for k in np.flatnonzero(ok).tolist():
            d = delta[k]
            rel_s = gtsam.Pose3(gtsam.Rot3.Yaw(float(d[2])), np.array([d[0], d[1], 0.0]))
            rel_b = t_bs.compose(rel_s).compose(inv)
            sig = np.array([LOOSE_TILT_RAD, LOOSE_TILT_RAD, sd[k, 3], sd[k, 0], sd[k, 1],
                            sd[k, 2]])
            cov = ad @ np.diag(sig ** 2) @ ad.T
            model = gtsam.noiseModel.Gaussian.Covariance(cov)
            out[k + 1] = [gtsam.BetweenFactorPose3(X(k), X(k + 1), rel_b, model)]
        return out


def slip_variance(pieces: fx.TwistPieces, speed: np.ndarray, slip: float, slip_yaw: float
                  ) -> np.ndarray:
    """Return (n_int, 4) variances [speed, lateral, vertical, yaw] of wheel slip per interval.

    Slip grows with the distance driven, not with time: an interval that drives d metres gains
    slip²·d on its forward and lateral rows and slip_yaw²·d on its heading row (a standing
    vehicle gains nothing). d comes from the readings at the configured parameters and time
    offset, so the weights stay fixed while the solve moves them.
    """
    d = np.bincount(pieces.interval, weights=pieces.tau * np.abs(pieces.values(speed)),
                    minlength=pieces.n_intervals)
    out = np.zeros((pieces.n_intervals, 4))
    out[:, 0] = out[:, 1] = slip ** 2 * d
    out[:, 3] = slip_yaw ** 2 * d
    return out
