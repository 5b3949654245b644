"""Write small ROS logs for tests with the libraries' own writers (mcap, rosbags).

Each log holds the same messages in every format, so tests can compare what roamcal reads back
against the values written, and formats against each other.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

T0 = 1_700_000_000_000_000_000
LOG_DELAY_NS = 1_000_000  # log time = header stamp + 1 ms
QUAD = "quadrivio/msg/QuadOdometry"
QUAD_DEF = "std_msgs/Header header\nfloat64 speed\nfloat64 steer\nfloat64 brake\n"

ACKERMANN_DEF = ("float32 steering_angle\nfloat32 steering_angle_velocity\nfloat32 speed\n"
                 "float32 acceleration\nfloat32 jerk\n")
ACKERMANN_STAMPED_DEF = "std_msgs/Header header\nackermann_msgs/AckermannDrive drive\n"

FORMATS = ("mcap", "mcap-none", "mcap-unchunked", "mcap-ros1", "ros1", "ros1-bz2", "ros1-lz4",
           "ros2-sqlite3", "ros2-mcap")


def store(ros1: bool) -> Any:
    """Return a typestore with the standard types and the custom QuadOdometry."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    ts.register(get_types_from_msg(QUAD_DEF, QUAD))
    ts.register(get_types_from_msg(ACKERMANN_DEF, "ackermann_msgs/msg/AckermannDrive"))
    ts.register(get_types_from_msg(ACKERMANN_STAMPED_DEF,
                                   "ackermann_msgs/msg/AckermannDriveStamped"))
    return ts


