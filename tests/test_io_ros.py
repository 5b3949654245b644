"""MCAP, ROS 1 bag and ROS 2 bag importers: values, stamps, drops, formats agree, bad input."""

from __future__ import annotations

import math
from pathlib import Path

import logfactory as lf
import numpy as np
import pandas as pd
import pytest
from cliutil import run_cli

from roamcal.config import parse_config
from roamcal.errors import LogReadError
from roamcal.io import load_stream
from roamcal.stream import SensorKind

REAL = Path(__file__).resolve().parents[2] / "shared/data/real"

CONFIG = {
    "sensors": {
        "imu": {"kind": "imu", "topic": "/imu/data"},
        "gps": {"kind": "gnss", "topic": "/gnss/fix"},
        "mag": {"kind": "magnetometer", "topic": "/imu/mag", "units": {"mag": "uT"}},
        "wheels": {"kind": "ackermann", "topic": "/wheels",
                   "fields": {"speed": "speed", "steer": "steer"}, "units": {"steer": "deg"}},
        "dd": {"kind": "diff_drive", "topic": "/joints",
               "fields": {"wheel_left": "velocity[0]", "wheel_right": "velocity[1]"}},
    }
}


def config(**changes: dict) -> object:
    """Return the test config with some sensors' entries changed."""
    doc = {"sensors": {k: dict(v) for k, v in CONFIG["sensors"].items()}}
    for name, entry in changes.items():
        doc["sensors"][name] = {**doc["sensors"].get(name, {}), **entry}
    return parse_config(doc)


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The test log written once in every format."""
    root = tmp_path_factory.mktemp("logs")
    return {fmt: lf.write(root / f"drive_{fmt}{lf.suffix(fmt)}", fmt) for fmt in lf.FORMATS}


# --- values -----------------------------------------------------------------------------------


@pytest.mark.parametrize("fmt", lf.FORMATS)
def test_imu_values_stamps_and_drops(logs: dict[str, Path], fmt: str) -> None:
    imu = load_stream([logs[fmt]], config())["imu"]
    kept = [i for i in range(50) if i != 7]  # sample 7 has a NaN gyro
    stamps = {i: lf.imu_stamp(i) or (lf.T0 + i * 10_000_000 + lf.LOG_DELAY_NS) for i in kept}
    order = sorted(kept, key=lambda i: stamps[i])
    assert imu.t_ns.tolist() == [stamps[i] for i in order]
    want = np.array([lf.imu_values(i) for i in order])
    got = imu.values("gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z")
    np.testing.assert_array_equal(got, want)
    assert imu.drops.read == 50
    assert imu.drops.nonfinite == 1
    assert imu.drops.log_time_used == 1  # the zero header stamp
    assert imu.drops.out_of_order == 1  # samples 20 and 21 swapped
    assert not imu.has("qw")  # orientation_covariance[0] == -1: no orientation
    np.testing.assert_allclose(imu.values("var_gyro_x", "var_gyro_y", "var_gyro_z")[0],
                               [1e-4, 2e-4, 3e-4])


@pytest.mark.parametrize("fmt", lf.FORMATS)
def test_gnss_mag_and_custom_types(logs: dict[str, Path], fmt: str) -> None:
    s = load_stream([logs[fmt]], config())
    gps = s["gps"]
    kept = [i for i in range(10) if i != 3]  # fix 3 is NO_FIX
    np.testing.assert_array_equal(gps.values("lat", "lon", "alt"),
                                  [lf.fix_values(i) for i in kept])
    assert gps.drops.no_fix == 1
    assert gps.drops.default_covariance == 1  # fix 5: COVARIANCE_TYPE_UNKNOWN
    var = gps.values("var_e", "var_n", "var_u")
    assert np.isnan(var[kept.index(5)]).all()
    np.testing.assert_allclose(var[0], [0.09, 0.09, 0.25])

    mag = s["mag"]  # MagneticField is tesla; the config asks for uT
    assert mag.units == {"mag": "uT"}
    np.testing.assert_allclose(mag.values("mag_x", "mag_y", "mag_z"),
                               np.array([lf.mag_values(i) for i in range(20)]) * 1e6, rtol=1e-12)
    assert not mag.has("var_mag_x") and mag.drops.default_covariance == 20
    assert any("default noise" in w for w in mag.warnings)

    wheels = s["wheels"]  # custom quadrivio/msg/QuadOdometry, steer in degrees
    assert wheels.kind == SensorKind.ACKERMANN
    raw = np.array([lf.quad_values(i) for i in range(20)])
    np.testing.assert_allclose(wheels.values("speed", "steer"),
                               np.column_stack([raw[:, 0], np.radians(raw[:, 1])]))

    dd = s["dd"]  # JointState (string[] names of varying length), indexed fields
    np.testing.assert_allclose(dd.values("wheel_left", "wheel_right"),
                               [[1.5 + 0.01 * i, 1.6 + 0.01 * i] for i in range(20)])


@pytest.mark.parametrize("fmt", ["mcap", "ros1-bz2", "ros2-sqlite3"])
def test_no_config_maps_topics_by_type(logs: dict[str, Path], fmt: str) -> None:
    s = load_stream([logs[fmt]])
    assert {n: d.kind for n, d in s.items()} == {
        "imu_data": SensorKind.IMU, "gnss_fix": SensorKind.GNSS,
        "imu_mag": SensorKind.MAGNETOMETER}
    assert s["imu_mag"].units == {"mag": "T"}
    np.testing.assert_allclose(s["imu_mag"].values("mag_x")[:, 0],
                               [lf.mag_values(i)[0] for i in range(20)])
    assert s["imu_data"].source.msgtype == "sensor_msgs/msg/Imu"


def test_stamp_log_uses_log_time(logs: dict[str, Path]) -> None:
    imu = load_stream([logs["mcap"]], config(imu={"stamp": "log"}))["imu"]
    want = [lf.T0 + i * 10_000_000 + lf.LOG_DELAY_NS for i in range(50) if i != 7]
    assert imu.t_ns.tolist() == want
    assert imu.drops.log_time_used == 50 and imu.drops.out_of_order == 0


def test_formats_give_identical_streams(logs: dict[str, Path]) -> None:
    ref = load_stream([logs["mcap"]], config())
    for fmt in lf.FORMATS[1:]:
        other = load_stream([logs[fmt]], config())
        assert list(other) == list(ref)
        for name in ref:
            pd.testing.assert_frame_equal(other[name].table, ref[name].table, check_exact=True)
            assert other[name].drops == ref[name].drops, (fmt, name)


def test_several_logs_merge(tmp_path: Path) -> None:
    imu_log = lf.write(tmp_path / "imu.mcap", "mcap", lf.SPECS[:1])
    gps_log = lf.write(tmp_path / "gps.bag", "ros1", lf.SPECS[1:2])
    s = load_stream([imu_log, gps_log], parse_config(
        {"sensors": {k: CONFIG["sensors"][k] for k in ("imu", "gps")}}))
    assert len(s["imu"]) == 49 and len(s["gps"]) == 9
    assert s["gps"].source.file == str(gps_log)


def test_same_simulated_log_in_every_format_gives_the_same_stream(tmp_path: Path) -> None:
    sim = pytest.importorskip("roamcal.sim")
    cfg_path = None
    for fmt in ("mcap", "ros1", "ros2"):
        sim.simulate_to_dir(tmp_path / fmt, sim.SimOptions(duration_s=20.0, seed=3,
                                                           diff_drive=True), formats=(fmt,))
        cfg_path = tmp_path / fmt / "config.yaml"
    from roamcal.config import load_config

    cfg = load_config(cfg_path)
    streams = {}
    for fmt in ("mcap", "ros1", "ros2"):
        logs = [p for p in (tmp_path / fmt).iterdir()
                if p.suffix in (".mcap", ".bag") or (p.is_dir() and (p / "metadata.yaml").exists())]
        assert len(logs) == 1, logs
        streams[fmt] = load_stream(logs, cfg)
    ref = streams["mcap"]
    assert {SensorKind.IMU, SensorKind.GNSS, SensorKind.MAGNETOMETER} <= {
        d.kind for d in ref.values()}
    for fmt in ("ros1", "ros2"):
        assert list(streams[fmt]) == list(ref)
        for name in ref:
            pd.testing.assert_frame_equal(streams[fmt][name].table, ref[name].table,
                                          check_exact=True)


# --- real logs --------------------------------------------------------------------------------


def real(name: str) -> Path:
    path = REAL / name
    if not path.exists():
        pytest.skip(f"{path} not present")
    return path


def first_message(path: Path, topic: str) -> object:
    """Deserialize a topic's first message with rosbags (an independent reference)."""
    from rosbags.highlevel import AnyReader

    with AnyReader([path]) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        for conn, _, raw in reader.messages(conns):
            return reader.deserialize(raw, conn.msgtype)
    raise AssertionError(topic)


