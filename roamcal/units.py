"""Unit names the config accepts and their factors to roamcal's internal units.

Internal units: rad/s, m/s^2, rad, m, s. Magnetic fields convert to tesla only when the config
asks (``units: {mag: uT}`` keeps raw numbers in uT; see :data:`FIELD_UNITS`), because the
magnetometer model is scale-free and calibration.yaml states the unit it was solved in.
"""

from __future__ import annotations

import math

from roamcal.errors import RoamcalError

G0 = 9.80665  # standard gravity, m/s^2

ANGULAR_RATE: dict[str, float] = {"rad/s": 1.0, "deg/s": math.pi / 180.0, "rpm": 2 * math.pi / 60}
ACCELERATION: dict[str, float] = {"m/s^2": 1.0, "m/s2": 1.0, "g": G0, "mg": G0 * 1e-3}
ANGLE: dict[str, float] = {"rad": 1.0, "deg": math.pi / 180.0}
LENGTH: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001, "km": 1000.0}
SPEED: dict[str, float] = {"m/s": 1.0, "km/h": 1 / 3.6, "mph": 0.44704, "raw": 1.0}
TIME: dict[str, float] = {"s": 1e9, "ms": 1e6, "us": 1e3, "ns": 1.0}  # factor to nanoseconds
FIELD_UNITS: dict[str, float] = {"T": 1.0, "mT": 1e-3, "uT": 1e-6, "nT": 1e-9, "gauss": 1e-4}


class UnitError(RoamcalError):
    """A unit string is not one roamcal knows for that quantity."""


#: Which table a ``units:`` key of each kind draws from. ``raw`` keeps the numbers as they are.
UNIT_TABLES: dict[str, dict[str, float]] = {
    "gyro": ANGULAR_RATE,
    "accel": ACCELERATION,
    "mag": FIELD_UNITS,
    "steer": {**ANGLE, "raw": 1.0},
    "speed": SPEED,
    "wheel": ANGULAR_RATE,
    "yaw_rate": ANGULAR_RATE,
    "position": {**LENGTH, "deg": 1.0},
    "t": TIME,
}


def factor(key: str, unit: str) -> float:
    """Return the multiplier taking a value in ``unit`` to roamcal's unit for ``units.<key>``."""
    table = UNIT_TABLES.get(key)
    if table is None:
        raise UnitError(f"no unit conversion for {key!r}; known keys: {', '.join(UNIT_TABLES)}")
    if unit not in table:
        raise UnitError(f"unknown unit {unit!r} for {key}; expected one of {', '.join(table)}")
    return table[unit]


def field_factor(from_unit: str, to_unit: str) -> float:
    """Return the multiplier converting a magnetic field value between two field units."""
    return FIELD_UNITS[from_unit] / FIELD_UNITS[to_unit]
