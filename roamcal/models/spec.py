"""What each sensor kind's model declares: its calibration parameters and noise settings.

Each ``models/<kind>.py`` holds one :class:`ModelSpec` (parameters with shapes, units and
defaults; noise keys with defaults) next to the factor that uses them. The config validator and
the calibration writer read these specs, so names live in one place.
"""

from __future__ import annotations

import math
import reprlib
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Bound:
    """A closed range ``[lo, hi]`` (``positive``: also above 0) and what it stands for.

    A value outside is a typo or a unit slip (a wheelbase of -1.25 m, a rotation of 1e308 rad),
    refused by the config validator with the key and the range. The ranges are generous: they
    exclude only what no vehicle can have.
    """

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


#: Ranges several parameters share (and the config's ``position:`` / ``rotation_rpy:``).
PLACEMENT = Bound(-100.0, 100.0, "a placement on the vehicle, metres")
ANGLES = Bound(-2 * math.pi, 2 * math.pi, "an angle in radians")
FIELD_VALUE = Bound(-1e9, 1e9, "a magnetometer value in its unit")
RAW_GAIN = Bound(-1e6, 1e6, "a gain of the vehicle's raw units")


@dataclass(frozen=True)
class Physical:
    """The range a *solved* value must lie in to be physical (the built-in quality check).

    Much narrower than :class:`Bound`, which refuses a config's typos: a solve that ends
    outside is not refused but fails the check ``physical_range`` (``roamcal.checks``; exit 1
    unless ``--accept-checks``). ``lo``/``hi`` bound each element; with ``relative`` they bound
    the ratio of each element to its initial value instead (a gain whose unit is the log's own);
    ``max_condition``: a matrix must have a positive determinant and a condition number at most
    this; ``below_field``: the vector's norm must stay below the magnetometer field's norm.
    ``why`` says, in a few words, what lies beyond; ``advice``, when given, what to do (the
    check's generic advice otherwise).
    """

    why: str
    lo: float = -math.inf
    hi: float = math.inf
    relative: bool = False
    max_condition: float | None = None
    below_field: bool = False
    advice: str = ""

    @property
    def limit(self) -> str:
        """Return the limit as a report shows it, e.g. ``[-0.1, 0.1]``."""
        if self.max_condition is not None:
            return f"det > 0, condition number <= {self.max_condition:g}"
        if self.below_field:
            return "norm < |field|"
        span = f"[{self.lo:g}, {self.hi:g}]"
        return f"{span} x the initial value" if self.relative else span


@dataclass(frozen=True)
class ParamSpec:
    """One calibration parameter: name, shape, unit, default value, default prior sigma, the
    range a config may give it (``bound``) and the range a solved value must lie in to be
    physical (``physical``; None: any value within ``bound``), both in its unit."""

    name: str
    shape: tuple[int, ...]
    unit: str
    default: Any
    prior_sigma: Any
    doc: str = ""
    bound: Bound | None = None
    physical: Physical | None = None

    def as_array(self, value: Any) -> np.ndarray:
        """Return a value as a float64 array of this parameter's shape (ValueError if not)."""
        arr = np.asarray(value, dtype=np.float64)
        if arr.shape != self.shape:
            if arr.size == int(np.prod(self.shape)) and arr.ndim == 1 and len(self.shape) == 2:
                return arr.reshape(self.shape)
            want = "a number" if self.shape == () else f"shape {list(self.shape)}"
            shown = reprlib.repr(value)  # bounded: the value may be huge
            raise ValueError(f"expected {want}, got {shown}")
        return arr

    @property
    def size(self) -> int:
        """Number of scalar elements."""
        return int(np.prod(self.shape)) if self.shape else 1


#: The ``time_offset`` parameter of every kind whose readings are not on the IMU's clock.
TIME_OFFSET = ParamSpec(
    "time_offset", (), "s", 0.0, 1.0,
    "stamp offset against the IMU clock: a reading stamped t was taken at IMU time "
    "t − time_offset (positive: the stamps are late)",
    Bound(-3600.0, 3600.0, "a clock offset in seconds"),
    # driver and recorder lags are tens to hundreds of ms; seconds mean a wrong clock or a
    # solve that slid along the track
    Physical("a stamp lag beyond any driver's or recorder's: a wrong clock", -2.0, 2.0))


@dataclass(frozen=True)
class NoiseSpec:
    """One noise setting: name, unit and default value (a sigma unless the unit says otherwise)."""

    name: str
    unit: str
    default: float
    doc: str = ""


#: Odometry noise that grows with the distance driven (wheel slip), beside the readings' own:
#: an interval's position variance gains slip²·d and its heading variance slip_yaw²·d (d in m).
#: 0 (the default) keeps the readings' white noise only, which is what the simulator draws.
SLIP_NOISE = (
    NoiseSpec("slip", "m/sqrt(m)", 0.0, "forward and lateral position sigma per square-root "
              "metre driven (wheel slip; 0: none)"),
    NoiseSpec("slip_yaw", "rad/sqrt(m)", 0.0, "heading sigma per square-root metre driven "
              "(0: none)"),
)


@dataclass(frozen=True)
class ModelSpec:
    """A sensor kind's parameters and noise settings, plus the ``units:`` keys it accepts."""

    kind: str
    params: tuple[ParamSpec, ...]
    noise: tuple[NoiseSpec, ...]
    unit_keys: tuple[str, ...] = ()
    doc: str = ""

    def param(self, name: str) -> ParamSpec:
        """Return the named parameter's spec (KeyError if the kind has none of that name)."""
        for p in self.params:
            if p.name == name:
                return p
        raise KeyError(name)

    @property
    def param_names(self) -> tuple[str, ...]:
        """Names of all parameters."""
        return tuple(p.name for p in self.params)

    @property
    def noise_defaults(self) -> dict[str, float]:
        """Noise settings with their defaults."""
        return {n.name: n.default for n in self.noise}
