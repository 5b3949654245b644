"""Write a MeasurementStream as a log: MCAP (ROS 2 CDR), ROS 1 bag, ROS 2 bag (sqlite3) or CSV.

Used by ``roamcal simulate`` and by tests that need real log files. Each sensor becomes one
topic (its ``source.topic``, else ``/<name>``) of a message type that carries the kind's columns
(see :data:`MSGTYPES`); ``header.stamp`` and the log time are the measurement time. Every log
embeds the full message definitions, including the custom ``quadrivio/msg/QuadOdometry``, so a
reader without a ROS install (rosbags' AnyReader, mcap-ros2-support) decodes it.

Writers are context managers that write to a temporary path beside the target and rename it
into place on success, so a failed run never leaves a half-written log.
"""

from __future__ import annotations

import contextlib
import copy
import heapq
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import numpy as np
import pandas as pd
import yaml

from roamcal import __version__
from roamcal import geometry as geo
from roamcal.errors import RoamcalError
from roamcal.fsutil import atomic_write_text
from roamcal.io.tf_poses import TF_MESSAGE
from roamcal.stream import KIND_COLUMNS, MeasurementStream, SensorData, SensorKind
from roamcal.units import FIELD_UNITS


class LogWriteError(RoamcalError):
    """A stream cannot be written as asked (unsupported message type, missing datum, path)."""


QUAD_ODOMETRY = "quadrivio/msg/QuadOdometry"
TF_STATIC_TOPIC = "/tf_static"

#: Message definitions (ROS .msg syntax) of types the writers know beyond the standard stores
#: (TFMessage is standard in ROS 2 Humble, not in rosbags' ROS 1 Noetic store).
CUSTOM_TYPES: dict[str, str] = {
    QUAD_ODOMETRY: "std_msgs/Header header\nfloat64 speed\nfloat64 steer\nfloat64 brake\n",
    TF_MESSAGE: "geometry_msgs/TransformStamped[] transforms\n",
}


@dataclass(frozen=True)
class StaticTransform:
    """One fixed transform of ``/tf_static``: the child frame's pose in the parent frame.

    ``rotation_rpy`` follows the config's convention (R = Rz·Ry·Rx, child to parent).
    """

    parent: str
    child: str
    translation: tuple[float, float, float]
    rotation_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)

#: Message types each kind can be written as; the first is the default.
MSGTYPES: dict[SensorKind, tuple[str, ...]] = {
    SensorKind.IMU: ("sensor_msgs/msg/Imu",),
    SensorKind.GNSS: ("sensor_msgs/msg/NavSatFix",),
    SensorKind.MAGNETOMETER: ("sensor_msgs/msg/MagneticField",),
    SensorKind.ACKERMANN: (QUAD_ODOMETRY,),
    SensorKind.DIFF_DRIVE: ("sensor_msgs/msg/JointState",),
    SensorKind.ODOMETRY: ("nav_msgs/msg/Odometry",),
    SensorKind.POSE: ("geometry_msgs/msg/PoseWithCovarianceStamped",),
}

FORMATS = ("mcap", "ros1", "ros2", "csv")


