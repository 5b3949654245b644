"""Standstill: zero-velocity (ZUPT) and zero-angular-rate (ZARU) constraints, standard INS practice.

While the vehicle stands still nothing else tells the graph it is not turning: with heading
free (no magnetometer, no GNSS course) a gyro bias about the up axis is indistinguishable from
a slow turn, and the graph splits the two (the seed vehicle's 55 s still bag: gyro bias z
0.0040 rad/s found from the still samples, 0.0012 after the attitude-only solve). The
constraints say the vehicle did not move or turn, so the bias is the mean gyro reading.

Detection (:func:`detect`): from the wheels when the log has odometry (every odometer's speed
and yaw rate near 0 over the window, the IMU not vibrating like a moving vehicle), otherwise
from the IMU alone (gyro and accelerometer standard deviation within a few times their white
noise over a 1 s window). Windowed so that a vehicle passing through zero speed while
reversing is not taken for a stop.

The vehicle graph gets a :class:`StandstillSensor` (C++ factors: a zero prior on V(k) and a
zero-motion BetweenFactorPose3 on X(k), X(k+1) for every interval inside a still span); the
attitude-only graph a BetweenFactorRot3 identity per still interval (:func:`add_zaru_rot3`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from roamcal.kinds import SensorKind
from roamcal.models.sensor import FactorSink, GraphState, LagFactors, SensorBase

if TYPE_CHECKING:
    import gtsam

#: Sliding window the detection judges (s), and the shortest still span used (s).
WINDOW_S = 1.0
MIN_SPAN_S = 1.0
#: IMU test: window standard deviation below this many white-noise sigmas (per sample).
IMU_NOISE_FACTOR = 4.0
#: Floors of the IMU test, so an under-stated config noise does not hide every stop.
GYRO_STD_FLOOR = 2e-3  # rad/s
ACCEL_STD_FLOOR = 2e-2  # m/s^2
#: Caps of the IMU test: a config's default noise (accel 0.01 m/s^2/sqrt(Hz) at 100 Hz) would
#: otherwise take a smoothly cruising vehicle for a stop.
GYRO_STD_CAP = 5e-3  # rad/s
ACCEL_STD_CAP = 5e-2  # m/s^2
#: A window whose mean gyro exceeds this on an axis turns (a slow steady turn), rad/s.
MAX_STILL_RATE = 0.05
#: Looser IMU test when the wheels already say still (engine idle, a person stepping in).
WHEEL_IMU_FACTOR = 5.0
#: Wheel test: every odometer's mean |speed| and |yaw rate| over the window below these.
WHEEL_SPEED_MPS = 0.01
WHEEL_RATE_RADPS = 0.01
#: Constraint sigmas: residual velocity (m/s) and angular rate (rad/s) of a standing vehicle.
ZUPT_SIGMA_MPS = 0.005
ZARU_SIGMA_RADPS = 5e-4
NAME = "standstill"


def _window_stats(t: np.ndarray, x: np.ndarray, half: float) -> tuple[np.ndarray, np.ndarray]:
    """Return each sample's standard deviation and mean of x over ±half seconds (n, d) each."""
    c1 = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)])
    c2 = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x * x, axis=0)])
    lo = np.searchsorted(t, t - half)
    hi = np.searchsorted(t, t + half, side="right")
    n = np.maximum(hi - lo, 1)[:, None]
    m = (c1[hi] - c1[lo]) / n
    return np.sqrt(np.maximum((c2[hi] - c2[lo]) / n - m * m, 0.0)), m


def imu_quiet(t: np.ndarray, gyro: np.ndarray, accel: np.ndarray, gyro_density: float,
              accel_density: float, factor: float = IMU_NOISE_FACTOR) -> np.ndarray:
    """Return per IMU sample whether gyro and accel vary no more than white noise would."""
    if len(t) < 3:
        return np.zeros(len(t), bool)
    rate = 1.0 / max(float(np.median(np.diff(t))), 1e-6)
    g_lim = min(max(factor * gyro_density * np.sqrt(rate), GYRO_STD_FLOOR), GYRO_STD_CAP)
    a_lim = min(max(factor * accel_density * np.sqrt(rate), ACCEL_STD_FLOOR), ACCEL_STD_CAP)
    half = 0.5 * WINDOW_S
    g_std, g_mean = _window_stats(t, gyro, half)
    a_std, _ = _window_stats(t, accel, half)
    return ((g_std < g_lim).all(axis=1) & (a_std < a_lim).all(axis=1)
            & (np.abs(g_mean) < MAX_STILL_RATE).all(axis=1))


