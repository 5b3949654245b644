"""The World Magnetic Model field (roamcal.geomag): published test values, dates, notes, prior."""

from __future__ import annotations

import math

import numpy as np
import pytest

from roamcal import geomag

#: NOAA's WMM2020 test values (WMM2020testvalues.pdf): year, alt km, lat, lon, X, Y, Z nT, I deg.
WMM2020 = [
    (2022.5, 0.0, 80.0, 0.0, 6529.9, 1.1, 54713.4, 83.19),
    (2020.0, 100.0, 0.0, 120.0, 37636.7, 104.9, -10474.8, -15.55),
    (2022.5, 0.0, -80.0, 240.0, 6016.5, 15776.7, -52251.6, -72.09),
]


@pytest.mark.parametrize(("year", "alt_km", "lat", "lon", "x", "y", "z", "dip"), WMM2020)
def test_field_matches_noaa_published_values(year: float, alt_km: float, lat: float, lon: float,
                                             x: float, y: float, z: float, dip: float) -> None:
    """ENU in tesla is (Y, X, −Z) of NOAA's north/east/down nT figures, to their 0.1 nT."""
    f = geomag.earth_field(lat, lon, alt_km * 1000.0, year)
    assert f.enu_t * 1e9 == pytest.approx([y, x, -z], abs=0.15)
    assert math.degrees(f.dip_rad) == pytest.approx(dip, abs=0.01)
    assert f.norm_t == pytest.approx(math.sqrt(x * x + y * y + z * z) * 1e-9, rel=1e-5)
    assert f.in_unit("uT") == pytest.approx(f.enu_t * 1e6)


def test_simulator_datum_and_date_give_a_milan_field() -> None:
    """The simulator's datum and start (1.7e18 ns, 2023-11): |h| near 47.8 uT, dip 61.7 deg."""
    year = geomag.decimal_year(1_700_000_000_000_000_000)
    assert year == pytest.approx(2023.87, abs=0.01)
    f = geomag.earth_field(45.47, 9.23, 120.0, year)
    assert f.norm_t == pytest.approx(47.76e-6, abs=0.05e-6)
    assert math.degrees(f.dip_rad) == pytest.approx(61.7, abs=0.05)
    assert f.model == "WMM-2020"
    # the attitude-only graph's world: magnetic north on y, same norm and dip
    v = f.magnetic_frame("T")
    assert v[0] == 0.0 and np.linalg.norm(v) == pytest.approx(f.norm_t)


def test_no_model_without_a_place_or_a_date() -> None:
    """No datum, the x/y/z placeholder, stamps from t = 0 or outside the model: None, a note."""
    none, note = geomag.field_at("mag", None, 1_700_000_000_000_000_000)
    assert none is None and "no datum" in note and "mag" in note
    assert geomag.field_at("mag", (0.0, 0.0, 0.0), 1_700_000_000_000_000_000)[0] is None
    none, note = geomag.field_at("mag", (45.0, 9.0, 0.0), 0)
    assert none is None and "not dates" in note
    assert geomag.decimal_year(5 * 10**9) is None  # a CSV clock starting at 5 s
    none, note = geomag.field_at("mag", (45.0, 9.0, 0.0), 1_000_000_000 * 10**9)  # 2001
    assert none is None and "2010-2030" in note
    model, note = geomag.field_at("mag", (45.0, 9.0, 0.0), 1_700_000_000_000_000_000)
    assert model is not None and "WMM-2020" in note


def test_norm_dip_jacobian_matches_numerical_derivatives() -> None:
    """The prior's Jacobian on h (ENU) against central differences."""
    h = np.array([1.5e-6, 22e-6, -40e-6])
    _, _, jac = geomag.norm_dip(h)
    num = np.zeros((2, 3))
    for i in range(3):
        d = np.zeros(3)
        d[i] = 1e-10
        a, b = geomag.norm_dip(h + d), geomag.norm_dip(h - d)
        num[:, i] = (np.array(a[:2]) - np.array(b[:2])) / 2e-10
    assert jac == pytest.approx(num, rel=1e-5, abs=1e-3)
    _, dip, _ = geomag.norm_dip(h)
    assert dip == pytest.approx(math.atan2(40.0, math.hypot(1.5, 22.0)))