@lru_cache(maxsize=2)
def typestore(ros_version: int) -> Any:
    """Return a rosbags typestore (ROS 2 Humble or ROS 1 Noetic) with the custom types added."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE if ros_version == 2 else Stores.ROS1_NOETIC)
    types: dict[str, Any] = {}
    for name, text in CUSTOM_TYPES.items():
        if name not in store.types:
            types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def tf_message(ros_version: int, transforms: list[StaticTransform], stamp_ns: int) -> Message:
    """Build one tf2_msgs/TFMessage holding ``transforms``, all stamped ``stamp_ns``."""
    types = typestore(ros_version).types
    ts, tf = types["geometry_msgs/msg/TransformStamped"], types["geometry_msgs/msg/Transform"]
    vec, quat = types["geometry_msgs/msg/Vector3"], types["geometry_msgs/msg/Quaternion"]
    out = []
    for t in transforms:
        head = _headers(types, np.array([stamp_ns]), t.parent, ros_version == 1)[0]
        w, x, y, z = (float(v) for v in geo.rpy_to_quat(t.rotation_rpy))
        out.append(ts(header=head, child_frame_id=t.child,
                      transform=tf(translation=vec(*map(float, t.translation)),
                                   rotation=quat(x=x, y=y, z=z, w=w))))
    return types[TF_MESSAGE](transforms=out)


def _first_stamp(stream: MeasurementStream) -> int:
    """The earliest measurement time of the stream (0 for an empty one)."""
    firsts = [int(d.t_ns.min()) for d in stream.values() if len(d)]
    return min(firsts) if firsts else 0


@dataclass(frozen=True)
class Topic:
    """How one sensor is written: topic name, message type and header frame id."""

    sensor: str
    topic: str
    msgtype: str
    frame_id: str


def plan_topics(stream: MeasurementStream,
                frame_ids: Mapping[str, str] | None = None) -> list[Topic]:
    """Choose each sensor's topic, message type and frame id (source values where usable)."""
    frame_ids = frame_ids or {}
    plan: list[Topic] = []
    seen: dict[str, str] = {}
    for name, data in stream.items():
        allowed = MSGTYPES[data.kind]
        msgtype = data.source.msgtype if data.source.msgtype in allowed else allowed[0]
        topic = data.source.topic or f"/{name}"
        if not topic.startswith("/"):
            topic = "/" + topic
        if topic in seen:
            raise LogWriteError(f"sensors {seen[topic]!r} and {name!r} both map to topic "
                                f"{topic}; give them distinct source topics")
        seen[topic] = name
        plan.append(Topic(name, topic, msgtype, frame_ids.get(name, f"{name}_link")))
    return plan


# ---------------------------------------------------------------- messages from table rows

Message = Any
Builder = Callable[[Any, SensorData, Topic, bool, "tuple[float, float, float] | None"],
                   Iterator[tuple[int, Message]]]


def _headers(types: Any, t_ns: np.ndarray, frame_id: str, ros1: bool) -> list[Message]:
    """One std_msgs/Header per stamp (ROS 1 headers carry a sequence number)."""
    header, time = types["std_msgs/msg/Header"], types["builtin_interfaces/msg/Time"]
    sec, nsec = np.divmod(t_ns.astype(np.int64), 1_000_000_000)
    if ros1:
        return [header(seq=k, stamp=time(sec=s, nanosec=n), frame_id=frame_id)
                for k, (s, n) in enumerate(zip(sec.tolist(), nsec.tolist(), strict=True))]
    return [header(stamp=time(sec=s, nanosec=n), frame_id=frame_id)
            for s, n in zip(sec.tolist(), nsec.tolist(), strict=True)]


def _cov(data: SensorData, names: tuple[str, ...], size: int, scale: float = 1.0
         ) -> list[np.ndarray]:
    """Row-major size×size covariances with the named variance columns on the diagonal."""
    n = len(data)
    dim = round(size**0.5)
    cols = [c for c in names if data.has(c)]
    if not cols:
        return [np.zeros(size)] * n
    cov = np.zeros((n, size))
    for k, c in enumerate(names):
        if data.has(c):
            cov[:, k * dim + k] = data.table[c].to_numpy() * scale
    if np.all(cov == cov[:1]):
        return [cov[0].copy()] * n
    return list(cov)


def _xyz(data: SensorData, prefix: str, scale: float = 1.0) -> list[list[float]]:
    """Rows of three columns ``<prefix>x, y, z`` as Python floats."""
    return (data.values(f"{prefix}x", f"{prefix}y", f"{prefix}z") * scale).tolist()