def wheels_still(t: np.ndarray, wheels: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]]
                 ) -> np.ndarray | None:
    """Return per time t whether every odometer reads ~0 within ±half a window; None: no wheels.

    ``wheels``: (reading times, speed, yaw rate) per odometer.
    """
    if not wheels:
        return None
    out = np.ones(len(t), bool)
    half = 0.5 * WINDOW_S
    for tw, v, w in wheels:
        ok = np.isfinite(v) & np.isfinite(w)
        tw, v, w = tw[ok], v[ok], w[ok]
        if len(tw) < 2:
            return None
        # encoder noise at rest (a simulated one's) may flicker: a window mean near 0 and no
        # reading above five times the limit
        big = ((np.abs(v) > 5 * WHEEL_SPEED_MPS) | (np.abs(w) > 5 * WHEEL_RATE_RADPS))
        c = np.concatenate([[0.0], np.cumsum(big)])
        cv = np.concatenate([[0.0], np.cumsum(v)])
        cw = np.concatenate([[0.0], np.cumsum(w)])
        lo = np.searchsorted(tw, t - half)
        hi = np.searchsorted(tw, t + half, side="right")
        cnt = np.maximum(hi - lo, 1)
        out &= ((hi > lo) & (c[hi] - c[lo] == 0)
                & (np.abs(cv[hi] - cv[lo]) / cnt < WHEEL_SPEED_MPS)
                & (np.abs(cw[hi] - cw[lo]) / cnt < WHEEL_RATE_RADPS))
    return out


def detect(t: np.ndarray, gyro: np.ndarray, accel: np.ndarray, gyro_density: float,
           accel_density: float,
           wheels: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]] = ()) -> np.ndarray:
    """Return per IMU sample whether the vehicle stands still (see the module docstring)."""
    w = wheels_still(t, wheels)
    if w is None:
        still = imu_quiet(t, gyro, accel, gyro_density, accel_density)
    else:
        still = w & imu_quiet(t, gyro, accel, gyro_density, accel_density, WHEEL_IMU_FACTOR)
    return _drop_short(t, still)


def _drop_short(t: np.ndarray, still: np.ndarray) -> np.ndarray:
    """Return the mask without still spans shorter than :data:`MIN_SPAN_S`."""
    out = still.copy()
    edges = np.flatnonzero(np.diff(np.r_[0, still.astype(np.int8), 0]))
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        if t[b - 1] - t[a] < MIN_SPAN_S:
            out[a:b] = False
    return out


def still_intervals(t: np.ndarray, still: np.ndarray, t_key: np.ndarray) -> np.ndarray:
    """Return per keyframe interval whether every IMU sample in it (at least one) is still."""
    moving = np.concatenate([[0], np.cumsum(~still)])
    lo = np.searchsorted(t, t_key[:-1])
    hi = np.searchsorted(t, t_key[1:], side="right")
    return (hi > lo) & (moving[hi] - moving[lo] == 0)


def spans(t_key: np.ndarray, intervals: np.ndarray) -> list[tuple[float, float]]:
    """Return the still spans (start, end) in seconds from the still intervals."""
    edges = np.flatnonzero(np.diff(np.r_[0, intervals.astype(np.int8), 0]))
    return [(float(t_key[a]), float(t_key[b])) for a, b in zip(edges[::2], edges[1::2],
                                                                strict=True)]


def describe(t_key: np.ndarray, intervals: np.ndarray, source: str) -> str | None:
    """Return the note saying where standstill was found and what it adds (None: nowhere)."""
    sp = spans(t_key, intervals)
    if not sp:
        return None
    total = sum(b - a for a, b in sp)
    return (f"standstill ({source}): {len(sp)} still span(s), {total:.1f} s in all (first "
            f"{sp[0][0]:.1f}-{sp[0][1]:.1f} s); zero-velocity and zero-angular-rate constraints "
            f"added there (ZUPT sigma {ZUPT_SIGMA_MPS} m/s, ZARU sigma {ZARU_SIGMA_RADPS} rad/s)")


