"""Does the IMU move like a vehicle? Sustained horizontal acceleration from the IMU alone.

The attitude-only graph takes every accelerometer reading for gravity (plus noise). That holds
for a hand-held or turned-in-place sensor, whose velocity stays small, but not for a car: a car
circling at 5 m/s and 0.2 rad/s feels 1 m/s² of centripetal acceleration for as long as it
turns, and the graph tilts its attitude (and its gyro bias) to explain it. This module measures
how long the horizontal specific force stays above a threshold, so the pipeline can say that
such a log needs a position source (``roamcal.checks``).

How: the gyro (less its bias from still periods) carries every reading into the frame of the
first sample; gravity is the slowly-moving mean of the readings in that frame (any motion
that returns — a hand's, a circle's — averages out of it), and the horizontal part of each
reading is what is left across it. Its mean over a short window is the velocity change over
that window divided by its length: bounded for a hand (its speed stays below about 1 m/s),
not for a vehicle. Within a gravity window of a turn faster than :data:`FAST_RATE` nothing
is counted: no ground vehicle turns that fast, and there a gyro scale error of 1 % leaks
gravity into the horizontal (the real hand-held log spins at 3.6 rad/s and would read 1.3 m/s²).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import maximum_filter1d, uniform_filter1d

from roamcal.geometry import integrate_gyro, quat_to_matrix
from roamcal.stream import SensorData

#: Horizontal specific force, m/s², above which a window counts as accelerating.
ACCEL_LIMIT = 0.5
#: Window of the horizontal mean, s (velocity change over it / its length).
WINDOW_S = 2.0
#: Window of the gravity estimate in the gyro-carried frame, s.
GRAVITY_WINDOW_S = 20.0
#: Angular rate, rad/s, above which the readings nearby are not judged (a hand, not a vehicle).
FAST_RATE = 2.0
#: Seconds above :data:`ACCEL_LIMIT` that make a log a moving vehicle's.
SUSTAINED_S = 3.0


@dataclass(frozen=True)
class HorizontalMotion:
    """How much an IMU accelerates horizontally: seconds above :data:`ACCEL_LIMIT`, peak."""

    sensor: str
    seconds: float  # cumulative time the windowed horizontal specific force exceeds the limit
    peak: float  # m/s², largest windowed horizontal specific force
    span_s: float  # seconds of readings looked at

    @property
    def vehicle_like(self) -> bool:
        """True when the horizontal acceleration is sustained (:data:`SUSTAINED_S`)."""
        return self.seconds > SUSTAINED_S


def horizontal_motion(imu: SensorData) -> HorizontalMotion:
    """Measure an IMU's sustained horizontal acceleration (see the module docstring)."""
    from roamcal.attitude.prepare import still_bias

    table = imu.values("gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z")
    ok = np.all(np.isfinite(table), axis=1)
    t = (imu.t_ns[ok] - imu.t_ns[ok][0]) * 1e-9 if ok.any() else np.zeros(0)
    if len(t) < 10 or t[-1] <= WINDOW_S:
        return HorizontalMotion(imu.name, 0.0, 0.0, float(t[-1]) if len(t) else 0.0)
    gyro, accel = table[ok, :3], table[ok, 3:]
    bias = still_bias(t, gyro, accel)
    quat = integrate_gyro(t, gyro, np.zeros(3) if bias is None else bias, t)
    f = np.einsum("nij,nj->ni", quat_to_matrix(quat), accel)  # in the first sample's frame
    dt = float(np.median(np.diff(t)))
    rate = 1.0 / dt if dt > 0 else 100.0
    n_gravity = max(1, round(GRAVITY_WINDOW_S * rate))
    up = uniform_filter1d(f, n_gravity, axis=0, mode="nearest")
    up /= np.maximum(np.linalg.norm(up, axis=1, keepdims=True), 1e-9)
    horiz = f - np.sum(f * up, axis=1, keepdims=True) * up
    mean = uniform_filter1d(horiz, max(1, round(WINDOW_S * rate)), axis=0, mode="nearest")
    size = np.linalg.norm(mean, axis=1)
    size[maximum_filter1d(np.linalg.norm(gyro, axis=1), n_gravity) > FAST_RATE] = 0.0
    step = np.diff(t, append=t[-1])
    step = np.minimum(step, 10 * dt)  # a gap in the readings is not time spent accelerating
    return HorizontalMotion(imu.name, float(np.sum(step[size > ACCEL_LIMIT])),
                            float(size.max()), float(t[-1]))
