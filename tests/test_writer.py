"""Log writers: every format reads back (without any ROS install) to the stream it was given."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from roamcal import sim
from roamcal.config import parse_config
from roamcal.errors import RoamcalError
from roamcal.io import writer
from roamcal.stream import MeasurementStream, SensorData, SensorKind, Source

BAG_FORMATS = ("mcap", "ros1", "ros2")


@pytest.fixture(scope="module")
def result() -> sim.SimResult:
    return sim.simulate(sim.SimOptions(duration_s=12.0, seed=7, diff_drive=True))


@pytest.fixture(scope="module")
def logs(result: sim.SimResult, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("logs")
    paths = {fmt: sim.log_path(out, "drive", fmt) for fmt in (*BAG_FORMATS, "csv")}
    for fmt, path in paths.items():
        if fmt == "csv":
            writer.write_csv_dir(path, result.stream, base_config=result.config)
        else:
            writer.write_log(path, result.stream, fmt, frame_ids=sim.FRAME_IDS)
    return paths


def read_any(path: Path) -> dict[str, list[tuple[int, Any, str, str]]]:
    """Read a log with AnyReader and no typestore: (log time, msg, type, frame) per topic."""
    from rosbags.highlevel import AnyReader

    out: dict[str, list[tuple[int, Any, str, str]]] = {}
    with AnyReader([path]) as reader:
        for conn, t, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            out.setdefault(conn.topic, []).append((t, msg, conn.msgtype, msg.header.frame_id))
    return out


def stamps(msgs: list[tuple[int, Any, str, str]]) -> np.ndarray:
    return np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, m, _, _ in msgs])


@pytest.mark.parametrize("fmt", BAG_FORMATS)
def test_bag_formats_read_back_to_the_stream(fmt: str, result: sim.SimResult,
                                             logs: dict[str, Path]) -> None:
    got = read_any(logs[fmt])
    s = result.stream
    assert set(got) == {"/imu/data", "/gnss/fix", "/imu/mag", "/quadrivio/odometry",
                        "/joint_states"}
    assert {t: m[0][2] for t, m in got.items()} == {
        "/imu/data": "sensor_msgs/msg/Imu", "/gnss/fix": "sensor_msgs/msg/NavSatFix",
        "/imu/mag": "sensor_msgs/msg/MagneticField",
        "/quadrivio/odometry": "quadrivio/msg/QuadOdometry",
        "/joint_states": "sensor_msgs/msg/JointState"}
    assert {t: m[0][3] for t, m in got.items()}["/imu/data"] == "imu_link"
    for topic, name in (("/imu/data", "imu"), ("/gnss/fix", "gnss"), ("/imu/mag", "mag"),
                        ("/quadrivio/odometry", "wheels"), ("/joint_states", "diff")):
        msgs = got[topic]
        np.testing.assert_array_equal(stamps(msgs), s[name].t_ns)
        np.testing.assert_array_equal([t for t, *_ in msgs], s[name].t_ns)  # log time = stamp
    imu = [m for _, m, _, _ in got["/imu/data"]]
    np.testing.assert_array_equal(
        [[m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z,
          m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z]
         for m in imu],
        s["imu"].values("gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z"))
    assert imu[0].orientation_covariance[0] == -1.0
    assert imu[0].angular_velocity_covariance[4] == s["imu"].table["var_gyro_y"].iloc[0]
    fix = [m for _, m, _, _ in got["/gnss/fix"]]
    np.testing.assert_array_equal([[m.latitude, m.longitude, m.altitude] for m in fix],
                                  s["gnss"].values("lat", "lon", "alt"))
    assert fix[0].position_covariance_type == 2 and fix[0].status.status == 0
    np.testing.assert_array_equal(np.array(fix[0].position_covariance)[[0, 4, 8]],
                                  s["gnss"].values("var_e", "var_n", "var_u")[0])
    mag = [m.magnetic_field for _, m, _, _ in got["/imu/mag"]]
    np.testing.assert_array_equal([[v.x, v.y, v.z] for v in mag],
                                  s["mag"].values("mag_x", "mag_y", "mag_z"))
    quad = [m for _, m, _, _ in got["/quadrivio/odometry"]]
    np.testing.assert_array_equal([[m.speed, m.steer] for m in quad],
                                  s["wheels"].values("speed", "steer"))
    joints = [m for _, m, _, _ in got["/joint_states"]]
    assert joints[0].name == ["left_wheel", "right_wheel"]
    np.testing.assert_array_equal([m.velocity for m in joints],
                                  s["diff"].values("wheel_left", "wheel_right"))


def test_mcap_decodes_with_mcap_ros2_and_no_ros_install(result: sim.SimResult,
                                                        logs: dict[str, Path]) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with logs["mcap"].open("rb") as fh:
        decoded = list(make_reader(fh, decoder_factories=[DecoderFactory()])
                       .iter_decoded_messages())
    speeds = [msg.speed for _, ch, _, msg in decoded if ch.topic == "/quadrivio/odometry"]
    np.testing.assert_array_equal(speeds, result.stream["wheels"].values("speed")[:, 0])
    seen = {ch.topic: schema.name for schema, ch, _, _ in decoded}
    assert seen["/quadrivio/odometry"] == "quadrivio/msg/QuadOdometry"
    assert len(decoded) == result.stream.n_messages


def test_csv_folder_holds_the_stream_and_a_valid_config(result: sim.SimResult,
                                                        logs: dict[str, Path]) -> None:
    import yaml

    folder = logs["csv"]
    assert sorted(p.name for p in folder.iterdir()) == [
        "config.yaml", "diff.csv", "gnss.csv", "imu.csv", "mag.csv", "wheels.csv"]
    for name, data in result.stream.items():
        table = pd.read_csv(folder / f"{name}.csv")
        assert table["t_ns"].dtype == np.int64
        pd.testing.assert_frame_equal(table, data.table.loc[:, list(table.columns)],
                                      check_exact=True)
    cfg = parse_config(yaml.safe_load((folder / "config.yaml").read_text()), "config.yaml")
    imu = cfg.sensors["imu"]
    assert imu.file == "imu.csv" and imu.topic is None
    assert imu.columns["t"] == "t_ns" and imu.units["t"] == "ns"
    assert cfg.sensors["mag"].units["mag"] == "T"
    assert cfg.sensors["wheels"].estimate == ("k_speed", "k_steer", "steer_offset", "time_offset")


def test_writing_again_replaces_the_log_and_leaves_no_temporaries(result: sim.SimResult,
                                                                  tmp_path: Path) -> None:
    small = MeasurementStream({"imu": result.stream["imu"]})
    for fmt in (*BAG_FORMATS, "csv"):
        target = sim.log_path(tmp_path, "x", fmt)
        writer.write_log(target, result.stream, fmt)
        writer.write_log(target, small, fmt)
        if fmt == "csv":
            assert sorted(p.name for p in target.iterdir()) == ["imu.csv"]
        else:
            assert set(read_any(target)) == {"/imu/data"}
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_a_failed_write_leaves_nothing_behind(tmp_path: Path) -> None:
    local = SensorData("gps", SensorKind.GNSS,
                       pd.DataFrame({"t_ns": [1, 2], "x": [0.0, 1.0], "y": [0.0, 1.0],
                                     "z": [0.0, 0.0]}), Source("mem"))
    for fmt in BAG_FORMATS:
        target = sim.log_path(tmp_path, "bad", fmt)
        with pytest.raises(RoamcalError, match="needs a datum"):
            writer.write_log(target, MeasurementStream({"gps": local}), fmt)
        assert not target.exists()
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(RoamcalError, match="unknown log format"):
        writer.write_log(tmp_path / "a.zip", MeasurementStream({"gps": local}), "zip")


def test_local_gnss_odometry_and_pose_kinds_are_written(tmp_path: Path) -> None:
    t = np.array([1_000_000_000, 1_100_000_000, 1_200_000_000])
    one = np.ones(3)
    stream = MeasurementStream({
        "gps": SensorData("gps", SensorKind.GNSS, pd.DataFrame(
            {"t_ns": t, "x": [0.0, 10.0, 20.0], "y": [0.0, 5.0, 0.0], "z": [0.0, 0.0, 1.0]}),
            Source("mem", "/fix")),
        "odom": SensorData("odom", SensorKind.ODOMETRY, pd.DataFrame(
            {"t_ns": t, "vx": [1.0, 2.0, 3.0], "vy": 0 * one, "vz": 0 * one, "wx": 0 * one,
             "wy": 0 * one, "wz": [0.1, 0.2, 0.3], "var_vx": 0.01 * one}),
            Source("mem", "/odom")),
        "amcl": SensorData("amcl", SensorKind.POSE, pd.DataFrame(
            {"t_ns": t, "x": one, "y": 2 * one, "z": 0 * one, "qw": one, "qx": 0 * one,
             "qy": 0 * one, "qz": 0 * one, "var_yaw": 0.04 * one}), Source("mem", "/pose")),
    })
    path = writer.write_log(tmp_path / "k.mcap", stream, "mcap", datum=(45.0, 9.0, 100.0))
    got = read_any(path)
    fixes = [m for _, m, _, _ in got["/fix"]]
    import pymap3d

    e, n, u = pymap3d.geodetic2enu(fixes[1].latitude, fixes[1].longitude, fixes[1].altitude,
                                   45.0, 9.0, 100.0)
    np.testing.assert_allclose([e, n, u], [10.0, 5.0, 0.0], atol=1e-6)
    odo = [m for _, m, _, _ in got["/odom"]]
    assert got["/odom"][0][2] == "nav_msgs/msg/Odometry"
    assert [m.twist.twist.linear.x for m in odo] == [1.0, 2.0, 3.0]
    assert odo[2].twist.twist.angular.z == 0.3 and odo[0].twist.covariance[0] == 0.01
    pose = got["/pose"][0][1]
    assert got["/pose"][0][2] == "geometry_msgs/msg/PoseWithCovarianceStamped"
    assert pose.pose.pose.position.y == 2.0 and pose.pose.covariance[35] == 0.04


def test_two_sensors_on_one_topic_are_refused(result: sim.SimResult, tmp_path: Path) -> None:
    imu = result.stream["imu"]
    twin = SensorData("imu2", SensorKind.IMU, imu.table, imu.source)
    with pytest.raises(RoamcalError, match="both map to topic /imu/data"):
        writer.write_log(tmp_path / "t.mcap", MeasurementStream({"imu": imu, "imu2": twin}),
                         "mcap")


@pytest.mark.parametrize("fmt", (*BAG_FORMATS, "csv"))
def test_roamcal_importers_read_back_the_simulated_stream(fmt: str, result: sim.SimResult,
                                                          logs: dict[str, Path]) -> None:
    """load_stream on each written format returns the simulator's values."""
    import yaml

    from roamcal.io import load_stream

    if fmt == "csv":
        cfg_path = logs["csv"] / "config.yaml"
        paths = sorted(logs["csv"].glob("*.csv"))
    else:
        cfg_path = logs[fmt].parent / "config.yaml"
        cfg_path.write_text(yaml.safe_dump(result.config, sort_keys=False))
        paths = [logs[fmt]]
    cfg = parse_config(yaml.safe_load(cfg_path.read_text()), str(cfg_path))
    got = load_stream(paths, cfg)
    for name, data in result.stream.items():
        back = got[name]
        assert back.kind == data.kind
        assert sorted(back.table.columns) == sorted(data.table.columns), name
        pd.testing.assert_frame_equal(back.table.loc[:, list(data.table.columns)], data.table,
                                      check_exact=True, obj=name)


@pytest.mark.parametrize("compression", ["bz2", "lz4"])
def test_compressed_ros1_bags_read_back(compression: str, result: sim.SimResult,
                                        tmp_path: Path) -> None:
    path = writer.write_log(tmp_path / "c.bag", result.stream, "ros1", compression=compression)
    got = read_any(path)
    np.testing.assert_array_equal([[m.speed, m.steer] for _, m, _, _ in
                                   got["/quadrivio/odometry"]],
                                  result.stream["wheels"].values("speed", "steer"))
    plain = writer.write_log(tmp_path / "p.bag", result.stream, "ros1")
    assert path.stat().st_size < 0.8 * plain.stat().st_size