def _imu(types: Any, data: SensorData, topic: Topic, ros1: bool, datum: Any
         ) -> Iterator[tuple[int, Message]]:
    imu, quat, vec = (types["sensor_msgs/msg/Imu"], types["geometry_msgs/msg/Quaternion"],
                      types["geometry_msgs/msg/Vector3"])
    t = data.t_ns
    heads = _headers(types, t, topic.frame_id, ros1)
    gyro, acc = _xyz(data, "gyro_"), _xyz(data, "accel_")
    cg = _cov(data, ("var_gyro_x", "var_gyro_y", "var_gyro_z"), 9)
    ca = _cov(data, ("var_accel_x", "var_accel_y", "var_accel_z"), 9)
    if data.has("qw", "qx", "qy", "qz"):
        q = data.values("qw", "qx", "qy", "qz").tolist()
        co = [np.zeros(9)] * len(t)
    else:
        q = [[1.0, 0.0, 0.0, 0.0]] * len(t)
        no = np.zeros(9)
        no[0] = -1.0  # REP 145: orientation not provided
        co = [no] * len(t)
    for k, stamp in enumerate(t.tolist()):
        w, x, y, z = q[k]
        yield stamp, imu(header=heads[k], orientation=quat(x=x, y=y, z=z, w=w),
                         orientation_covariance=co[k], angular_velocity=vec(*gyro[k]),
                         angular_velocity_covariance=cg[k], linear_acceleration=vec(*acc[k]),
                         linear_acceleration_covariance=ca[k])


def _navsat(types: Any, data: SensorData, topic: Topic, ros1: bool,
            datum: tuple[float, float, float] | None) -> Iterator[tuple[int, Message]]:
    fix, status = types["sensor_msgs/msg/NavSatFix"], types["sensor_msgs/msg/NavSatStatus"]
    t = data.t_ns
    if data.has("lat", "lon", "alt"):
        lla = data.values("lat", "lon", "alt")
    elif datum is None:
        raise LogWriteError(f"sensor {data.name!r}: GNSS in local x/y/z needs a datum to be "
                            f"written as NavSatFix; pass datum=(lat, lon, alt)")
    else:

        x, y, z = data.values("x", "y", "z").T
        lla = np.stack(geo.enu_to_geodetic(np.column_stack([x, y, z]), datum), axis=1)
    rows = lla.tolist()
    st = data.table["status"].to_numpy().astype(int).tolist() if data.has("status") \
        else [0] * len(t)
    has_cov = data.has("var_e", "var_n", "var_u")
    cov = _cov(data, ("var_e", "var_n", "var_u"), 9)
    cov_type = 2 if has_cov else 0  # DIAGONAL_KNOWN or UNKNOWN
    heads = _headers(types, t, topic.frame_id, ros1)
    for k, stamp in enumerate(t.tolist()):
        lat, lon, alt = rows[k]
        yield stamp, fix(header=heads[k], status=status(status=st[k], service=1), latitude=lat,
                         longitude=lon, altitude=alt, position_covariance=cov[k],
                         position_covariance_type=cov_type)


def _magnetic(types: Any, data: SensorData, topic: Topic, ros1: bool, datum: Any
              ) -> Iterator[tuple[int, Message]]:
    mag, vec = types["sensor_msgs/msg/MagneticField"], types["geometry_msgs/msg/Vector3"]
    unit = data.units.get("mag", "T")
    if unit not in FIELD_UNITS:
        raise LogWriteError(f"sensor {data.name!r}: unknown field unit {unit!r}")
    scale = FIELD_UNITS[unit]  # MagneticField is tesla
    t = data.t_ns
    vals = _xyz(data, "mag_", scale)
    cov = _cov(data, ("var_mag_x", "var_mag_y", "var_mag_z"), 9, scale * scale)
    heads = _headers(types, t, topic.frame_id, ros1)
    for k, stamp in enumerate(t.tolist()):
        yield stamp, mag(header=heads[k], magnetic_field=vec(*vals[k]),
                         magnetic_field_covariance=cov[k])


def _quad(types: Any, data: SensorData, topic: Topic, ros1: bool, datum: Any
          ) -> Iterator[tuple[int, Message]]:
    quad = types[QUAD_ODOMETRY]
    t = data.t_ns
    speed, steer = data.values("speed", "steer").T.tolist()
    heads = _headers(types, t, topic.frame_id, ros1)
    for k, stamp in enumerate(t.tolist()):
        yield stamp, quad(header=heads[k], speed=speed[k], steer=steer[k], brake=0.0)