def test_husky_ros1_bz2_bag() -> None:
    path = real("husky_gps_imu_odom.bag")
    s = load_stream([path])
    imu, odom, fix = s["imu_data"], s["husky_velocity_controller_odom"], s["fix"]
    assert (imu.kind, odom.kind, fix.kind) == (SensorKind.IMU, SensorKind.ODOMETRY,
                                                SensorKind.GNSS)
    for data, rate in ((imu, 30.0), (odom, 10.0), (fix, 2.5)):
        assert data.rate_hz == pytest.approx(rate, rel=0.02)
        assert data.span_s == pytest.approx(395, abs=2)
        assert data.drops.nonfinite == 0
    assert len(imu) == 11865 and len(odom) == 3952 and len(fix) == 989
    msg = first_message(path, "/fix")
    assert fix.values("lat", "lon", "alt")[0].tolist() == [msg.latitude, msg.longitude,
                                                            msg.altitude]
    assert fix.values("var_e")[0, 0] == msg.position_covariance[0]
    m = first_message(path, "/imu/data")
    assert imu.values("accel_y")[0, 0] == m.linear_acceleration.y
    assert imu.t_ns[0] == m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
    # at rest the accelerometer reads gravity on its own y axis
    assert np.median(imu.values("accel_y")) == pytest.approx(9.8, abs=0.4)


