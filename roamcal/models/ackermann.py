"""Ackermann (bicycle) odometer: v = k_speed·z_speed, ω = v·tan(k_steer·z_steer + ψ)/L.

The sensor frame sits at the rear-axle midpoint, x forward; lateral and vertical velocity are
zero pseudo-measurements with their own sigmas.
"""

from __future__ import annotations

import math

import numpy as np

from roamcal.models.spec import (
    RAW_GAIN,
    SLIP_NOISE,
    TIME_OFFSET,
    Bound,
    ModelSpec,
    NoiseSpec,
    ParamSpec,
    Physical,
)
from roamcal.models.twist import TwistSensor

SPEC = ModelSpec(
    kind="ackermann",
    params=(
        # gains of the log's raw units: judged against the initial value (a factor 2 off, or a
        # sign flip, is a wrong unit or a wrong sign in the config)
        ParamSpec("k_speed", (), "m/s per raw unit", 1.0, 0.5, "speed gain", RAW_GAIN,
                  Physical("a speed gain far from its initial value", 0.5, 2.0, relative=True)),
        ParamSpec("k_steer", (), "rad per raw unit", 1.0, 0.5, "steering gain", RAW_GAIN,
                  Physical("a steering gain far from its initial value", 0.5, 2.0,
                           relative=True)),
        ParamSpec("steer_offset", (), "rad", 0.0, 0.1, "steering offset ψ",
                  Bound(-math.pi, math.pi, "an angle in radians"),
                  # 0.2 rad = 11 deg: a car pulling that hard to one side is not drivable
                  Physical("a steering offset no drivable vehicle has", -0.2, 0.2)),
        ParamSpec("wheelbase", (), "m", 1.0, 0.5, "wheelbase L",
                  Bound(0.0, 50.0, "a wheelbase in metres", positive=True),
                  Physical("a ground vehicle's wheelbase", 0.1, 10.0)),
        TIME_OFFSET,
    ),
    noise=(
        NoiseSpec("speed", "m/s", 0.05, "forward speed sigma"),
        NoiseSpec("yaw_rate", "rad/s", 0.02, "yaw rate sigma"),
        NoiseSpec("lateral", "m/s", 0.05, "lateral velocity pseudo-measurement sigma"),
        NoiseSpec("vertical", "m/s", 0.1, "vertical velocity pseudo-measurement sigma"),
        *SLIP_NOISE,
    ),
    unit_keys=("speed", "steer"),
)


def twist(speed: np.ndarray, steer: np.ndarray, k_speed: float, k_steer: float,
          steer_offset: float, wheelbase: float) -> tuple[np.ndarray, ...]:
    """Return (v, ω, dv/dθ, dω/dθ) per reading, θ in SPEC order (vectorised over readings)."""
    v = k_speed * speed
    a = k_steer * steer + steer_offset
    tan = np.tan(a)
    sec2 = 1.0 + tan * tan
    w = v * tan / wheelbase
    zero = np.zeros_like(v)
    dv = np.stack([speed, zero, zero, zero], axis=1)
    dw = np.stack([speed * tan / wheelbase, v * sec2 * steer / wheelbase, v * sec2 / wheelbase,
                   -w / wheelbase], axis=1)
    return v, w, dv, dw


class AckermannSensor(TwistSensor):
    """A Ackermann odometer in the vehicle graph (everything else from :class:`TwistSensor`)."""

    SPEC = SPEC
    COLUMNS = ("speed", "steer")
    MODEL = staticmethod(twist)
