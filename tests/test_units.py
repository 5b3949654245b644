"""Unit conversion: the factors users rely on, aliases from headers, exact time conversion."""

from __future__ import annotations

import math

import numpy as np
import pytest

from roamcal import units as U


@pytest.mark.parametrize(("key", "unit", "value", "expected"), [
    ("gyro", "deg/s", 180.0, math.pi),
    ("gyro", "rad/s", 1.25, 1.25),
    ("gyro", "rpm", 60.0, 2 * math.pi),
    ("accel", "g", 1.0, 9.80665),
    ("accel", "mg", 1000.0, 9.80665),
    ("accel", "m/s^2", 3.5, 3.5),
    ("steer", "deg", 90.0, math.pi / 2),
    ("steer", "rad", 0.3, 0.3),
    ("steer", "raw", 412.0, 412.0),
    ("speed", "km/h", 36.0, 10.0),
    ("speed", "mph", 1.0, 0.44704),
    ("wheel", "rpm", 30.0, math.pi),
    ("position", "cm", 250.0, 2.5),
])
def test_factor_takes_values_to_internal_units(key: str, unit: str, value: float,
                                               expected: float) -> None:
    assert value * U.factor(key, unit) == pytest.approx(expected, rel=1e-12)


def test_unknown_unit_and_key_are_user_errors() -> None:
    with pytest.raises(U.UnitError, match="unknown unit 'furlong/s' for gyro; expected one of"):
        U.factor("gyro", "furlong/s")
    with pytest.raises(U.UnitError, match="no unit conversion for 'colour'; known keys"):
        U.factor("colour", "red")


def test_field_units_convert_only_on_request() -> None:
    assert U.field_factor("uT", "T") == pytest.approx(1e-6)
    assert U.field_factor("gauss", "uT") == pytest.approx(100.0)
    assert U.field_factor("mT", "nT") == pytest.approx(1e6)
    factors = U.column_factors("magnetometer", {"mag": "uT"}, ["mag_x", "var_mag_x"])
    assert factors == {"mag_x": 1.0, "var_mag_x": 1.0}  # magnetometer values keep their unit


@pytest.mark.parametrize(("key", "written", "canonical"), [
    ("gyro", "°/s", "deg/s"), ("gyro", "dps", "deg/s"), ("gyro", "RAD/S", "rad/s"),
    ("accel", "m/s²", "m/s^2"), ("accel", "G", "g"), ("mag", "µT", "uT"), ("mag", "ut", "uT"),
    ("mag", "Gauss", "gauss"), ("t", "sec", "s"), ("t", "nsec", "ns"), ("steer", "°", "deg"),
])
def test_header_spellings_map_to_table_names(key: str, written: str, canonical: str) -> None:
    assert U.canonical(key, written) == canonical


def test_header_spelling_of_another_quantity_is_not_accepted() -> None:
    assert U.canonical("mag", "g") is None  # g is gravity, not gauss
    assert U.canonical("gyro", "m/s^2") is None


def test_variance_columns_scale_by_the_square() -> None:
    f = U.column_factors("imu", {"gyro": "deg/s"},
                         ["gyro_x", "var_gyro_x", "accel_x", "qw"])
    d = math.pi / 180
    assert f == {"gyro_x": d, "var_gyro_x": pytest.approx(d * d), "accel_x": 1.0, "qw": 1.0}
    g = U.column_factors("gnss", {"position": "cm"}, ["x", "alt", "var_e", "lat"])
    assert g == {"x": 0.01, "alt": 0.01, "var_e": pytest.approx(1e-4), "lat": 1.0}
    o = U.column_factors("odometry", {"speed": "km/h", "yaw_rate": "deg/s"}, ["vx", "wz"])
    assert o == {"vx": pytest.approx(1 / 3.6), "wz": pytest.approx(d)}


def test_defaults_leave_raw_readings_alone() -> None:
    f = U.column_factors("ackermann", {}, ["speed", "steer"])
    assert f == {"speed": 1.0, "steer": 1.0}


def test_to_ns_keeps_integer_stamps_exact_and_rounds_floats() -> None:
    t = np.array([1_700_000_000_123_456_789, 1_700_000_000_123_456_790], dtype=np.int64)
    assert U.to_ns(t, "ns").tolist() == t.tolist()
    us = np.array([1_700_000_000_123_456], dtype=np.int64)
    assert U.to_ns(us, "us").tolist() == [1_700_000_000_123_456_000]
    assert U.to_ns(np.array([0.1, 2.5e-9, 135.326642]), "s").tolist() == [
        100_000_000, 2, 135_326_642_000]
    assert U.to_ns(np.array([1.5]), "ms").tolist() == [1_500_000]
    assert U.to_ns(np.array([1.0]), "s").dtype == np.int64