def test_turtlebot_ros2_mcap() -> None:
    path = real("turtlebot_odom_ros2.mcap")
    s = load_stream([path])
    assert set(s) == {"odom", "amcl_pose"}  # /tf is not a sensor
    odom, amcl = s["odom"], s["amcl_pose"]
    assert odom.kind == SensorKind.ODOMETRY and amcl.kind == SensorKind.POSE
    assert len(odom) == 2639 and len(amcl) == 135
    assert odom.rate_hz == pytest.approx(27, rel=0.05)
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with path.open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        first = next(iter(reader.iter_decoded_messages(topics=["/amcl_pose"]))).decoded_message
    p = first.pose.pose
    np.testing.assert_array_equal(amcl.values("x", "y", "qw", "qz")[0],
                                  [p.position.x, p.position.y, p.orientation.w, p.orientation.z])
    assert amcl.values("var_x")[0, 0] == first.pose.covariance[0]
    assert odom.drops.default_covariance == len(odom)  # its covariances are all zero


def test_phidgets_nan_magnetometer() -> None:
    path = real("phidgets_imu_mag_nan.bag")
    s = load_stream([path])
    imu, mag = s["imu_data_raw"], s["imu_mag"]
    assert len(imu) == 13964 and imu.rate_hz == pytest.approx(248, rel=0.01)
    assert mag.drops.read == 13964
    assert mag.drops.nonfinite == pytest.approx(13964 / 2, rel=0.05)
    assert len(mag) == mag.drops.read - mag.drops.nonfinite
    assert np.isfinite(mag.values("mag_x", "mag_y", "mag_z")).all()
    assert mag.units == {"mag": "T"}
    norm = np.linalg.norm(mag.values("mag_x", "mag_y", "mag_z"), axis=1)
    assert 1e-5 < np.median(norm) < 1e-4  # the Earth's field, in tesla
    # mounted upside down: gravity reads negative on z
    assert np.median(imu.values("accel_z")) == pytest.approx(-9.8, abs=0.3)


# --- bad input --------------------------------------------------------------------------------