def header(ts: Any, t_ns: int, frame: str, ros1: bool) -> Any:
    """Build a std_msgs/Header (with seq on ROS 1)."""
    time = ts.types["builtin_interfaces/msg/Time"](t_ns // 10**9, t_ns % 10**9)
    cls = ts.types["std_msgs/msg/Header"]
    return cls(0, time, frame) if ros1 else cls(time, frame)


@dataclass(frozen=True)
class Spec:
    """One topic: name, type, and a builder (typestore, i, ros1) -> (stamp_ns, message)."""

    topic: str
    msgtype: str
    count: int
    build: Callable[[Any, int, bool], tuple[int, Any]]


def _vec(ts: Any, x: float, y: float, z: float) -> Any:
    return ts.types["geometry_msgs/msg/Vector3"](x, y, z)


def imu_values(i: int) -> tuple[float, ...]:
    """Gyro xyz, accel xyz of sample i (sample 7 has a NaN gyro)."""
    gx = math.nan if i == 7 else 0.01 * i
    return (gx, -0.02, 0.03, 0.1, 0.2, 9.8 + 0.001 * i)


def imu_stamp(i: int) -> int:
    """Header stamp of Imu sample i: 100 Hz; 9 has stamp zero; 20 and 21 swapped."""
    if i == 9:
        return 0
    j = {20: 21, 21: 20}.get(i, i)
    return T0 + j * 10_000_000


def _imu(ts: Any, i: int, ros1: bool) -> tuple[int, Any]:
    g = imu_values(i)
    cov_g = np.diag([1e-4, 2e-4, 3e-4]).ravel()
    cov_a = np.diag([1e-2, 1e-2, 1e-2]).ravel()
    ocov = np.zeros(9)
    ocov[0] = -1.0
    frame = "imu_link_long" if i == 30 else "imu_link"
    msg = ts.types["sensor_msgs/msg/Imu"](
        header(ts, imu_stamp(i), frame, ros1), ts.types["geometry_msgs/msg/Quaternion"](0, 0, 0, 1),
        ocov, _vec(ts, *g[:3]), cov_g, _vec(ts, *g[3:]), cov_a)
    log = (T0 + i * 10_000_000) + LOG_DELAY_NS
    return log, msg


def fix_values(i: int) -> tuple[float, float, float]:
    """Latitude, longitude, altitude of fix i."""
    return 45.0 + 1e-6 * i, 9.0 - 2e-6 * i, 120.0 + 0.1 * i


def _fix(ts: Any, i: int, ros1: bool) -> tuple[int, Any]:
    t = T0 + i * 200_000_000
    status = ts.types["sensor_msgs/msg/NavSatStatus"](-1 if i == 3 else 0, 1)
    cov = np.diag([0.09, 0.09, 0.25]).ravel()
    msg = ts.types["sensor_msgs/msg/NavSatFix"](
        header(ts, t, "gps", ros1), status, *fix_values(i), cov, 0 if i == 5 else 2)
    return t + LOG_DELAY_NS, msg


def mag_values(i: int) -> tuple[float, float, float]:
    """Magnetic field of sample i, tesla."""
    return 2.0e-5 + 1e-8 * i, 1.0e-6, -4.0e-5


def _mag(ts: Any, i: int, ros1: bool) -> tuple[int, Any]:
    t = T0 + i * 20_000_000
    msg = ts.types["sensor_msgs/msg/MagneticField"](
        header(ts, t, "mag", ros1), _vec(ts, *mag_values(i)), np.zeros(9))
    return t + LOG_DELAY_NS, msg


def quad_values(i: int) -> tuple[float, float, float]:
    """Raw speed, steer (degrees), brake of sample i."""
    return 20.0 + i, 5.0 - 0.5 * i, 0.0


def _quad(ts: Any, i: int, ros1: bool) -> tuple[int, Any]:
    t = T0 + i * 20_000_000
    msg = ts.types[QUAD](header(ts, t, "base_link", ros1), *quad_values(i))
    return t + LOG_DELAY_NS, msg


def _joints(ts: Any, i: int, ros1: bool) -> tuple[int, Any]:
    t = T0 + i * 20_000_000
    names = ["left_wheel", "right_wheel"] if i % 3 else ["l", "r"]
    vel = np.array([1.5 + 0.01 * i, 1.6 + 0.01 * i])
    msg = ts.types["sensor_msgs/msg/JointState"](
        header(ts, t, "", ros1), names, np.zeros(2), vel, np.zeros(0))
    return t + LOG_DELAY_NS, msg


SPECS = (
    Spec("/imu/data", "sensor_msgs/msg/Imu", 50, _imu),
    Spec("/gnss/fix", "sensor_msgs/msg/NavSatFix", 10, _fix),
    Spec("/imu/mag", "sensor_msgs/msg/MagneticField", 20, _mag),
    Spec("/wheels", QUAD, 20, _quad),
    Spec("/joints", "sensor_msgs/msg/JointState", 20, _joints),
)


def messages(ros1: bool, specs: tuple[Spec, ...] = SPECS) -> list[tuple[Spec, int, Any]]:
    """Every message of every topic, in log-time order."""
    ts = store(ros1)
    out = []
    for spec in specs:
        for i in range(spec.count):
            log, msg = spec.build(ts, i, ros1)
            out.append((spec, log, msg))
    out.sort(key=lambda x: x[1])
    return out


def write(path: Path, fmt: str, specs: tuple[Spec, ...] = SPECS) -> Path:
    """Write the test log in one of :data:`FORMATS`; return the path to pass to roamcal."""
    ros1 = fmt.startswith("ros1") or fmt == "mcap-ros1"
    ts = store(ros1)
    msgs = messages(ros1, specs)
    ser = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    if fmt.startswith("mcap"):
        from mcap.writer import CompressionType, Writer

        with path.open("wb") as fh:
            if fmt == "mcap-none":  # uncompressed chunks: the zero-copy path
                w = Writer(fh, compression=CompressionType.NONE, chunk_size=8192)
            elif fmt == "mcap-unchunked":
                w = Writer(fh, use_chunking=False)
            else:
                w = Writer(fh, chunk_size=2048)
            w.start("ros1" if ros1 else "ros2", "roamcal-tests")
            ids = {}
            for spec in specs:
                text = ts.generate_msgdef(spec.msgtype, ros_version=1 if ros1 else 2)[0]
                name = spec.msgtype.replace("/msg/", "/") if ros1 else spec.msgtype
                sid = w.register_schema(name, "ros1msg" if ros1 else "ros2msg", text.encode())
                ids[spec.topic] = w.register_channel(spec.topic, "ros1" if ros1 else "cdr", sid)
            for spec, log, msg in msgs:
                w.add_message(ids[spec.topic], log_time=log, publish_time=log,
                              data=bytes(ser(msg, spec.msgtype)))
            w.finish()
        return path
    if ros1:
        from rosbags.rosbag1 import Writer as Writer1

        w1 = Writer1(path)
        w1.chunk_threshold = 4096  # several chunks, as in real bags
        if fmt == "ros1-bz2":
            w1.set_compression(Writer1.CompressionFormat.BZ2)
        elif fmt == "ros1-lz4":
            w1.set_compression(Writer1.CompressionFormat.LZ4)
        with w1:
            conns = {s.topic: w1.add_connection(s.topic, s.msgtype, typestore=ts) for s in specs}
            for spec, log, msg in msgs:
                w1.write(conns[spec.topic], log, bytes(ser(msg, spec.msgtype)))
        return path
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2

    plugin = StoragePlugin.MCAP if fmt == "ros2-mcap" else StoragePlugin.SQLITE3
    with Writer2(path, version=9, storage_plugin=plugin) as w2:
        conns = {s.topic: w2.add_connection(s.topic, s.msgtype, typestore=ts) for s in specs}
        for spec, log, msg in msgs:
            w2.write(conns[spec.topic], log, bytes(ser(msg, spec.msgtype)))
    return path


def suffix(fmt: str) -> str:
    """File name suffix of a format ('' for ROS 2 folders)."""
    return ".mcap" if fmt.startswith("mcap") else ".bag" if fmt.startswith("ros1") else ""
