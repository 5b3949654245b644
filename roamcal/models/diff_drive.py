"""Differential drive: v = (r_l·ω_l + r_r·ω_r)/2, ω = (r_r·ω_r − r_l·ω_l)/track_width."""

from __future__ import annotations

import numpy as np

from roamcal.models.spec import (
    SLIP_NOISE,
    TIME_OFFSET,
    Bound,
    ModelSpec,
    NoiseSpec,
    ParamSpec,
    Physical,
)
from roamcal.models.twist import TwistSensor

_RADIUS = Bound(0.0, 10.0, "a wheel radius in metres", positive=True)
_NEAR_INITIAL = Physical("far from its initial value", 0.5, 2.0, relative=True)
#: A skid-steer robot's wheels slide sideways in turns: it turns as if its track were wider.
_TRACK = Physical("far from its initial value", 0.5, 2.0, relative=True, advice=(
    "the solve put something else into it (check the config's initial values and units), or "
    "the robot is skid-steered: its wheels slide sideways in turns, so it turns as if its "
    "track were wider (often 1.5-2x the wheels' spacing, more on grip); if the gyro agrees, "
    "pass --accept-checks"))

SPEC = ModelSpec(
    kind="diff_drive",
    params=(
        # judged against the initial value (a measured wheel is not off by a factor 2)
        ParamSpec("wheel_radius_left", (), "m", 0.1, 0.05, "left wheel radius", _RADIUS,
                  _NEAR_INITIAL),
        ParamSpec("wheel_radius_right", (), "m", 0.1, 0.05, "right wheel radius", _RADIUS,
                  _NEAR_INITIAL),
        ParamSpec("track_width", (), "m", 0.5, 0.2, "distance between the wheels",
                  Bound(0.0, 50.0, "a track width in metres", positive=True), _TRACK),
        TIME_OFFSET,
    ),
    noise=(
        NoiseSpec("speed", "m/s", 0.05, "forward speed sigma"),
        NoiseSpec("yaw_rate", "rad/s", 0.02, "yaw rate sigma"),
        NoiseSpec("lateral", "m/s", 0.05, "lateral velocity pseudo-measurement sigma"),
        NoiseSpec("vertical", "m/s", 0.1, "vertical velocity pseudo-measurement sigma"),
        *SLIP_NOISE,
    ),
    unit_keys=("wheel",),
)


def twist(wheel_left: np.ndarray, wheel_right: np.ndarray, wheel_radius_left: float,
          wheel_radius_right: float, track_width: float) -> tuple[np.ndarray, ...]:
    """Return (v, ω, dv/dθ, dω/dθ) per reading, θ in SPEC order (vectorised over readings)."""
    v = 0.5 * (wheel_radius_left * wheel_left + wheel_radius_right * wheel_right)
    w = (wheel_radius_right * wheel_right - wheel_radius_left * wheel_left) / track_width
    zero = np.zeros_like(v)
    dv = np.stack([0.5 * wheel_left, 0.5 * wheel_right, zero], axis=1)
    dw = np.stack([-wheel_left / track_width, wheel_right / track_width, -w / track_width], axis=1)
    return v, w, dv, dw


class DiffDriveSensor(TwistSensor):
    """A differential-drive odometer in the vehicle graph (the rest: :class:`TwistSensor`)."""

    SPEC = SPEC
    COLUMNS = ("wheel_left", "wheel_right")
    MODEL = staticmethod(twist)

    @classmethod
    def reverse_speed(cls, z: tuple[np.ndarray, ...], th: np.ndarray) -> np.ndarray:
        """Return r_l·ω_l + r_r·ω_r (twice the speed: the reversing test was tuned on it)."""
        return z[0] * float(th[0]) + z[1] * float(th[1])
