"""The physically possible range of every config number: parameters, placements, noise, rates.

A value outside is a typo or a unit slip (a wheelbase of -1.25 m, a rotation of 1e308 rad, a
gyro noise of 1e300), refused by the validator with the key and the range instead of reaching
the solver as an OverflowError or a degenerate graph. The ranges are generous: they exclude
only what no vehicle can have. Parameters are in the units of their ``ParamSpec``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Bound:
    """A closed range ``[lo, hi]`` (``positive``: also above 0) and what it stands for."""

    lo: float
    hi: float
    what: str
    positive: bool = False

    def problem(self, value: np.ndarray) -> str | None:
        """Return why a value (any shape) is out of range, or None when every element fits."""
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
        bad = ~((arr >= self.lo) & (arr <= self.hi))
        if self.positive:
            bad |= ~(arr > 0)
        if not bad.any():
            return None
        x = float(arr[np.flatnonzero(bad)[0]])
        low = "above 0" if self.positive and self.lo <= 0 else f"at least {self.lo:g}"
        return f"{x:g} is out of range: {self.what}, expected {low} and at most {self.hi:g}"


_LENGTH = "a placement on the vehicle, metres"
_ANGLE = "an angle in radians"
_FIELD = "a magnetometer value in its unit"
_RAW = "a gain of the vehicle's raw units"

#: Ranges of calibration parameters, by name (the same name means the same thing in any kind).
PARAMS: dict[str, Bound] = {
    "wheelbase": Bound(0.0, 50.0, "a wheelbase in metres", positive=True),
    "track_width": Bound(0.0, 50.0, "a track width in metres", positive=True),
    "wheel_radius_left": Bound(0.0, 10.0, "a wheel radius in metres", positive=True),
    "wheel_radius_right": Bound(0.0, 10.0, "a wheel radius in metres", positive=True),
    "rotation_rpy": Bound(-2 * math.pi, 2 * math.pi, _ANGLE),
    "steer_offset": Bound(-math.pi, math.pi, _ANGLE),
    "lever_arm": Bound(-100.0, 100.0, _LENGTH),
    "gyro_bias": Bound(-10.0, 10.0, "a gyro bias in rad/s"),
    "accel_bias": Bound(-50.0, 50.0, "an accelerometer bias in m/s^2"),
    "gyro_scale": Bound(0.1, 10.0, "a gyro scale factor"),
    "speed_scale": Bound(-100.0, 100.0, "a speed scale factor"),
    "yaw_rate_scale": Bound(-100.0, 100.0, "a yaw-rate scale factor"),
    "k_speed": Bound(-1e6, 1e6, _RAW),
    "k_steer": Bound(-1e6, 1e6, _RAW),
    "time_offset": Bound(-3600.0, 3600.0, "a clock offset in seconds"),
    "hard_iron": Bound(-1e9, 1e9, _FIELD),
    "field": Bound(-1e9, 1e9, _FIELD),
    "soft_iron": Bound(-1e3, 1e3, "a soft-iron matrix element"),
}

#: ``position:`` and ``rotation_rpy:`` of a sensor.
POSITION = Bound(-100.0, 100.0, _LENGTH)
ROTATION = PARAMS["rotation_rpy"]

#: Every noise setting is a sigma (or density) in its key's unit; robust_k is in sigmas.
NOISE = Bound(1e-12, 1e6, "a noise sigma in its unit", positive=True)
NOISE_SPECIAL: dict[str, Bound] = {"robust_k": Bound(0.1, 100.0, "a robust-kernel threshold "
                                                                 "in sigmas")}

KEYFRAME_RATE = Bound(0.1, 200.0, "keyframes per second")
MAX_ITERATIONS = Bound(1.0, 100_000.0, "solver iterations")
RELATIVE_TOLERANCE = Bound(0.0, 0.5, "a relative error decrease", positive=True)
ALTITUDE = Bound(-12_000.0, 100_000.0, "an altitude in metres")


def noise_bound(name: str) -> Bound:
    """Return the range of one noise key."""
    return NOISE_SPECIAL.get(name, NOISE)
