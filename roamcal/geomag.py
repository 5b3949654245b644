"""The Earth's magnetic field from the World Magnetic Model, as a start and prior for magnetometers.

With soft iron M and field h both estimated, a magnetometer only observes M·|h|: the field's
scale is a gauge, and without a prior it is absorbed by the soft iron (on public car logs the
field norm came out 2.7-6× wrong). The WMM (NOAA/BGS, the standard of navigation and heading
systems; through pygeomag, pure Python, its coefficients 2010-2030 shipped with it) gives the
field at the datum and the log's date: its norm and dip fix that gauge and the sign of h.

Vectors are world ENU in tesla; :func:`in_unit` converts to a reading's unit. The prior is
loose (:data:`NORM_SIGMA_FRACTION`, :data:`DIP_SIGMA_RAD`) so that a real local anomaly of a few
µT or a few degrees of dip, which the readings observe, is not forced to the model.
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass

import numpy as np

from roamcal.units import FIELD_UNITS

#: Prior sigma of |h| as a fraction of the model's norm (2.4 µT at 48 µT: a local anomaly).
NORM_SIGMA_FRACTION = 0.05
#: Prior sigma of the dip (inclination).
DIP_SIGMA_RAD = math.radians(3.0)
#: Years the shipped WMM coefficients cover (WMM-2010 to WMM-2025).
FIRST_YEAR, END_YEAR = 2010.0, 2030.0


@dataclass(frozen=True)
class EarthField:
    """The model field at one place and date: ENU vector (T), norm, dip and declination."""

    enu_t: np.ndarray  # (3,) east, north, up, tesla
    norm_t: float
    dip_rad: float  # inclination, positive when the field points down
    declination_rad: float  # east of geographic north
    model: str  # e.g. "WMM-2020"
    where: str  # "lat 45.47, lon 9.23, alt 120 m, 2023-11-14"

    def in_unit(self, unit: str) -> np.ndarray:
        """Return the ENU vector in a reading's unit (``units.mag``: T, mT, uT, nT, gauss)."""
        return self.enu_t / FIELD_UNITS.get(unit, 1.0)

    def magnetic_frame(self, unit: str) -> np.ndarray:
        """Return the vector in a frame whose y axis is magnetic north (east = 0), in ``unit``.

        The attitude-only graph's world: yaw is unobservable there, so north is magnetic.
        """
        v = np.array([0.0, math.cos(self.dip_rad), -math.sin(self.dip_rad)]) * self.norm_t
        return v / FIELD_UNITS.get(unit, 1.0)

    def describe(self, unit: str) -> str:
        """Return a one-line summary in the reading's unit, for notes."""
        scale = FIELD_UNITS.get(unit, 1.0)
        return (f"{self.model} at {self.where}: |h| {self.norm_t / scale:.4g} {unit}, dip "
                f"{math.degrees(self.dip_rad):.2f} deg, declination "
                f"{math.degrees(self.declination_rad):.2f} deg")


def decimal_year(t_ns: int) -> float | None:
    """Return the decimal year of an epoch stamp (ns), or None when it is not a plausible date.

    A log whose clock starts near 0 (a CSV at t = 0 s, a robot's boot time) gives 1970: no date.
    """
    try:
        when = dt.datetime.fromtimestamp(int(t_ns) * 1e-9, tz=dt.UTC)
    except (OverflowError, OSError, ValueError):
        return None
    start = dt.datetime(when.year, 1, 1, tzinfo=dt.UTC)
    end = dt.datetime(when.year + 1, 1, 1, tzinfo=dt.UTC)
    year = when.year + (when - start) / (end - start)
    return year if year >= 1990.0 else None


def datum_known(lat: float, lon: float, alt: float) -> bool:
    """Tell whether a datum is a real place: (0, 0, 0) is the vehicle graph's x/y/z placeholder."""
    return bool(np.all(np.isfinite([lat, lon, alt]))) and (lat, lon, alt) != (0.0, 0.0, 0.0)


def earth_field(lat: float, lon: float, alt_m: float, year: float) -> EarthField:
    """Return the WMM field at a geodetic place (deg, m above the ellipsoid) and decimal year.

    Raises ValueError outside the shipped models' years (:data:`FIRST_YEAR`-:data:`END_YEAR`).
    """
    from pygeomag import GeoMag

    if not FIRST_YEAR <= year < END_YEAR:
        raise ValueError(f"the World Magnetic Model shipped with pygeomag covers "
                         f"{FIRST_YEAR:.0f}-{END_YEAR:.0f}, not {year:.2f}")
    geo_mag = GeoMag(base_year=int(year))
    res = geo_mag.calculate(glat=float(lat), glon=float(lon), alt=float(alt_m) / 1000.0,
                            time=float(year))
    enu = np.array([res.y, res.x, -res.z]) * 1e-9  # WMM: x north, y east, z down, nT
    date = (dt.datetime(int(year), 1, 1) + dt.timedelta(days=(year % 1) * 365.25)).date()
    return EarthField(enu_t=enu, norm_t=float(np.linalg.norm(enu)),
                      dip_rad=math.radians(res.i), declination_rad=math.radians(res.d),
                      model=geo_mag.model, where=f"lat {lat:.4f}, lon {lon:.4f}, alt "
                                                f"{alt_m:.0f} m, {date.isoformat()}")


def field_at(sensor: str, datum: tuple[float, float, float] | None,
             t0_ns: int) -> tuple[EarthField | None, str]:
    """Return the model field for a magnetometer's log, or None, and the note that says which.

    ``datum`` (lat, lon, alt) None or a placeholder: no location, so no model (the start comes
    from the readings). Stamps that are not a plausible date, or a year outside the model: no
    model either. The note names the sensor and what was used.
    """
    if datum is None or not datum_known(*datum):
        return None, (f"{sensor}: no datum (no GNSS fix or datum: in the config), so no World "
                      f"Magnetic Model prior: the field starts from the readings and its scale "
                      f"is only a gauge; set datum: {{lat, lon, alt}} to use the model")
    year = decimal_year(t0_ns)
    if year is None:
        return None, (f"{sensor}: the log's stamps are not dates (they start at "
                      f"{int(t0_ns) * 1e-9:.0f} s since 1970), so no World Magnetic Model "
                      f"prior: the field starts from the readings")
    try:
        model = earth_field(*datum, year)
    except ValueError as err:
        return None, f"{sensor}: no World Magnetic Model prior ({err}); the field starts from " \
                     f"the readings"
    return model, (f"{sensor}: field start and prior (norm sigma "
                   f"{100 * NORM_SIGMA_FRACTION:g} %, dip sigma "
                   f"{math.degrees(DIP_SIGMA_RAD):g} deg) from the "
                   f"{model.describe('uT')}")


def norm_dip(h: np.ndarray) -> tuple[float, float, np.ndarray]:
    """Return |h|, its dip atan2(−h_up, |h_horizontal|) and their Jacobians (2, 3) in ENU."""
    h = np.asarray(h, float)
    horiz = float(math.hypot(h[0], h[1]))
    norm2 = float(h @ h)
    norm = math.sqrt(norm2)
    jac = np.zeros((2, 3))
    if norm > 0:
        jac[0] = h / norm
    if horiz > 0:
        # d dip/dU = −H/F², d dip/dH = U/F², dH/d(e, n) = (e, n)/H
        jac[1, :2] = h[2] / norm2 * h[:2] / horiz
        jac[1, 2] = -horiz / norm2
    return norm, math.atan2(-h[2], horiz), jac