def _bytes(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


@pytest.mark.parametrize("name,data,message", [
    ("noise.mcap", bytes(range(256)) * 8, "not an MCAP file"),
    ("notes.bag", b"these are my notes\n", "not a ROS 1 bag"),
    ("empty.mcap", b"", "the file is empty"),
    ("empty.bag", b"", "the file is empty"),
    ("data.xyz", b"\x00\x01binary", "not a log roamcal reads"),
])
def test_not_a_log_or_empty(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                            capsys: pytest.CaptureFixture[str], name: str, data: bytes,
                            message: str) -> None:
    path = _bytes(tmp_path / name, data)
    code, _, err = run_cli(monkeypatch, capsys, "inspect", path)
    assert code == 2
    assert message in err and name in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1


def _corrupt(src: Path, dst: Path, at: float) -> Path:
    data = bytearray(src.read_bytes())
    start = int(len(data) * at)
    for i in range(start, start + 64):
        data[i] ^= 0x5A
    return _bytes(dst, bytes(data))


@pytest.mark.parametrize("fmt", ["mcap", "mcap-none", "ros1-bz2", "ros1-lz4"])
def test_corrupt_chunk(logs: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                       capsys: pytest.CaptureFixture[str], fmt: str) -> None:
    bad = _corrupt(logs[fmt], tmp_path / f"bad{lf.suffix(fmt)}", 0.4)
    with pytest.raises(LogReadError, match=r"corrupt|Invalid data|decompress"):
        load_stream([bad], config())
    code, _, err = run_cli(monkeypatch, capsys, "inspect", bad, "-c", _cfg_file(tmp_path))
    assert code == 2 and bad.name in err and "Traceback" not in err


def _cfg_file(tmp_path: Path, **changes: dict) -> Path:
    import yaml

    doc = {"sensors": {k: dict(v) for k, v in CONFIG["sensors"].items()}}
    for name, entry in changes.items():
        doc["sensors"][name] = {**doc["sensors"].get(name, {}), **entry}
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


@pytest.mark.parametrize("fmt", ["mcap", "mcap-none", "mcap-unchunked"])
def test_truncated_mcap_imports_what_precedes(logs: dict[str, Path], tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch,
                                              capsys: pytest.CaptureFixture[str],
                                              fmt: str) -> None:
    data = logs[fmt].read_bytes()
    cut = _bytes(tmp_path / "cut.mcap", data[: int(len(data) * 0.6)])
    s = load_stream([cut])
    full = load_stream([logs[fmt]])
    assert 0 < len(s["imu_data"]) < len(full["imu_data"])
    pd.testing.assert_frame_equal(s["imu_data"].table,
                                  full["imu_data"].table.iloc[:len(s["imu_data"])])
    warning = " ".join(w for d in s.values() for w in d.warnings)
    assert "ends early" in warning and "cut.mcap" in warning and "byte" in warning
    code, out, err = run_cli(monkeypatch, capsys, "inspect", cut)
    assert code == 0 and "ends early" in err and "/imu/data" in out


@pytest.mark.parametrize("fmt", ["ros1", "ros1-bz2"])
def test_truncated_ros1_bag_imports_what_precedes(logs: dict[str, Path], tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch,
                                                  capsys: pytest.CaptureFixture[str],
                                                  fmt: str) -> None:
    data = logs[fmt].read_bytes()
    cut = _bytes(tmp_path / "cut.bag", data[: int(len(data) * 0.6)])
    s = load_stream([cut])
    full = load_stream([logs[fmt]])
    n = len(s["imu_data"])
    assert 0 < n < len(full["imu_data"])
    pd.testing.assert_frame_equal(s["imu_data"].table, full["imu_data"].table.iloc[:n])
    warning = " ".join(w for d in s.values() for w in d.warnings)
    assert "index is missing or damaged" in warning and "cut.bag" in warning
    assert "byte" in warning and "recovered" in warning
    code, out, err = run_cli(monkeypatch, capsys, "inspect", cut)
    assert code == 0 and "recovered" in err and "/imu/data" in out


def test_bag_cut_inside_its_only_chunk(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    full = lf.write(tmp_path / "one.bag", "ros1-bz2", lf.SPECS[1:2])  # one small chunk
    data = full.read_bytes()
    cut = _bytes(tmp_path / "cut.bag", data[: int(len(data) * 0.6)])
    code, _, err = run_cli(monkeypatch, capsys, "inspect", cut)
    assert code == 2 and "cut.bag" in err and "no messages could be recovered" in err
    assert "Traceback" not in err


def test_real_husky_bag_cut_short(tmp_path: Path) -> None:
    path = real("husky_gps_imu_odom.bag")
    cut = _bytes(tmp_path / "husky_cut.bag", path.read_bytes()[:900_000])
    s = load_stream([cut])
    full = load_stream([path])
    for name in full:
        n = len(s[name])
        assert 0.4 * len(full[name]) < n < len(full[name])
        pd.testing.assert_frame_equal(s[name].table, full[name].table.iloc[:n])


def test_configured_topic_not_in_log(logs: dict[str, Path], tmp_path: Path,
                                     monkeypatch: pytest.MonkeyPatch,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    cfg = _cfg_file(tmp_path, gps={"topic": "/gps/fix_typo"})
    code, _, err = run_cli(monkeypatch, capsys, "inspect", logs["ros1"], "-c", cfg)
    assert code == 2
    assert "/gps/fix_typo" in err and "gps" in err and logs["ros1"].name in err


@pytest.mark.parametrize("msgtype,message", [
    ("sensor_msgs/msg/Imu", "carries sensor_msgs/msg/NavSatFix"),
    ("acme_msgs/msg/Nothing", "neither defined in the log nor a standard"),
])
def test_configured_msgtype_wrong_or_unknown(logs: dict[str, Path], tmp_path: Path,
                                             monkeypatch: pytest.MonkeyPatch,
                                             capsys: pytest.CaptureFixture[str], msgtype: str,
                                             message: str) -> None:
    cfg = _cfg_file(tmp_path, gps={"msgtype": msgtype})
    code, _, err = run_cli(monkeypatch, capsys, "inspect", logs["mcap"], "-c", cfg)
    assert code == 2
    assert message in err and "/gnss/fix" in err and "sensors.gps.msgtype" in err


def test_custom_type_without_fields_or_with_a_wrong_field(logs: dict[str, Path]) -> None:
    with pytest.raises(LogReadError, match=r"no built-in reading of quadrivio/msg/QuadOdometry"):
        load_stream([logs["mcap"]], config(wheels={"fields": {}}))
    with pytest.raises(LogReadError, match=r"fields.steer: .* no numeric field 'steering'"):
        load_stream([logs["ros1"]], config(wheels={"fields": {"speed": "speed",
                                                              "steer": "steering"}}))


def test_kind_a_type_cannot_feed(logs: dict[str, Path]) -> None:
    with pytest.raises(LogReadError, match=r"\[/gnss/fix\].*as kind imu"):
        load_stream([logs["ros2-sqlite3"]], config(gps={"kind": "imu"}))


def test_nan_everywhere_drops_all(tmp_path: Path) -> None:
    def nan_imu(ts: object, i: int, ros1: bool) -> tuple[int, object]:
        log, msg = lf.SPECS[0].build(ts, i, ros1)
        msg.linear_acceleration.x = math.inf
        return log, msg

    path = lf.write(tmp_path / "nan.mcap", "mcap",
                    (lf.Spec("/imu/data", "sensor_msgs/msg/Imu", 10, nan_imu),))
    imu = load_stream([path])["imu_data"]
    assert len(imu) == 0 and imu.drops.nonfinite == 10


# --- every standard message type ---------------------------------------------------------------


def _stamped(msgtype: str, make: object) -> lf.Spec:
    """A 10-message topic of a standard type built by make(ts, i, header)."""
    def build(ts: object, i: int, ros1: bool) -> tuple[int, object]:
        t = lf.T0 + i * 100_000_000
        return t + lf.LOG_DELAY_NS, make(ts, i, lf.header(ts, t, "f" * (i % 3), ros1))

    return lf.Spec("/" + msgtype.rsplit("/", 1)[-1].lower(), msgtype, 10, build)


def _v(ts: object, i: int, k: float) -> object:
    return ts.types["geometry_msgs/msg/Vector3"](k * i, k + i, -k)


def _pose(ts: object, i: int) -> object:
    t = ts.types
    return t["geometry_msgs/msg/Pose"](t["geometry_msgs/msg/Point"](1.0 * i, 2.0, 3.0),
                                       t["geometry_msgs/msg/Quaternion"](0.0, 0.0, 0.6, 0.8))


def _twist(ts: object, i: int) -> object:
    return ts.types["geometry_msgs/msg/Twist"](_v(ts, i, 0.5), _v(ts, i, 0.1))


COV6 = np.diag([0.1, 0.2, 0.3, 0.4, 0.5, 0.6]).ravel()

TYPES = {
    "nav_msgs/msg/Odometry": (SensorKind.ODOMETRY, lambda ts, i, h: ts.types[
        "nav_msgs/msg/Odometry"](h, "base" * (i % 2), ts.types[
            "geometry_msgs/msg/PoseWithCovariance"](_pose(ts, i), COV6), ts.types[
            "geometry_msgs/msg/TwistWithCovariance"](_twist(ts, i), COV6))),
    "geometry_msgs/msg/TwistStamped": (SensorKind.ODOMETRY, lambda ts, i, h: ts.types[
        "geometry_msgs/msg/TwistStamped"](h, _twist(ts, i))),
    "geometry_msgs/msg/TwistWithCovarianceStamped": (SensorKind.ODOMETRY, lambda ts, i, h:
        ts.types["geometry_msgs/msg/TwistWithCovarianceStamped"](h, ts.types[
            "geometry_msgs/msg/TwistWithCovariance"](_twist(ts, i), COV6))),
    "geometry_msgs/msg/PoseStamped": (SensorKind.POSE, lambda ts, i, h: ts.types[
        "geometry_msgs/msg/PoseStamped"](h, _pose(ts, i))),
    "geometry_msgs/msg/PoseWithCovarianceStamped": (SensorKind.POSE, lambda ts, i, h: ts.types[
        "geometry_msgs/msg/PoseWithCovarianceStamped"](h, ts.types[
            "geometry_msgs/msg/PoseWithCovariance"](_pose(ts, i), COV6))),
    "geometry_msgs/msg/Vector3Stamped": (SensorKind.MAGNETOMETER, lambda ts, i, h: ts.types[
        "geometry_msgs/msg/Vector3Stamped"](h, _v(ts, i, 2e-5))),
    "ackermann_msgs/msg/AckermannDriveStamped": (SensorKind.ACKERMANN, lambda ts, i, h:
        ts.types["ackermann_msgs/msg/AckermannDriveStamped"](h, ts.types[
            "ackermann_msgs/msg/AckermannDrive"](0.25 * i, 0.0, 1.5 + i, 0.0, 0.0))),
}

EXPECT = {
    SensorKind.ODOMETRY: lambda i: {"vx": 0.5 * i, "vy": 0.5 + i, "vz": -0.5, "wx": 0.1 * i,
                                    "wy": 0.1 + i, "wz": -0.1},
    SensorKind.POSE: lambda i: {"x": 1.0 * i, "y": 2.0, "z": 3.0, "qw": 0.8, "qz": 0.6},
    SensorKind.MAGNETOMETER: lambda i: {"mag_x": 2e-5 * i, "mag_y": 2e-5 + i, "mag_z": -2e-5},
    SensorKind.ACKERMANN: lambda i: {"speed": 1.5 + i, "steer": 0.25 * i},
}


@pytest.mark.parametrize("fmt", ["mcap", "mcap-ros1", "ros1", "ros2-sqlite3"])
@pytest.mark.parametrize("msgtype", sorted(TYPES))
def test_standard_types(tmp_path: Path, fmt: str, msgtype: str) -> None:
    kind, make = TYPES[msgtype]
    spec = _stamped(msgtype, make)
    path = lf.write(tmp_path / f"t{lf.suffix(fmt)}", fmt, (spec,))
    cfg = parse_config({"sensors": {"s": {"kind": kind.value, "topic": spec.topic}}})
    data = load_stream([path], cfg)["s"]
    assert len(data) == 10 and data.kind == kind
    assert data.t_ns.tolist() == [lf.T0 + i * 100_000_000 for i in range(10)]
    for i in range(10):
        for col, value in EXPECT[kind](i).items():
            assert data.values(col)[i, 0] == pytest.approx(value, rel=1e-6), (col, i)
    if "Covariance" in msgtype or msgtype == "nav_msgs/msg/Odometry":
        first = "var_vx" if kind == SensorKind.ODOMETRY else "var_x"
        assert data.values(first)[0, 0] == pytest.approx(0.1)
    if msgtype != "geometry_msgs/msg/Vector3Stamped":  # mapped by type without a config
        assert [d.kind for d in load_stream([path]).values()] == [kind]


def test_odometry_as_pose(tmp_path: Path) -> None:
    spec = _stamped("nav_msgs/msg/Odometry", TYPES["nav_msgs/msg/Odometry"][1])
    path = lf.write(tmp_path / "o.mcap", "mcap", (spec,))
    cfg = parse_config({"sensors": {"p": {"kind": "pose", "topic": spec.topic}}})
    pose = load_stream([path], cfg)["p"]
    np.testing.assert_allclose(pose.values("x", "var_yaw")[3], [3.0, 0.6])


@pytest.mark.parametrize("fmt", ["mcap", "ros1"])
def test_varying_frame_ids_in_one_block(tmp_path: Path, fmt: str) -> None:
    """NavSatFix with frame ids of 3 and 4 chars: equal lengths, shifted fields (CDR padding)."""
    def build(ts: object, i: int, ros1: bool) -> tuple[int, object]:
        log, msg = lf.SPECS[1].build(ts, i, ros1)
        msg.header.frame_id = "gpsx" if i % 2 else "gps"
        msg.status.status = 2 if i % 2 else 1
        return log, msg

    path = lf.write(tmp_path / f"f{lf.suffix(fmt)}", fmt,
                    (lf.Spec("/gnss/fix", "sensor_msgs/msg/NavSatFix", 10, build),))
    gps = load_stream([path])["gnss_fix"]
    np.testing.assert_array_equal(gps.values("lat", "lon", "alt"),
                                  [lf.fix_values(i) for i in range(10)])
    assert gps.values("status")[:, 0].tolist() == [2.0 if i % 2 else 1.0 for i in range(10)]


def test_ros2_mcap_storage_names_the_bag_folder(logs: dict[str, Path]) -> None:
    s = load_stream([logs["ros2-mcap"]])
    assert {d.source.file for d in s.values()} == {str(logs["ros2-mcap"])}


def test_non_ros_mcap_topic(tmp_path: Path) -> None:
    from mcap.writer import Writer

    path = tmp_path / "json.mcap"
    with path.open("wb") as fh:
        w = Writer(fh)
        w.start("", "test")
        sid = w.register_schema("Imu", "jsonschema", b"{}")
        cid = w.register_channel("/imu/data", "json", sid)
        w.add_message(cid, log_time=1, publish_time=1, data=b'{"x": 1}')
        w.finish()
    assert len(load_stream([path])) == 0  # nothing roamcal reads without a config
    with pytest.raises(LogReadError, match=r"\[/imu/data\]: messages are encoded as 'json'"):
        load_stream([path], config())


def test_mcap_cut_inside_its_first_chunk(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    full = lf.write(tmp_path / "one.mcap", "mcap-none", lf.SPECS[1:2])  # a single chunk
    cut = _bytes(tmp_path / "cut.mcap", full.read_bytes()[:600])
    code, _, err = run_cli(monkeypatch, capsys, "inspect", cut)
    assert code == 2 and "cut.mcap" in err and "no messages can be read" in err


@pytest.mark.parametrize("fmt", ["mcap", "ros1"])
def test_per_message_fallback_gives_the_same_stream(logs: dict[str, Path], fmt: str,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    from roamcal.io import cdr

    fast = load_stream([logs[fmt]], config())

    def refuse(*args: object, **kwargs: object) -> None:
        raise cdr.DecodeError("forced")

    monkeypatch.setattr(cdr, "decode_block", refuse)
    slow = load_stream([logs[fmt]], config())
    for name in fast:
        pd.testing.assert_frame_equal(slow[name].table, fast[name].table, check_exact=True)


def test_big_endian_cdr(tmp_path: Path) -> None:
    from mcap.writer import Writer

    ts = lf.store(False)
    path = tmp_path / "be.mcap"
    with path.open("wb") as fh:
        w = Writer(fh)
        w.start("ros2", "test")
        text = ts.generate_msgdef("sensor_msgs/msg/Imu", ros_version=2)[0]
        cid = w.register_channel("/imu/data", "cdr",
                                 w.register_schema("sensor_msgs/msg/Imu", "ros2msg", text.encode()))
        for i in range(12):
            log, msg = lf.SPECS[0].build(ts, i, False)
            w.add_message(cid, log_time=log, publish_time=log, data=bytes(
                ts.serialize_cdr(msg, "sensor_msgs/msg/Imu", little_endian=False)))
        w.finish()
    imu = load_stream([path])["imu_data"]
    want = np.array([lf.imu_values(i) for i in range(12) if i != 7])  # 7 is NaN
    got = imu.values("gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z")
    np.testing.assert_array_equal(got, want)
    assert imu.t_ns[0] == lf.T0 and imu.drops.log_time_used == 1


@pytest.mark.parametrize("ros1", [False, True])
def test_column_decoder_walks_nested_sequences_and_arrays(ros1: bool) -> None:
    """Fields after sequences of messages with strings, and inside fixed arrays of messages."""
    from rosbags.typesys import get_types_from_msg

    from roamcal.io import cdr

    ts = lf.store(ros1)
    ts.register(get_types_from_msg("string name\nfloat32 v\nint16[] codes\n", "foo/msg/Item"))
    ts.register(get_types_from_msg(
        "std_msgs/Header header\nfoo/Item[] items\nfloat64 after\nfoo/Item[2] pair\n"
        "uint8 flag\nfloat64[] tail\n", "foo/msg/Bag"))
    item, bag = ts.types["foo/msg/Item"], ts.types["foo/msg/Bag"]
    msgs = []
    for i in range(6):
        items = [item("x" * (i + k), 0.5 * k, np.arange(k, dtype=np.int16)) for k in range(i % 3)]
        pair = [item("p", 1.0 + i, np.zeros(0, np.int16)), item("qq" * i, 2.0 + i,
                                                                np.array([i], np.int16))]
        msgs.append(bag(lf.header(ts, lf.T0 + i, "f" * i, ros1), items, 10.0 * i, pair, i % 2,
                        np.arange(i % 3, dtype=np.float64)))
    ser = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    raw = [bytes(ser(m, "foo/msg/Bag")) for m in msgs]
    plan = cdr.compile_plan(ts.fielddefs, "foo/msg/Bag")
    paths = ["header.stamp.nanosec", "after", "pair[1].v", "pair[0].v", "flag", "tail[1]"]
    assert all(plan.has(p) for p in paths) and not plan.has("items[0].v")
    from roamcal.io.ros.types import blocks_from_bytes

    for block in blocks_from_bytes(raw, range(len(raw))):  # rows of one length per block
        got = cdr.decode_block(plan, block.data, paths, ros1=ros1)
        for row, i in enumerate(block.idx):
            msg = msgs[int(i)]
            want = [msg.header.stamp.nanosec, msg.after, msg.pair[1].v, msg.pair[0].v,
                    msg.flag, msg.tail[1] if len(msg.tail) > 1 else np.nan]
            np.testing.assert_array_equal([float(got[p][row]) for p in paths], want)


# --- the format registry and its errors -------------------------------------------------------


@pytest.mark.parametrize("fmt", lf.FORMATS)
def test_every_format_is_read_through_its_registry_entry(logs: dict[str, Path], fmt: str) -> None:
    from roamcal.io import FORMATS, detect_format

    name = detect_format(logs[fmt])
    assert name == fmt.split("-")[0]
    sensors = FORMATS[name].reader().read(logs[fmt], None)
    assert {s.name for s in sensors} == set(load_stream([logs[fmt]]).keys())


@pytest.mark.parametrize(("name", "data", "error"), [
    ("empty.mcap", b"", "McapReadError"),
    ("empty.bag", b"", "Ros1ReadError"),
    ("empty.csv", b"", "CsvReadError"),
])
def test_each_reader_raises_its_own_error_class(tmp_path: Path, name: str, data: bytes,
                                                error: str) -> None:
    from roamcal.io import errors

    with pytest.raises(getattr(errors, error), match="the file is empty"):
        load_stream([_bytes(tmp_path / name, data)])


def test_a_ros2_folder_that_rosbags_cannot_read_is_a_ros2_error(logs: dict[str, Path],
                                                                tmp_path: Path) -> None:
    import shutil

    from roamcal.io.errors import Ros2ReadError

    bag = shutil.copytree(logs["ros2-sqlite3"], tmp_path / "bag")
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: [")
    with pytest.raises(Ros2ReadError, match="cannot read this ROS 2 bag folder"):
        load_stream([bag])


def test_message_errors_are_ros_errors_in_every_container(logs: dict[str, Path]) -> None:
    from roamcal.io.errors import McapReadError, RosReadError

    for fmt in ("mcap", "ros1", "ros2-sqlite3"):
        with pytest.raises(RosReadError, match="no built-in reading") as err:
            load_stream([logs[fmt]], config(wheels={"fields": {}}))
        assert not isinstance(err.value, McapReadError)


def test_a_damaged_bag_index_is_a_typed_error_that_the_ros1_reader_recovers(
        logs: dict[str, Path], tmp_path: Path) -> None:
    from roamcal.io import ros1
    from roamcal.io.errors import BagIndexDamaged
    from roamcal.io.ros.reader import read_bag

    data = logs["ros1"].read_bytes()
    cut = _bytes(tmp_path / "cut.bag", data[: int(len(data) * 0.6)])
    with pytest.raises(BagIndexDamaged, match="rosbag reindex"):
        read_bag(str(cut), None, ros1=True)
    assert ros1.read(cut, None)