def _joints(types: Any, data: SensorData, topic: Topic, ros1: bool, datum: Any
            ) -> Iterator[tuple[int, Message]]:
    joint = types["sensor_msgs/msg/JointState"]
    t = data.t_ns
    rates = np.ascontiguousarray(data.values("wheel_left", "wheel_right"))
    empty = np.zeros(0)
    names = ["left_wheel", "right_wheel"]
    heads = _headers(types, t, topic.frame_id, ros1)
    for k, stamp in enumerate(t.tolist()):
        yield stamp, joint(header=heads[k], name=names, position=empty, velocity=rates[k],
                           effort=empty)


def _pose_parts(types: Any, data: SensorData) -> tuple[list[Any], list[Any]]:
    """geometry_msgs Points and Quaternions of a table with x y z qw qx qy qz (or zeros)."""
    point, quat = types["geometry_msgs/msg/Point"], types["geometry_msgs/msg/Quaternion"]
    n = len(data)
    xyz = data.values("x", "y", "z").tolist() if data.has("x", "y", "z") else [[0.0] * 3] * n
    q = data.values("qw", "qx", "qy", "qz").tolist() if data.has("qw", "qx", "qy", "qz") \
        else [[1.0, 0.0, 0.0, 0.0]] * n
    return ([point(*p) for p in xyz], [quat(x=x, y=y, z=z, w=w) for w, x, y, z in q])


def _odometry(types: Any, data: SensorData, topic: Topic, ros1: bool, datum: Any
              ) -> Iterator[tuple[int, Message]]:
    odo, vec = types["nav_msgs/msg/Odometry"], types["geometry_msgs/msg/Vector3"]
    pose, pwc = types["geometry_msgs/msg/Pose"], types["geometry_msgs/msg/PoseWithCovariance"]
    twist, twc = types["geometry_msgs/msg/Twist"], types["geometry_msgs/msg/TwistWithCovariance"]
    t = data.t_ns
    points, quats = _pose_parts(types, data)
    lin, ang = data.values("vx", "vy", "vz").tolist(), data.values("wx", "wy", "wz").tolist()
    tcov = _cov(data, ("var_vx", "var_vy", "var_vz", "var_wx", "var_wy", "var_wz"), 36)
    pcov = np.zeros(36)
    heads = _headers(types, t, topic.frame_id, ros1)
    for k, stamp in enumerate(t.tolist()):
        yield stamp, odo(header=heads[k], child_frame_id="base_link",
                         pose=pwc(pose=pose(position=points[k], orientation=quats[k]),
                                  covariance=pcov),
                         twist=twc(twist=twist(linear=vec(*lin[k]), angular=vec(*ang[k])),
                                   covariance=tcov[k]))


def _pose(types: Any, data: SensorData, topic: Topic, ros1: bool, datum: Any
          ) -> Iterator[tuple[int, Message]]:
    msg = types["geometry_msgs/msg/PoseWithCovarianceStamped"]
    pose, pwc = types["geometry_msgs/msg/Pose"], types["geometry_msgs/msg/PoseWithCovariance"]
    t = data.t_ns
    points, quats = _pose_parts(types, data)
    cov = _cov(data, ("var_x", "var_y", "var_z", "var_roll", "var_pitch", "var_yaw"), 36)
    heads = _headers(types, t, topic.frame_id, ros1)
    for k, stamp in enumerate(t.tolist()):
        yield stamp, msg(header=heads[k], pose=pwc(pose=pose(position=points[k],
                                                             orientation=quats[k]),
                                                   covariance=cov[k]))


BUILDERS: dict[SensorKind, Builder] = {
    SensorKind.IMU: _imu,
    SensorKind.GNSS: _navsat,
    SensorKind.MAGNETOMETER: _magnetic,
    SensorKind.ACKERMANN: _quad,
    SensorKind.DIFF_DRIVE: _joints,
    SensorKind.ODOMETRY: _odometry,
    SensorKind.POSE: _pose,
}


def iter_messages(stream: MeasurementStream, plan: list[Topic], ros_version: int,
                  datum: tuple[float, float, float] | None = None
                  ) -> Iterator[tuple[int, int, Message]]:
    """Yield (t_ns, index into plan, message) over all sensors in time order."""
    types = typestore(ros_version).types
    ros1 = ros_version == 1

    def tagged(i: int, top: Topic) -> Iterator[tuple[int, int, Message]]:
        data = stream[top.sensor]
        for stamp, msg in BUILDERS[data.kind](types, data, top, ros1, datum):
            yield stamp, i, msg

    yield from heapq.merge(*(tagged(i, top) for i, top in enumerate(plan)),
                           key=lambda item: item[0])


