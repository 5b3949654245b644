"""CSV importer: the file shapes users bring, read as they are, converted and checked."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from roamcal.config import Config, load_config
from roamcal.errors import ConfigError, LogReadError
from roamcal.io import csv as csvio
from roamcal.io import load_stream
from roamcal.stream import SensorKind
from roamcal.units import G0

REAL = Path(__file__).resolve().parents[2] / "shared/data/real"
DEG = math.pi / 180.0

HANDHELD_HEADER = ("Time (s),Gyroscope X (deg/s),Gyroscope Y (deg/s),Gyroscope Z (deg/s),"
                   "Accelerometer X (g),Accelerometer Y (g),Accelerometer Z (g),"
                   "Magnetometer X (uT),Magnetometer Y (uT),Magnetometer Z (uT)")


def handheld_config(tmp_path: Path, file: str = "imu_mag_handheld.csv") -> Config:
    """Write the config a user of the handheld IMU file would write, and load it."""
    axes = "XYZ"
    doc = {"sensors": {
        "imu": {"kind": "imu", "file": file,
                "columns": {"t": "Time (s)",
                            **{f"gyro_{a.lower()}": f"Gyroscope {a} (deg/s)" for a in axes},
                            **{f"accel_{a.lower()}": f"Accelerometer {a} (g)" for a in axes}},
                "units": {"gyro": "deg/s", "accel": "g"}},
        "mag": {"kind": "magnetometer", "file": file,
                "columns": {"t": "Time (s)",
                            **{f"mag_{a.lower()}": f"Magnetometer {a} (uT)" for a in axes}},
                "units": {"mag": "uT"}},
    }}
    return write_config(tmp_path, doc)


def write_config(tmp_path: Path, doc: dict) -> Config:
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return load_config(path)


def test_handheld_file_gives_imu_and_magnetometer_converted(tmp_path: Path) -> None:
    log = tmp_path / "imu_mag_handheld.csv"
    log.write_text(HANDHELD_HEADER + "\n"
                   "0,1.5,-90,180,0.001,-0.02,0.997,15.3,0.43,-41.06\n"
                   "0.010078907,0.5,0,0,0,0,1,15.31,-0.31,-41.07\n"
                   "0.02,0,0,-45,1,0,0,15.32,0,-41.0\n")
    stream = load_stream([log], handheld_config(tmp_path))
    imu, mag = stream["imu"], stream["mag"]
    assert imu.kind == SensorKind.IMU and mag.kind == SensorKind.MAGNETOMETER
    assert len(imu) == len(mag) == 3
    assert imu.t_ns.tolist() == [0, 10_078_907, 20_000_000]
    np.testing.assert_allclose(imu.values("gyro_x", "gyro_y", "gyro_z")[0],
                               [1.5 * DEG, -math.pi / 2, math.pi], rtol=1e-12)
    np.testing.assert_allclose(imu.values("accel_x", "accel_y", "accel_z")[1], [0, 0, G0])
    np.testing.assert_allclose(mag.values("mag_x", "mag_y", "mag_z")[0], [15.3, 0.43, -41.06])
    assert mag.units == {"mag": "uT"}
    assert imu.units == {}
    assert imu.source.file == str(log) and imu.source.topic is None


def test_real_handheld_log(tmp_path: Path) -> None:
    log = REAL / "imu_mag_handheld.csv"
    if not log.exists():
        pytest.skip(f"{log} is absent")
    stream = load_stream([log], handheld_config(tmp_path))
    imu, mag = stream["imu"], stream["mag"]
    n_rows = sum(1 for _ in log.open()) - 1
    assert len(imu) == len(mag) == n_rows
    assert imu.drops.nonfinite == 0
    assert 134.0 < imu.span_s < 137.0
    assert 99.0 < imu.rate_hz < 101.0
    first = log.open().readlines()[1].split(",")
    np.testing.assert_allclose(imu.values("gyro_x", "gyro_y", "gyro_z")[0],
                               np.array(first[1:4], float) * DEG, rtol=1e-12)
    np.testing.assert_allclose(imu.values("accel_x", "accel_y", "accel_z")[0],
                               np.array(first[4:7], float) * G0, rtol=1e-12)
    # Held by hand: specific force about 1 g, field the size of the Earth's (25..65 uT).
    accel_norm = np.linalg.norm(imu.values("accel_x", "accel_y", "accel_z"), axis=1)
    assert abs(np.median(accel_norm) - G0) < 0.05 * G0
    field = np.linalg.norm(mag.values("mag_x", "mag_y", "mag_z"), axis=1)
    assert 25.0 < np.median(field) < 65.0
    assert mag.units == {"mag": "uT"}
    gyro_deg = np.degrees(np.abs(imu.values("gyro_x", "gyro_y", "gyro_z"))).max()
    assert 50 < gyro_deg < 2000  # turned through many orientations, in deg/s before conversion


def test_handheld_file_without_columns_guesses_aliases_and_units(tmp_path: Path) -> None:
    log = tmp_path / "hh.csv"
    log.write_text(HANDHELD_HEADER + "\n0,10,0,0,0,0,1,15,0,-41\n0.01,0,0,0,0,0,1,15,0,-41\n")
    cfg = write_config(tmp_path, {"sensors": {"imu": {"kind": "imu", "file": "hh.csv"},
                                              "mag": {"kind": "magnetometer", "file": "hh.csv"}}})
    [imu, mag] = csvio.read(log, cfg)
    assert imu.values("gyro_x")[0, 0] == pytest.approx(10 * DEG)
    assert imu.values("accel_z")[0, 0] == pytest.approx(G0)
    assert mag.units == {"mag": "uT"}
    assert any("guessed" in w for w in imu.warnings)


def test_whitespace_separated_imu(tmp_path: Path) -> None:
    log = tmp_path / "imu.txt"
    log.write_text("Time dt accelX accelY accelZ omegaX omegaY omegaZ\n"
                   "0.000  0.01  0.1  -0.2  9.81   0.01 0.02 0.03\n"
                   "0.010\t0.01  0.2  -0.1  9.80  -0.01 0.00 0.04\n"
                   "  0.020 0.01  0.3   0.0  9.79   0.00 0.00 0.05  \n")
    cols = {"t": "Time", "accel_x": "accelX", "accel_y": "accelY", "accel_z": "accelZ",
            "gyro_x": "omegaX", "gyro_y": "omegaY", "gyro_z": "omegaZ"}
    for delimiter in (None, "whitespace"):
        entry = {"kind": "imu", "file": "imu.txt", "columns": cols}
        if delimiter:
            entry["delimiter"] = delimiter
        [imu] = csvio.read(log, write_config(tmp_path, {"sensors": {"imu": entry}}))
        assert len(imu) == 3
        assert imu.t_ns.tolist() == [0, 10_000_000, 20_000_000]
        np.testing.assert_allclose(imu.values("gyro_z")[:, 0], [0.03, 0.04, 0.05])
        np.testing.assert_allclose(imu.values("accel_y")[:, 0], [-0.2, -0.1, 0.0])


def test_gnss_local_metres(tmp_path: Path) -> None:
    log = tmp_path / "gps.csv"
    log.write_text("Time,X,Y,Z\n0,0,0,0\n0.2,1.5,-0.25,0.1\n0.4,3.0,-0.5,0.2\n")
    cfg = write_config(tmp_path, {"sensors": {"gps": {
        "kind": "gnss", "file": "gps.csv",
        "columns": {"t": "Time", "x": "X", "y": "Y", "z": "Z"}}}})
    [gps] = csvio.read(log, cfg)
    assert gps.has("x", "y", "z") and not gps.has("lat")
    np.testing.assert_allclose(gps.values("x", "y", "z")[1], [1.5, -0.25, 0.1])
    assert gps.rate_hz == pytest.approx(5.0)


def test_gnss_local_centimetres_converted(tmp_path: Path) -> None:
    log = tmp_path / "gps.csv"
    log.write_text("Time,X,Y,Z\n0,150,-25,10\n")
    cfg = write_config(tmp_path, {"sensors": {"gps": {
        "kind": "gnss", "file": "gps.csv", "units": {"position": "cm"},
        "columns": {"t": "Time", "x": "X", "y": "Y", "z": "Z"}}}})
    [gps] = csvio.read(log, cfg)
    np.testing.assert_allclose(gps.values("x", "y", "z")[0], [1.5, -0.25, 0.1])


def test_gnss_lat_lon_alt_with_and_without_config(tmp_path: Path) -> None:
    log = tmp_path / "fix.csv"
    log.write_text("t,lat,lon,alt\n1700000000.0,42.376,-71.147,10.5\n"
                   "1700000000.4,42.37601,-71.14701,10.6\n")
    [no_cfg] = csvio.read(log, None)
    assert no_cfg.kind == SensorKind.GNSS and no_cfg.name == "fix"
    cfg = write_config(tmp_path, {"sensors": {"gps": {"kind": "gnss", "file": "fix.csv"}}})
    [with_cfg] = csvio.read(log, cfg)
    for gps in (no_cfg, with_cfg):
        np.testing.assert_allclose(gps.values("lat", "lon", "alt")[1], [42.37601, -71.14701, 10.6])
        assert gps.t_ns[0] == 1_700_000_000_000_000_000
        assert gps.t_ns[1] - gps.t_ns[0] == pytest.approx(400_000_000, abs=1000)


def test_stream_named_file_from_simulator_reads_without_config(tmp_path: Path) -> None:
    log = tmp_path / "drive.csv"
    t0 = 1_700_000_000_123_456_789
    rows = [f"{t0 + i * 10_000_000},{i},0,0,0,0,9.8,20,1,-40" for i in range(4)]
    log.write_text("t_ns,gyro_x,gyro_y,gyro_z,accel_x,accel_y,accel_z,mag_x,mag_y,mag_z\n"
                   + "\n".join(rows) + "\n")
    sensors = {s.kind: s for s in csvio.read(log, None)}
    assert set(sensors) == {SensorKind.IMU, SensorKind.MAGNETOMETER}
    imu = sensors[SensorKind.IMU]
    assert imu.t_ns.tolist() == [t0 + i * 10_000_000 for i in range(4)]  # every ns digit kept
    assert imu.values("gyro_x")[:, 0].tolist() == [0, 1, 2, 3]
    assert sensors[SensorKind.MAGNETOMETER].values("mag_z")[0, 0] == -40


def test_nanosecond_column_with_gap_stays_exact(tmp_path: Path) -> None:
    log = tmp_path / "odo.csv"
    t0 = 1_700_000_000_123_456_789
    log.write_text(f"stamp,v,steer\n{t0},1.0,0.1\n,2.0,0.2\n{t0 + 1},3.0,0.3\n")
    cfg = write_config(tmp_path, {"sensors": {"car": {
        "kind": "ackermann", "file": "odo.csv", "units": {"t": "ns", "steer": "deg"},
        "columns": {"t": "stamp", "speed": "v", "steer": "steer"}}}})
    [car] = csvio.read(log, cfg)
    assert car.t_ns.tolist() == [t0, t0 + 1]
    assert car.drops.nonfinite == 1
    np.testing.assert_allclose(car.values("steer")[:, 0], [0.1 * DEG, 0.3 * DEG])
    np.testing.assert_allclose(car.values("speed")[:, 0], [1.0, 3.0])  # raw speed kept


@pytest.mark.parametrize(("unit", "scale"), [("ms", 1_000_000), ("us", 1_000), ("s", 10**9)])
def test_time_units(tmp_path: Path, unit: str, scale: int) -> None:
    log = tmp_path / "w.csv"
    log.write_text("time,l,r\n5,1,1\n7,2,2\n")
    cfg = write_config(tmp_path, {"sensors": {"w": {
        "kind": "diff_drive", "file": "w.csv", "units": {"t": unit, "wheel": "rpm"},
        "columns": {"t": "time", "wheel_left": "l", "wheel_right": "r"}}}})
    [w] = csvio.read(log, cfg)
    assert w.t_ns.tolist() == [5 * scale, 7 * scale]
    assert w.values("wheel_left")[1, 0] == pytest.approx(2 * 2 * math.pi / 60)


def test_nonfinite_rows_dropped_and_disorder_counted(tmp_path: Path) -> None:
    log = tmp_path / "fix.csv"
    log.write_text("t,lat,lon,alt\n0.0,45,9,100\n0.4,nan,9,100\n0.2,45,inf,100\n"
                   "0.6,45,9,\n0.8,45,9,100\n0.8,45,9,101\n0.7,45,9,102\n")
    [gps] = csvio.read(log, None)
    assert gps.drops.read == 7
    assert gps.drops.nonfinite == 3
    assert gps.drops.out_of_order == 1 and gps.drops.duplicate_stamps == 1
    assert np.all(np.diff(gps.t_ns) >= 0)
    assert gps.values("alt")[:, 0].tolist() == [100, 102, 100, 101]  # stable sort
    assert any("dropped 3 of 7" in w for w in gps.warnings)


def test_semicolon_with_decimal_comma_and_comments(tmp_path: Path) -> None:
    log = tmp_path / "car.csv"
    log.write_text("# exported by the PLC\n# speed in counts\nzeit;speed;lenkung\n"
                   "0,5;100;-12,5\n1,0;200;12,5\n")
    cfg = write_config(tmp_path, {"sensors": {"car": {
        "kind": "ackermann", "file": "car.csv",
        "columns": {"t": "zeit", "speed": "speed", "steer": "lenkung"}}}})
    [car] = csvio.read(log, cfg)
    assert car.t_ns.tolist() == [500_000_000, 1_000_000_000]
    assert car.values("steer")[:, 0].tolist() == [-12.5, 12.5]


def test_tab_separated_names_with_spaces(tmp_path: Path) -> None:
    log = tmp_path / "w.tsv"
    log.write_text("time s\tleft wheel\tright wheel\n0\t1\t2\n0.1\t3\t4\n")
    cfg = write_config(tmp_path, {"sensors": {"w": {
        "kind": "diff_drive", "file": "w.tsv",
        "columns": {"t": "time s", "wheel_left": "left wheel", "wheel_right": "right wheel"}}}})
    [w] = csvio.read(log, cfg)
    assert w.values("wheel_left", "wheel_right").tolist() == [[1, 2], [3, 4]]


def test_header_unit_used_when_config_names_none_and_warned_when_it_disagrees(
        tmp_path: Path) -> None:
    log = tmp_path / "g.csv"
    log.write_text("t (ms),gx (deg/s),gy (deg/s),gz (deg/s),ax,ay,az\n10,90,0,0,0,0,9.8\n")
    cols = {"t": "t (ms)", "gyro_x": "gx (deg/s)", "gyro_y": "gy (deg/s)",
            "gyro_z": "gz (deg/s)", "accel_x": "ax", "accel_y": "ay", "accel_z": "az"}
    cfg = write_config(tmp_path, {"sensors": {"imu": {"kind": "imu", "file": "g.csv",
                                                      "columns": cols}}})
    [imu] = csvio.read(log, cfg)
    assert imu.t_ns[0] == 10_000_000
    assert imu.values("gyro_x")[0, 0] == pytest.approx(math.pi / 2)
    cfg = write_config(tmp_path, {"sensors": {"imu": {"kind": "imu", "file": "g.csv",
                                                      "columns": cols,
                                                      "units": {"gyro": "rad/s"}}}})
    [imu] = csvio.read(log, cfg)
    assert imu.values("gyro_x")[0, 0] == pytest.approx(90.0)
    assert any("header says deg/s but units.gyro is rad/s" in w for w in imu.warnings)


def test_dispatcher_reads_txt_and_merges_two_files(tmp_path: Path) -> None:
    a, b = tmp_path / "a.txt", tmp_path / "b.txt"
    a.write_text("t lat lon alt\n0 45 9 100\n2 45 9 100\n")
    b.write_text("t lat lon alt\n1 45 9 100\n")
    cfg = write_config(tmp_path, {"sensors": {
        "gps": {"kind": "gnss", "file": "a.txt"}, "gps2": {"kind": "gnss", "file": "b.txt"}}})
    stream = load_stream([a, b], cfg)
    assert stream.n_messages == 3 and set(stream) == {"gps", "gps2"}


# --- errors: one line, naming the file and what to do -------------------------------------------


def one_line(err: pytest.ExceptionInfo[BaseException]) -> str:
    msg = str(err.value)
    assert "\n" not in msg
    return msg


def test_missing_and_empty_files(tmp_path: Path) -> None:
    with pytest.raises(LogReadError, match="no such file") as err:
        csvio.read(tmp_path / "nope.csv", None)
    assert "nope.csv" in one_line(err)
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    with pytest.raises(LogReadError, match="empty"):
        csvio.read(empty, None)
    header_only = tmp_path / "h.csv"
    header_only.write_text("t,lat,lon,alt\n")
    with pytest.raises(LogReadError, match="no data rows"):
        csvio.read(header_only, None)
    comments = tmp_path / "c.csv"
    comments.write_text("# nothing\n\n")
    with pytest.raises(LogReadError, match="no header line"):
        csvio.read(comments, None)


def test_mapped_column_not_in_header(tmp_path: Path) -> None:
    log = tmp_path / "imu_mag_handheld.csv"
    log.write_text(HANDHELD_HEADER.replace("Gyroscope Y", "Gyro Y") + "\n" + "0," * 9 + "0\n")
    with pytest.raises(LogReadError) as err:
        csvio.read(log, handheld_config(tmp_path))
    msg = one_line(err)
    assert "'Gyroscope Y (deg/s)'" in msg and "sensors.imu.columns.gyro_y" in msg
    assert "closest: 'Gyro Y (deg/s)'" in msg
    assert "'Magnetometer Z (uT)'" in msg  # the header is listed
    assert str(log) in msg and "config.yaml" in msg


def test_non_numeric_value_names_column_and_row(tmp_path: Path) -> None:
    log = tmp_path / "fix.csv"
    log.write_text("t,lat,lon,alt\n0,45,9,100\n1,45,9,100\n2,45,n/a?,100\n")
    with pytest.raises(LogReadError) as err:
        csvio.read(log, None)
    msg = one_line(err)
    assert "column 'lon'" in msg and "data row 3" in msg and "line 4" in msg
    assert "'n/a?' is not a number" in msg
    log.write_text("t,lat,lon,alt\n2024-01-01 10:00:00,45,9,100\n")
    with pytest.raises(LogReadError, match=r"column 't'.*time must be numbers"):
        csvio.read(log, None)


def test_file_not_named_in_config(tmp_path: Path) -> None:
    log = tmp_path / "other.csv"
    log.write_text("t,lat,lon,alt\n0,45,9,100\n")
    with pytest.raises(LogReadError) as err:
        csvio.read(log, handheld_config(tmp_path))
    msg = one_line(err)
    assert "no sensor" in msg and "'other.csv'" in msg
    assert "'imu_mag_handheld.csv' (imu)" in msg


def test_arbitrary_header_without_config_says_a_config_is_needed(tmp_path: Path) -> None:
    log = tmp_path / "imu_mag_handheld.csv"
    log.write_text(HANDHELD_HEADER + "\n" + "0," * 9 + "0\n")
    with pytest.raises(LogReadError) as err:
        load_stream([log], None)
    msg = one_line(err)
    assert "without a config" in msg and "--config" in msg and "Time (s)" in msg


def test_config_without_columns_and_unrecognised_header(tmp_path: Path) -> None:
    log = tmp_path / "x.csv"
    log.write_text("foo,bar,baz\n1,2,3\n")
    cfg = write_config(tmp_path, {"sensors": {"imu": {"kind": "imu", "file": "x.csv"}}})
    with pytest.raises(LogReadError, match=r"no columns: mapping.*sensors\.imu\.columns"):
        csvio.read(log, cfg)


def test_deg_position_unit_with_local_xyz_is_a_config_error(tmp_path: Path) -> None:
    log = tmp_path / "gps.csv"
    log.write_text("Time,X,Y,Z\n0,1,2,3\n")
    cfg = write_config(tmp_path, {"sensors": {"gps": {
        "kind": "gnss", "file": "gps.csv", "units": {"position": "deg"},
        "columns": {"t": "Time", "x": "X", "y": "Y", "z": "Z"}}}})
    with pytest.raises(ConfigError, match=r"sensors\.gps\.units\.position"):
        csvio.read(log, cfg)


def test_header_and_rows_of_different_width_in_whitespace_file(tmp_path: Path) -> None:
    log = tmp_path / "imu.txt"
    log.write_text("Time (s) gyro_x gyro_y gyro_z accel_x accel_y accel_z\n0 1 2 3 4 5 6\n")
    with pytest.raises(LogReadError) as err:
        csvio.read(log, None)
    assert "names 8 columns but the first data row has 7" in one_line(err)


def test_csv_written_by_roamcal_reads_back_exactly(tmp_path: Path) -> None:
    import pandas as pd

    from roamcal.io.writer import write_csv_dir
    from roamcal.stream import MeasurementStream, SensorData, Source

    rng = np.random.default_rng(1)
    t0 = 1_700_000_000_000_000_007
    n = 500
    t = t0 + np.arange(n, dtype=np.int64) * 10_000_001
    stream = MeasurementStream()
    imu_cols = ["gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z", "var_gyro_x"]
    stream.add(SensorData("imu", SensorKind.IMU, pd.DataFrame(
        {"t_ns": t, **{c: np.abs(rng.standard_normal(n)) if c.startswith("var_")  # variances > 0
                       else rng.standard_normal(n) for c in imu_cols}}), Source("x.mcap", "/imu")))
    stream.add(SensorData("mag", SensorKind.MAGNETOMETER, pd.DataFrame(
        {"t_ns": t[::2], **{c: rng.standard_normal(n // 2) * 4e-5
                           for c in ("mag_x", "mag_y", "mag_z")}}),
        Source("x.mcap", "/mag"), units={"mag": "T"}))
    stream.add(SensorData("gnss", SensorKind.GNSS, pd.DataFrame(
        {"t_ns": t[::20], "lat": 45 + rng.random(n // 20) * 1e-4,
         "lon": 9 + rng.random(n // 20) * 1e-4, "alt": 100 + rng.random(n // 20)}),
        Source("x.mcap", "/fix")))
    base = {"sensors": {name: {"kind": d.kind.value, "topic": f"/{name}"}
                        for name, d in stream.items()}}
    folder = write_csv_dir(tmp_path / "log", stream, base_config=base)
    back = load_stream(sorted(folder.glob("*.csv")), load_config(folder / "config.yaml"))
    assert set(back) == set(stream)
    for name, data in stream.items():
        pd.testing.assert_frame_equal(back[name].table, data.table, check_exact=True)
        assert back[name].units == data.units


@pytest.mark.parametrize(("header", "row", "kinds"), [
    ("t x y z qw qx qy qz", "0 1 2 3 1 0 0 0", {SensorKind.POSE}),
    ("t,x,y,z", "0,1,2,3", {SensorKind.GNSS}),
    ("t,vx,vy,vz,wx,wy,wz,x,y,z,qw,qx,qy,qz", "0,1,0,0,0,0,0.1,5,6,7,1,0,0,0",
     {SensorKind.ODOMETRY}),
    ("t_ns,speed,steer,wheel_left,wheel_right", "0,1,2,3,4",
     {SensorKind.ACKERMANN, SensorKind.DIFF_DRIVE}),
])
def test_kind_inferred_from_stream_names(tmp_path: Path, header: str, row: str,
                                         kinds: set[SensorKind]) -> None:
    log = tmp_path / "log.csv"
    log.write_text(f"{header}\n{row}\n")
    found = csvio.read(log, None)
    assert {d.kind for d in found} == kinds
    if len(kinds) == 1:
        assert found[0].name == "log"
        assert found[0].table.shape[1] == len(header.replace(",", " ").split())


def test_byte_order_mark_and_windows_line_ends(tmp_path: Path) -> None:
    log = tmp_path / "fix.csv"
    log.write_bytes(b"\xef\xbb\xbft,lat,lon,alt\r\n0,45,9,100\r\n1,45,9,101\r\n")
    [gps] = csvio.read(log, None)
    assert gps.values("alt")[:, 0].tolist() == [100, 101]


def test_time_in_nanoseconds_read_as_seconds_is_caught(tmp_path: Path) -> None:
    log = tmp_path / "rostopic.csv"
    log.write_text("%time,lat,lon,alt\n1700000000123456789,45,9,100\n")
    cfg = write_config(tmp_path, {"sensors": {"gps": {
        "kind": "gnss", "file": log.name,
        "columns": {"t": "%time", "lat": "lat", "lon": "lon", "alt": "alt"}}}})
    with pytest.raises(LogReadError, match=r"beyond the year 2096.*sensors\.gps\.units\.t"):
        csvio.read(log, cfg)


def test_comment_lines_inside_the_data_are_skipped(tmp_path: Path) -> None:
    log = tmp_path / "fix.csv"
    log.write_text("t,lat,lon,alt\n0,45,9,100\n# paused logging\n1,45,9,101  # resumed\n")
    [gps] = csvio.read(log, None)
    assert gps.values("alt")[:, 0].tolist() == [100, 101] and gps.drops.nonfinite == 0