def add_zaru_rot3(graph: gtsam.NonlinearFactorGraph, keys: Sequence[int], t_key: np.ndarray,
                  intervals: np.ndarray) -> int:
    """Add R(k)ᵀR(k+1) = I for every still interval (attitude-only graph); return the count."""
    import gtsam

    n = 0
    for k in np.flatnonzero(intervals):
        dt = float(t_key[k + 1] - t_key[k])
        graph.add(gtsam.BetweenFactorRot3(keys[k], keys[k + 1], gtsam.Rot3(),
                                          gtsam.noiseModel.Isotropic.Sigma(
                                              3, ZARU_SIGMA_RADPS * max(dt, 1e-3))))
        n += 1
    return n


@dataclass
class StandstillSensor(SensorBase):
    """ZUPT/ZARU in the vehicle graph: C++ factors on the still keyframes and intervals."""

    GROUP: ClassVar[int] = 8
    LAG_GROUP: ClassVar[int] = 8

    t_key: np.ndarray
    intervals: np.ndarray  # (N-1,) bool
    source: str = "IMU"
    name: str = NAME
    kind: SensorKind = SensorKind.IMU
    _factors: dict[int, list[object]] = field(default_factory=dict, repr=False)

    @property
    def keyframes(self) -> np.ndarray:
        """Return the keyframes at either end of a still interval."""
        iv = np.flatnonzero(self.intervals)
        return np.unique(np.concatenate([iv, iv + 1])) if len(iv) else iv

    def add_factors(self, sink: FactorSink, values: gtsam.Values) -> None:
        """Add V(k) = 0 at the still keyframes and X(k)⁻¹X(k+1) = I over the still intervals."""
        import gtsam
        from gtsam.symbol_shorthand import V, X

        self._factors = {}
        zupt = gtsam.noiseModel.Isotropic.Sigma(3, ZUPT_SIGMA_MPS)
        for k in self.keyframes:
            f = gtsam.PriorFactorVector(V(int(k)), np.zeros(3), zupt)
            sink.to(self.name, "zupt").add(f)
            self._factors.setdefault(int(k), []).append(f)
        for k in np.flatnonzero(self.intervals):
            dt = max(float(self.t_key[k + 1] - self.t_key[k]), 1e-3)
            sig = np.r_[np.full(3, ZARU_SIGMA_RADPS * dt), np.full(3, ZUPT_SIGMA_MPS * dt)]
            f = gtsam.BetweenFactorPose3(X(int(k)), X(int(k) + 1), gtsam.Pose3(),
                                         gtsam.noiseModel.Diagonal.Sigmas(sig))
            sink.to(self.name, "zaru").add(f)
            self._factors.setdefault(int(k) + 1, []).append(f)

    def fixed_lag_factors(self, state: GraphState) -> LagFactors:
        """Return the same factors, each at the keyframe update that adds its last key."""
        return {k: list(v) for k, v in self._factors.items()}

    def notes(self) -> list[str]:
        """Return where standstill was found."""
        note = describe(self.t_key, self.intervals, self.source)
        return [note] if note else []


def for_vehicle(imu: object, twists: Sequence[object], t_key: np.ndarray
                ) -> StandstillSensor | None:
    """Return the vehicle graph's standstill sensor (None: no IMU, or no still interval).

    ``imu`` an :class:`~roamcal.models.imu.ImuInput`, ``twists`` the graph's odometry sensors
    (their speed and yaw rate at the configured parameters decide with the IMU).
    """
    if imu is None or len(t_key) < 2 or not twists:
        return None  # the IMU alone can take smooth cruising for a stop: wheels decide here
    wheels = []
    for s in twists:
        n = s.n_model()  # type: ignore[attr-defined]
        v, w = s.MODEL(*s.z, *s.fixed[:n])[:2]  # type: ignore[attr-defined]
        wheels.append((s.t_s - s.dt0, v, w))  # type: ignore[attr-defined]
    im = imu
    still = detect(im.t_s, im.gyro, im.accel, float(im.noise["gyro"]),  # type: ignore[attr-defined]
                   float(im.noise["accel"]), wheels)  # type: ignore[attr-defined]
    iv = still_intervals(im.t_s, still, t_key)  # type: ignore[attr-defined]
    if not iv.any():
        return None
    return StandstillSensor(t_key=t_key, intervals=iv,
                            source="wheels and IMU" if wheels else "IMU")
