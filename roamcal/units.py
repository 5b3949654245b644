"""Unit names the config accepts and their factors to roamcal's internal units.

Internal units: rad/s, m/s^2, rad, m, s (times: int64 ns). Magnetic fields are never converted:
importers keep the reading's unit (tesla for sensor_msgs/MagneticField, ``units.mag`` for a CSV)
and record it in ``SensorData.units``, because the magnetometer model is scale-free and
calibration.yaml states the unit it was solved in (:func:`field_factor` converts on request).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

import numpy as np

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


#: Spellings seen in CSV headers (``Gyroscope X (°/s)``) mapped to the names above.
ALIASES: dict[str, str] = {
    "dps": "deg/s", "°/s": "deg/s", "deg/sec": "deg/s", "degree/s": "deg/s",
    "degrees/s": "deg/s", "rad/sec": "rad/s", "rps": "rad/s",
    "m/s²": "m/s^2", "m/s/s": "m/s^2", "m/sec^2": "m/s^2", "ms^-2": "m/s^2", "m s^-2": "m/s^2",
    "µT": "uT", "μT": "uT", "microtesla": "uT", "nanotesla": "nT", "Gauss": "gauss",
    "gs": "gauss", "degrees": "deg", "degree": "deg", "°": "deg", "radians": "rad",
    "sec": "s", "secs": "s", "seconds": "s", "msec": "ms", "usec": "us", "µs": "us",
    "μs": "us", "nsec": "ns", "kph": "km/h", "kmh": "km/h", "m/sec": "m/s", "meters": "m",
    "metres": "m",
}

#: Default unit of each ``units:`` key when neither the config nor the CSV header names one.
DEFAULT_UNITS: dict[str, str] = {
    "gyro": "rad/s", "accel": "m/s^2", "steer": "raw", "speed": "raw", "wheel": "rad/s",
    "yaw_rate": "rad/s", "position": "m", "t": "s",
}

#: Per kind, which ``units:`` key scales each stream column (variances scale by its square).
#: Magnetometer columns are listed but never converted (see module docstring).
COLUMN_UNIT_KEYS: dict[str, dict[str, str]] = {
    "imu": {f"{p}{a}_{x}": a for a in ("gyro", "accel") for x in "xyz" for p in ("", "var_")},
    "gnss": {c: "position" for c in ("x", "y", "z", "alt", "var_e", "var_n", "var_u")},
    "magnetometer": {f"{p}mag_{x}": "mag" for x in "xyz" for p in ("", "var_")},
    "ackermann": {c: k for k in ("speed", "steer") for c in (k, f"var_{k}")},
    "diff_drive": {f"{p}wheel_{s}": "wheel" for s in ("left", "right") for p in ("", "var_")},
    "odometry": {
        **{f"{p}v{x}": "speed" for x in "xyz" for p in ("", "var_")},
        **{f"{p}w{x}": "yaw_rate" for x in "xyz" for p in ("", "var_")},
    },
    "pose": {},
}


def canonical(key: str, unit: str) -> str | None:
    """Return the table spelling of a unit for ``units.<key>``, or None if it is not one."""
    table = UNIT_TABLES.get(key, {})
    for cand in (unit, unit.strip(), ALIASES.get(unit.strip(), "")):
        if cand in table:
            return cand
    low = unit.strip().lower()
    for name in table:
        if name.lower() == low:
            return name
    return None


def column_factors(kind: str, units: Mapping[str, str], columns: Iterable[str]) -> dict[str, float]:
    """Return the multiplier of each stream column of a kind for the given ``units:`` mapping.

    Columns without a unit key, and magnetometer columns (kept in their own unit), get 1.0;
    variance columns (``var_*``) get the square of their value column's factor.
    """
    keys = COLUMN_UNIT_KEYS.get(kind, {})
    out: dict[str, float] = {}
    for col in columns:
        key = keys.get(col)
        if key is None or key == "mag":
            out[col] = 1.0
            continue
        f = factor(key, units.get(key, DEFAULT_UNITS[key]))
        out[col] = f * f if col.startswith("var_") else f
    return out


def to_ns(values: np.ndarray, unit: str) -> np.ndarray:
    """Convert times in ``unit`` (s, ms, us, ns) to int64 nanoseconds.

    Integer input is multiplied exactly (no float round trip), so nanosecond stamps at epoch
    scale keep every digit; float input is rounded to the nearest nanosecond.
    """
    scale = factor("t", unit)
    arr = np.asarray(values)
    if np.issubdtype(arr.dtype, np.integer):
        return arr.astype(np.int64) * np.int64(scale)
    return np.rint(arr.astype(np.float64) * scale).astype(np.int64)


def parse_window(text: str) -> tuple[float, float]:
    """Parse ``T0:T1`` (seconds) into (t0, t1) with 0 <= t0 < t1.

    Raises ValueError("format") when the text is not two numbers, ValueError("order") when
    they are not finite or not in order; callers turn these into their own option's message.
    """
    parts = str(text).split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        t0, t1 = float(parts[0]), float(parts[1])
    except ValueError:
        raise ValueError("format") from None
    if not (math.isfinite(t0) and math.isfinite(t1) and 0 <= t0 < t1):
        raise ValueError("order")
    return t0, t1