# ---------------------------------------------------------------- atomic targets


def _temp_file(target: Path) -> Path:
    """A fresh, not yet existing path beside ``target``."""
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.close(fd)
    os.unlink(tmp)
    return Path(tmp)


def _replace_dir(new: Path, target: Path) -> None:
    """Move folder ``new`` to ``target``, replacing any previous folder there."""
    if target.exists() and not target.is_dir():
        raise LogWriteError(f"{target}: exists and is not a folder; remove it or choose "
                            f"another name")
    if target.exists():
        old = new.parent / ".old"
        os.replace(target, old)
        os.replace(new, target)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(new, target)


class _LogWriter:
    """Common context-manager logic: write to a temporary path, rename on success."""

    def __init__(self, path: str | Path, *, frame_ids: Mapping[str, str] | None = None,
                 datum: tuple[float, float, float] | None = None,
                 static_tf: Sequence[StaticTransform] = ()) -> None:
        self.path = Path(path)
        self.frame_ids = dict(frame_ids or {})
        self.datum = datum
        self.static_tf = list(static_tf)  # written as one /tf_static message at the first stamp
        self._tmp: Path | None = None
        self._holder: Path | None = None  # temporary parent folder of folder-shaped logs
        self.count = 0

    def __enter__(self) -> Self:
        try:
            self._tmp = self._open()
        except BaseException:
            self._cleanup()
            raise
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        assert self._tmp is not None
        if exc_type is not None:
            with contextlib.suppress(Exception):
                self._abort()
            self._cleanup()
            return
        try:
            self._close()
            self._commit(self._tmp)
        finally:
            self._cleanup()

    def _cleanup(self) -> None:
        """Remove whatever temporary file or folder is left (none after a commit)."""
        if self._holder is not None:
            shutil.rmtree(self._holder, ignore_errors=True)
        elif self._tmp is not None:
            with contextlib.suppress(FileNotFoundError):
                self._tmp.unlink()

    def _holder_dir(self) -> Path:
        """Make the temporary parent folder beside the target; return target's temp path."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._holder = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.",
                                             dir=self.path.parent))
        return self._holder / self.path.name

    # subclasses implement these
    def _open(self) -> Path:
        raise NotImplementedError

    def write(self, stream: MeasurementStream) -> None:
        """Write every sensor of ``stream`` in time order."""
        raise NotImplementedError

    def _close(self) -> None:
        """Finish the file(s) at the temporary path."""

    def _abort(self) -> None:
        """Release resources after a failure."""

    def _commit(self, tmp: Path) -> None:
        os.replace(tmp, self.path)


class McapLogWriter(_LogWriter):
    """Write a standalone MCAP file of ROS 2 CDR messages with ros2msg schemas."""

    def _open(self) -> Path:
        from mcap.writer import CompressionType, Writer

        tmp = self._tmp = _temp_file(self.path)
        self._fh = tmp.open("wb")
        self._writer = Writer(self._fh, compression=CompressionType.ZSTD)
        self._writer.start(profile="ros2", library=f"roamcal {__version__}")
        return tmp

    def write(self, stream: MeasurementStream) -> None:
        store = typestore(2)
        plan = plan_topics(stream, self.frame_ids)
        schemas: dict[str, int] = {}
        channels: list[int] = []
        for top in plan:
            if top.msgtype not in schemas:
                msgdef, _ = store.generate_msgdef(top.msgtype, ros_version=2)
                schemas[top.msgtype] = self._writer.register_schema(
                    name=top.msgtype, encoding="ros2msg", data=msgdef.encode())
            channels.append(self._writer.register_channel(
                topic=top.topic, message_encoding="cdr", schema_id=schemas[top.msgtype]))
        seq = [0] * len(plan)
        add, ser = self._writer.add_message, store.serialize_cdr
        types = [top.msgtype for top in plan]
        if self.static_tf:
            msgdef, _ = store.generate_msgdef(TF_MESSAGE, ros_version=2)
            sid = self._writer.register_schema(name=TF_MESSAGE, encoding="ros2msg",
                                               data=msgdef.encode())
            cid = self._writer.register_channel(topic=TF_STATIC_TOPIC, message_encoding="cdr",
                                                schema_id=sid)
            t0 = _first_stamp(stream)
            add(cid, t0, bytes(ser(tf_message(2, self.static_tf, t0), TF_MESSAGE)), t0, 0)
            self.count += 1
        for stamp, i, msg in iter_messages(stream, plan, 2, self.datum):
            add(channels[i], stamp, bytes(ser(msg, types[i])), stamp, seq[i])
            seq[i] += 1
        self.count += sum(seq)

    def _close(self) -> None:
        self._writer.finish()
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._fh.close()

    def _abort(self) -> None:
        self._fh.close()


class Ros1LogWriter(_LogWriter):
    """Write a ROS 1 bag (rosbags' writer; message definitions and md5 sums included)."""

    def __init__(self, path: str | Path, *, compression: str | None = None,
                 **kwargs: Any) -> None:
        super().__init__(path, **kwargs)
        self.compression = compression  # None, "bz2" or "lz4"

    def _open(self) -> Path:
        from rosbags.rosbag1 import Writer

        tmp = self._tmp = _temp_file(self.path)
        self._writer = Writer(tmp)
        if self.compression:
            self._writer.set_compression(Writer.CompressionFormat[self.compression.upper()])
        self._writer.open()
        return tmp

    def write(self, stream: MeasurementStream) -> None:
        store = typestore(1)
        plan = plan_topics(stream, self.frame_ids)
        conns = [self._writer.add_connection(top.topic, top.msgtype, typestore=store,
                                             callerid="/roamcal_sim") for top in plan]
        write, ser = self._writer.write, store.serialize_ros1
        types = [top.msgtype for top in plan]
        if self.static_tf:
            conn = self._writer.add_connection(TF_STATIC_TOPIC, TF_MESSAGE, typestore=store,
                                               callerid="/roamcal_sim", latching=1)
            t0 = _first_stamp(stream)
            write(conn, t0, ser(tf_message(1, self.static_tf, t0), TF_MESSAGE))
            self.count += 1
        for stamp, i, msg in iter_messages(stream, plan, 1, self.datum):
            write(conns[i], stamp, ser(msg, types[i]))
            self.count += 1

    def _close(self) -> None:
        self._writer.close()


class Ros2LogWriter(_LogWriter):
    """Write a ROS 2 bag folder (sqlite3 storage, format version 9, definitions stored)."""

    def _open(self) -> Path:
        from rosbags.rosbag2 import StoragePlugin, Writer

        tmp = self._holder_dir()
        self._writer = Writer(tmp, version=9, storage_plugin=StoragePlugin.SQLITE3)
        self._writer.open()
        return tmp

    def write(self, stream: MeasurementStream) -> None:
        store = typestore(2)
        plan = plan_topics(stream, self.frame_ids)
        conns = [self._writer.add_connection(top.topic, top.msgtype, typestore=store)
                 for top in plan]
        write, ser = self._writer.write, store.serialize_cdr
        types = [top.msgtype for top in plan]
        if self.static_tf:
            conn = self._writer.add_connection(TF_STATIC_TOPIC, TF_MESSAGE, typestore=store)
            t0 = _first_stamp(stream)
            write(conn, t0, ser(tf_message(2, self.static_tf, t0), TF_MESSAGE))
            self.count += 1
        for stamp, i, msg in iter_messages(stream, plan, 2, self.datum):
            write(conns[i], stamp, ser(msg, types[i]))
            self.count += 1

    def _close(self) -> None:
        self._writer.close()

    def _abort(self) -> None:
        self._writer.abort()

    def _commit(self, tmp: Path) -> None:
        _replace_dir(tmp, self.path)


# ---------------------------------------------------------------- CSV


def table_columns(data: SensorData) -> list[str]:
    """The value and variance columns of a sensor's table, in the kind's documented order."""
    spec = KIND_COLUMNS[data.kind]
    return [c for c in (*spec.all_values, *spec.variances) if data.has(c)]


class _NoAliasDumper(yaml.SafeDumper):
    """A safe YAML dumper that never writes anchors/aliases (configs stay readable)."""

    def ignore_aliases(self, data: Any) -> bool:
        return True


def dump_yaml(doc: Mapping[str, Any], header: str = "") -> str:
    """Dump a document as deterministic YAML with a ``#`` comment header, no aliases."""
    body = yaml.dump(dict(doc), Dumper=_NoAliasDumper, sort_keys=False, default_flow_style=None,
                     width=100)
    return "".join(f"# {line}\n" for line in header.splitlines()) + body


def csv_config(base_config: Mapping[str, Any], stream: MeasurementStream) -> dict[str, Any]:
    """Turn a topic-based config into one that reads ``<sensor>.csv`` files written by
    :class:`CsvLogWriter` (``file:``, ``columns:`` and ``units:`` instead of ``topic:``)."""
    doc = copy.deepcopy(dict(base_config))
    for name, entry in doc.get("sensors", {}).items():
        if name not in stream:
            continue
        data = stream[name]
        for key in ("topic", "fields", "msgtype", "stamp"):
            entry.pop(key, None)
        entry = {"kind": entry.pop("kind"), "file": f"{name}.csv",
                 "columns": {"t": "t_ns", **{c: c for c in table_columns(data)}},
                 "units": {**entry.pop("units", {}), "t": "ns"}, **entry}
        if data.kind == SensorKind.MAGNETOMETER:
            entry["units"].setdefault("mag", data.units.get("mag", "T"))
        doc["sensors"][name] = entry
    return doc


class CsvLogWriter(_LogWriter):
    """Write a folder with one CSV per sensor (``t_ns`` then the stream's columns)."""

    def __init__(self, path: str | Path, *, base_config: Mapping[str, Any] | None = None,
                 header: str = "", **kwargs: Any) -> None:
        super().__init__(path, **kwargs)
        self.base_config = base_config
        self.header = header

    def _open(self) -> Path:
        tmp = self._holder_dir()
        tmp.mkdir()
        return tmp

    def write(self, stream: MeasurementStream) -> None:
        assert self._tmp is not None
        for name, data in stream.items():
            cols = ["t_ns", *table_columns(data)]
            frame: pd.DataFrame = data.table.loc[:, cols]
            text = frame.to_csv(index=False, lineterminator="\n")
            (self._tmp / f"{name}.csv").write_text(text, encoding="utf-8")
            self.count += len(frame)
        if self.base_config is not None:
            doc = csv_config(self.base_config, stream)
            head = f"{self.header}\n" if self.header else ""
            atomic_write_text(self._tmp / "config.yaml",
                              dump_yaml(doc, head + "reads the CSV files of this folder"))

    def _commit(self, tmp: Path) -> None:
        _replace_dir(tmp, self.path)


WRITERS: dict[str, type[_LogWriter]] = {
    "mcap": McapLogWriter, "ros1": Ros1LogWriter, "ros2": Ros2LogWriter, "csv": CsvLogWriter,
}


def write_log(path: str | Path, stream: MeasurementStream, fmt: str, *,
              frame_ids: Mapping[str, str] | None = None,
              datum: tuple[float, float, float] | None = None,
              static_tf: Sequence[StaticTransform] = (), **kwargs: Any) -> Path:
    """Write ``stream`` to ``path`` in format ``fmt`` (mcap, ros1, ros2, csv); return the path.

    ``static_tf``: sensor mountings written as one ``/tf_static`` message (not in CSV).
    """
    if fmt not in WRITERS:
        raise LogWriteError(f"unknown log format {fmt!r}; expected one of {', '.join(WRITERS)}")
    with WRITERS[fmt](path, frame_ids=frame_ids, datum=datum, static_tf=static_tf,
                      **kwargs) as writer:
        writer.write(stream)
    return Path(path)


def write_csv_dir(path: str | Path, stream: MeasurementStream, *,
                  base_config: Mapping[str, Any] | None = None, header: str = "") -> Path:
    """Write one CSV per sensor into folder ``path``, plus a config.yaml that reads them."""
    return write_log(path, stream, "csv", base_config=base_config, header=header)
