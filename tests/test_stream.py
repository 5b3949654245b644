"""The measurement stream: tables normalised and sorted, logs merged, memory kept small."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from roamcal.stream import (
    KIND_COLUMNS,
    MeasurementStream,
    SensorData,
    SensorKind,
    Source,
    count_order_problems,
    normalize_table,
)

IMU_COLS = KIND_COLUMNS[SensorKind.IMU].required[0]


def imu_table(t_ns: list[int] | np.ndarray, fill: float = 0.0) -> pd.DataFrame:
    t = np.asarray(t_ns, dtype=np.int64)
    return pd.DataFrame({"t_ns": t, **{c: np.full(len(t), fill) for c in IMU_COLS}})


def imu(name: str, t_ns: list[int], fill: float = 0.0, file: str = "a.mcap") -> SensorData:
    return SensorData(name, SensorKind.IMU, imu_table(t_ns, fill), Source(file, "/imu"))


def test_normalize_sorts_stably_and_casts() -> None:
    table = pd.DataFrame({"t_ns": [30, 10, 20, 10], "lat": [3, 1, 2, 4], "lon": [0, 0, 0, 0],
                          "alt": [1, 1, 1, 1]})
    out = normalize_table(SensorKind.GNSS, table, "gps")
    assert out["t_ns"].tolist() == [10, 10, 20, 30]
    assert out["lat"].tolist() == [1, 4, 2, 3]  # equal stamps keep their arrival order
    assert out["t_ns"].dtype == np.int64 and out["lat"].dtype == np.float64
    assert out.index.tolist() == [0, 1, 2, 3]


def test_normalize_accepts_either_gnss_column_set() -> None:
    local = pd.DataFrame({"t_ns": [0], "x": [1.0], "y": [2.0], "z": [3.0], "var_e": [0.1]})
    assert normalize_table(SensorKind.GNSS, local).shape == (1, 5)


@pytest.mark.parametrize(("table", "match"), [
    (pd.DataFrame({"gyro_x": [0.0]}), "no t_ns"),
    (pd.DataFrame({"t_ns": [0], "gyro_x": [0.0]}), "needs columns gyro_x/gyro_y"),
    (imu_table([0]).assign(temperature=[20.0]), r"unknown columns \['temperature'\]"),
])
def test_normalize_rejects_tables_an_importer_got_wrong(table: pd.DataFrame, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        normalize_table(SensorKind.IMU, table, "imu")


def test_sensor_data_is_sorted_and_reports_rate_and_span() -> None:
    d = imu("imu", [20_000_000, 0, 10_000_000, 30_000_000])
    assert d.t_ns.tolist() == [0, 10_000_000, 20_000_000, 30_000_000]
    assert d.rate_hz == pytest.approx(100.0)
    assert d.span_s == pytest.approx(0.03)
    assert d.values("gyro_x", "accel_z").shape == (4, 2)
    assert d.has("gyro_x") and not d.has("qw")
    assert d.t_s[1] == pytest.approx(0.01)


def test_count_order_problems_in_arrival_order() -> None:
    assert count_order_problems(np.array([0, 1, 2, 3])) == (0, 0)
    assert count_order_problems(np.array([0, 2, 1, 3, 3, 3])) == (1, 2)
    assert count_order_problems(np.array([5])) == (0, 0)
    assert count_order_problems(np.array([], dtype=np.int64)) == (0, 0)


def test_add_merges_logs_of_one_sensor_in_time_order() -> None:
    stream = MeasurementStream()
    first = imu("imu", [0, 20, 40], fill=1.0)
    first.drops.nonfinite = 2
    second = imu("imu", [10, 30], fill=2.0, file="b.mcap")
    second.drops.nonfinite = 1
    second.warnings.append("from b")
    stream.add(first)
    stream.add(second)
    merged = stream["imu"]
    assert len(stream) == 1 and len(merged) == 5
    assert merged.t_ns.tolist() == [0, 10, 20, 30, 40]
    assert merged.values("gyro_x")[:, 0].tolist() == [1, 2, 1, 2, 1]
    assert merged.drops.nonfinite == 3 and merged.warnings == ["from b"]
    assert stream.n_messages == 5 and stream.t0_ns == 0 and stream.t1_ns == 40


def test_add_keeps_different_sensors_apart_and_lists_by_kind() -> None:
    stream = MeasurementStream()
    stream.add(imu("imu", [0, 1]))
    gps = pd.DataFrame({"t_ns": [5], "lat": [45.0], "lon": [9.0], "alt": [100.0]})
    stream.add(SensorData("gps", SensorKind.GNSS, gps, Source("a.mcap", "/fix")))
    assert list(stream) == ["imu", "gps"]
    assert [s.name for s in stream.of_kind(SensorKind.GNSS)] == ["gps"]
    assert stream.t1_ns == 5


def test_add_refuses_a_name_with_two_kinds_or_two_units() -> None:
    stream = MeasurementStream()
    stream.add(imu("s", [0]))
    gps = pd.DataFrame({"t_ns": [5], "lat": [45.0], "lon": [9.0], "alt": [100.0]})
    with pytest.raises(ValueError, match=r"'s' is imu in a.mcap \[/imu\] but gnss"):
        stream.add(SensorData("s", SensorKind.GNSS, gps, Source("b.mcap", "/fix")))
    mag = pd.DataFrame({"t_ns": [0], "mag_x": [1.0], "mag_y": [0.0], "mag_z": [0.0]})
    stream.add(SensorData("m", SensorKind.MAGNETOMETER, mag, Source("a.csv"), units={"mag": "uT"}))
    with pytest.raises(ValueError, match="units"):
        stream.add(SensorData("m", SensorKind.MAGNETOMETER, mag.assign(t_ns=[1]), Source("b.bag"),
                              units={"mag": "T"}))


def test_one_hour_imu_fits_well_under_a_gigabyte() -> None:
    n = 1_000_000  # about an hour of 100 Hz IMU plus the other sensors' worth of rows
    rng = np.random.default_rng(0)
    t = np.arange(n, dtype=np.int64) * 3_600_000 + 1_700_000_000_000_000_000
    table = pd.DataFrame({"t_ns": t, **{c: rng.standard_normal(n) for c in IMU_COLS},
                          **{c: np.full(n, 1e-4) for c in KIND_COLUMNS[SensorKind.IMU].variances}})
    stream = MeasurementStream()
    stream.add(SensorData("imu", SensorKind.IMU, table, Source("big.mcap", "/imu")))
    used = stream.memory_bytes()
    assert used == pytest.approx(n * 13 * 8, rel=0.01)  # 8 bytes per value, nothing boxed
    assert used < 200 * 2**20
    assert stream["imu"].t_ns[-1] == t[-1]
