"""Twist odometry: v_x = speed_scale·z_vx, ω_z = yaw_rate_scale·z_wz (nav_msgs/Odometry twist).

The twist is the sensor frame's; lateral and vertical velocity are zero pseudo-measurements.
"""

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

#: What a scale far from 1 means: a wrong unit or topic, or wheels that truly slip that much.
_SLIP = ("the solve put something else into it (check the config's initial values and units), "
         "or the wheels slip that much (a skid-steer robot turning on grip); if the other "
         "sensors agree, e.g. the gyro's yaw rate against the odometry's, pass --accept-checks")

SPEC = ModelSpec(
    kind="odometry",
    params=(
        ParamSpec("speed_scale", (), "1", 1.0, 0.2, "forward speed scale",
                  Bound(-100.0, 100.0, "a speed scale factor"),
                  # a scale of m/s readings: a factor 2 off is a wrong unit or a wrong topic
                  Physical("a speed scale far from 1", 0.5, 2.0, advice=_SLIP)),
        ParamSpec("yaw_rate_scale", (), "1", 1.0, 0.2, "yaw rate scale",
                  Bound(-100.0, 100.0, "a yaw-rate scale factor"),
                  Physical("a yaw-rate scale far from 1", 0.5, 2.0, advice=_SLIP)),
        TIME_OFFSET,
    ),
    noise=(
        NoiseSpec("speed", "m/s", 0.05, "forward speed sigma"),
        NoiseSpec("yaw_rate", "rad/s", 0.02, "yaw rate sigma"),
        NoiseSpec("lateral", "m/s", 0.05, "lateral velocity pseudo-measurement sigma"),
        NoiseSpec("vertical", "m/s", 0.1, "vertical velocity pseudo-measurement sigma"),
        *SLIP_NOISE,
    ),
    unit_keys=("speed", "yaw_rate"),
)


def twist(vx: np.ndarray, wz: np.ndarray, speed_scale: float,
          yaw_rate_scale: float) -> tuple[np.ndarray, ...]:
    """Return (v, ω, dv/dθ, dω/dθ) per reading, θ in SPEC order (vectorised over readings)."""
    zero = np.zeros_like(vx)
    return (speed_scale * vx, yaw_rate_scale * wz, np.stack([vx, zero], axis=1),
            np.stack([zero, wz], axis=1))


class OdometrySensor(TwistSensor):
    """A twist odometer in the vehicle graph (everything else from :class:`TwistSensor`)."""

    SPEC = SPEC
    COLUMNS = ("vx", "wz")
    MODEL = staticmethod(twist)
