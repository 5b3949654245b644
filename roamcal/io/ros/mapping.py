"""ROS message types into sensor kinds and stream columns: the tables, and the topic selection.

:data:`EXTRACTORS` says, per (message type, kind), which field path fills which stream column;
:data:`DEFAULT_KINDS` gives a topic its kind when there is no config. A config's ``fields:``
maps the columns of any other type. :func:`select_topics` picks the topics of one log that
feed sensors and :func:`prepare` works out, per sensor, every field path it reads.

Values: standard ROS messages are SI (magnetic field in tesla). A group of optional columns
(an orientation) or of variances (a covariance diagonal) is valid or unknown as a whole.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from roamcal.config import Config, SensorConfig
from roamcal.io import cdr
from roamcal.io.errors import RosReadError
from roamcal.io.ros.types import TopicInfo, normalize_msgtype, plan_for
from roamcal.io.tf_poses import TF_MESSAGE, is_static_topic
from roamcal.stream import KIND_COLUMNS, SensorKind

K = SensorKind


@dataclass(frozen=True)
class Group:
    """Columns that are valid or unknown together (an orientation, a covariance diagonal)."""

    columns: dict[str, str]  # column -> field path
    flag: str | None = None  # field whose value ``unknown`` marks the group unknown
    unknown: float = -1.0


@dataclass(frozen=True)
class Extractor:
    """How one message type fills one kind's columns."""

    values: dict[str, str]
    optional: tuple[Group, ...] = ()
    covariances: tuple[Group, ...] = ()
    no_fix: str | None = None  # NavSatFix status field: values < 0 are dropped


def _vec(cols: tuple[str, ...], path: str, comps: str = "xyz") -> dict[str, str]:
    return {c: f"{path}.{a}" for c, a in zip(cols, comps, strict=True)}


def _diag(cols: tuple[str, ...], path: str, n: int) -> dict[str, str]:
    step = n + 1
    return {c: f"{path}[{i * step}]" for i, c in enumerate(cols)}


_QUAT = ("qw", "qx", "qy", "qz")
_POSE_VARS = ("var_x", "var_y", "var_z", "var_roll", "var_pitch", "var_yaw")
_TWIST_VARS = ("var_vx", "var_vy", "var_vz", "var_wx", "var_wy", "var_wz")


def _pose(path: str, cov: str | None) -> Extractor:
    values = {**_vec(("x", "y", "z"), f"{path}.position"),
              **_vec(_QUAT, f"{path}.orientation", "wxyz")}
    covs = (Group(_diag(_POSE_VARS, cov, 6)),) if cov else ()
    return Extractor(values, covariances=covs)


def _twist(path: str, cov: str | None, pose: str | None = None) -> Extractor:
    values = {**_vec(("vx", "vy", "vz"), f"{path}.linear"),
              **_vec(("wx", "wy", "wz"), f"{path}.angular")}
    covs = (Group(_diag(_TWIST_VARS, cov, 6)),) if cov else ()
    opt = ()
    if pose:
        opt = (Group({**_vec(("x", "y", "z"), f"{pose}.position"),
                      **_vec(_QUAT, f"{pose}.orientation", "wxyz")}),)
    return Extractor(values, optional=opt, covariances=covs)


EXTRACTORS: dict[tuple[str, SensorKind], Extractor] = {
    ("sensor_msgs/msg/Imu", K.IMU): Extractor(
        values={**_vec(("gyro_x", "gyro_y", "gyro_z"), "angular_velocity"),
                **_vec(("accel_x", "accel_y", "accel_z"), "linear_acceleration")},
        optional=(Group(_vec(_QUAT, "orientation", "wxyz"), flag="orientation_covariance[0]"),),
        covariances=(
            Group(_diag(("var_gyro_x", "var_gyro_y", "var_gyro_z"),
                        "angular_velocity_covariance", 3)),
            Group(_diag(("var_accel_x", "var_accel_y", "var_accel_z"),
                        "linear_acceleration_covariance", 3)),
        ),
    ),
    ("sensor_msgs/msg/NavSatFix", K.GNSS): Extractor(
        values={"lat": "latitude", "lon": "longitude", "alt": "altitude"},
        optional=(Group({"status": "status.status"}),),
        covariances=(Group(_diag(("var_e", "var_n", "var_u"), "position_covariance", 3),
                           flag="position_covariance_type", unknown=0.0),),
        no_fix="status.status",
    ),
    ("sensor_msgs/msg/MagneticField", K.MAGNETOMETER): Extractor(
        values=_vec(("mag_x", "mag_y", "mag_z"), "magnetic_field"),
        covariances=(Group(_diag(("var_mag_x", "var_mag_y", "var_mag_z"),
                                 "magnetic_field_covariance", 3)),),
    ),
    ("geometry_msgs/msg/Vector3Stamped", K.MAGNETOMETER): Extractor(
        values=_vec(("mag_x", "mag_y", "mag_z"), "vector")),
    ("nav_msgs/msg/Odometry", K.ODOMETRY): _twist("twist.twist", "twist.covariance", "pose.pose"),
    ("nav_msgs/msg/Odometry", K.POSE): _pose("pose.pose", "pose.covariance"),
    ("geometry_msgs/msg/TwistStamped", K.ODOMETRY): _twist("twist", None),
    ("geometry_msgs/msg/TwistWithCovarianceStamped", K.ODOMETRY):
        _twist("twist.twist", "twist.covariance"),
    ("ackermann_msgs/msg/AckermannDriveStamped", K.ACKERMANN): Extractor(
        values={"speed": "drive.speed", "steer": "drive.steering_angle"}),
    ("geometry_msgs/msg/PoseStamped", K.POSE): _pose("pose", None),
    ("geometry_msgs/msg/PoseWithCovarianceStamped", K.POSE): _pose("pose.pose", "pose.covariance"),
}

#: Message types roamcal reads without a config's ``fields:``.
STANDARD_TYPES = frozenset(t for t, _ in EXTRACTORS)

#: The kind a topic gets without a config, by message type.
DEFAULT_KINDS: dict[str, SensorKind] = {
    "sensor_msgs/msg/Imu": K.IMU,
    "sensor_msgs/msg/NavSatFix": K.GNSS,
    "sensor_msgs/msg/MagneticField": K.MAGNETOMETER,
    "nav_msgs/msg/Odometry": K.ODOMETRY,
    "geometry_msgs/msg/TwistStamped": K.ODOMETRY,
    "geometry_msgs/msg/TwistWithCovarianceStamped": K.ODOMETRY,
    "ackermann_msgs/msg/AckermannDriveStamped": K.ACKERMANN,
    "geometry_msgs/msg/PoseStamped": K.POSE,
    "geometry_msgs/msg/PoseWithCovarianceStamped": K.POSE,
}

#: Which stream columns a ``units:`` key of a custom message scales.
UNIT_COLUMNS: dict[str, tuple[str, ...]] = {
    "gyro": ("gyro_x", "gyro_y", "gyro_z"),
    "accel": ("accel_x", "accel_y", "accel_z"),
    "speed": ("speed", "vx", "vy", "vz"),
    "steer": ("steer",),
    "wheel": ("wheel_left", "wheel_right"),
    "yaw_rate": ("wx", "wy", "wz"),
    "position": ("x", "y", "z"),
}


def default_kind(msgtype: str, topic: str = "") -> SensorKind | None:
    """Return the kind roamcal gives a topic of this type without a config (None: not read)."""
    msgtype = normalize_msgtype(msgtype)
    if msgtype == "geometry_msgs/msg/Vector3Stamped" and "mag" in topic.lower():
        return K.MAGNETOMETER
    return DEFAULT_KINDS.get(msgtype)


def sensor_name(topic: str) -> str:
    """Derive a config-friendly sensor name from a topic: ``/imu/data`` → ``imu_data``."""
    name = re.sub(r"[^A-Za-z0-9_]+", "_", topic).strip("_").lower()
    if not name:
        name = "sensor"
    if name[0].isdigit():
        name = f"s_{name}"
    return name


@dataclass(frozen=True)
class Wanted:
    """A topic selected for reading: the sensor it feeds and its config entry (if any)."""

    topic: str
    name: str
    kind: SensorKind
    sensor: SensorConfig | None = None


def select_topics(path: str, topics: dict[str, TopicInfo], config: Config | None) -> list[Wanted]:
    """Choose which topics of one log feed which sensors (by config, else by message type).

    A configured topic absent from this log is skipped (another LOG may carry it;
    :func:`roamcal.io.load_stream` reports sensors no log fed). A configured ``msgtype:`` that
    differs from the log's type is an error.
    """
    if config is None:
        out = []
        names: set[str] = set()
        for info in sorted(topics.values(), key=lambda i: i.topic):
            kind = default_kind(info.msgtype, info.topic)
            if kind is not None:
                name = base = sensor_name(info.topic)
                k = 2
                while name in names:
                    name, k = f"{base}_{k}", k + 1
                names.add(name)
                out.append(Wanted(info.topic, name, kind))
        return out
    out = []
    for name, sensor in config.sensors.items():
        if sensor.topic is None or sensor.topic not in topics:
            continue
        info = topics[sensor.topic]
        if sensor.msgtype and normalize_msgtype(sensor.msgtype) != info.msgtype:
            given = normalize_msgtype(sensor.msgtype)
            known = given in STANDARD_TYPES or given in (info.fielddefs or {})
            what = "" if known else " (a type neither defined in the log nor a standard one)"
            raise RosReadError(path, f"sensors.{name}.msgtype in the config is "
                                     f"{sensor.msgtype}{what}, but the topic carries "
                                     f"{info.msgtype}; fix or remove msgtype:", sensor.topic)
        _check_tf(path, info, name, sensor)
        out.append(Wanted(sensor.topic, name, sensor.kind, sensor))
    return out


def _check_tf(path: str, info: TopicInfo, name: str, sensor: SensorConfig) -> None:
    """Refuse tf frames on a topic that is not tf, and a tf pose sensor without its frames."""
    tf = info.msgtype == TF_MESSAGE
    if sensor.parent_frame is not None and not tf:
        raise RosReadError(path, f"sensors.{name}.parent_frame: the topic carries {info.msgtype}, "
                                 f"not {TF_MESSAGE}; parent_frame:/child_frame: apply to tf "
                                 f"topics only: remove them", info.topic)
    if tf and sensor.kind == K.POSE and sensor.parent_frame is None:
        raise RosReadError(path, f"sensors.{name}.parent_frame: missing: a pose from tf topic "
                                 f"{info.topic} needs parent_frame: and child_frame: (the chain "
                                 f"whose poses it reads, e.g. map and base_link)", info.topic)


def is_tf_pose(info: TopicInfo, want: Wanted) -> bool:
    """Tell whether a sensor reads its poses from a tf chain (not a column per field)."""
    return want.kind == K.POSE and info.msgtype == TF_MESSAGE


def read_topics(topics: dict[str, TopicInfo], wanted: list[Wanted]) -> list[str]:
    """Return the topics to read for these sensors: theirs, and tf_static for a tf pose sensor."""
    chosen = list(dict.fromkeys(w.topic for w in wanted))
    if any(is_tf_pose(topics[w.topic], w) for w in wanted):
        chosen += [t for t in sorted(topics) if topics[t].msgtype == TF_MESSAGE
                   and is_static_topic(t) and t not in chosen]
    return chosen


def _extractor(path: str, info: TopicInfo, want: Wanted, plan: cdr.Plan) -> tuple[Extractor, bool]:
    """Return the extractor for a topic and whether its values came from ``fields:``."""
    std = EXTRACTORS.get((info.msgtype, want.kind))
    fields = dict(want.sensor.fields) if want.sensor else {}
    if not fields:
        if std is None:
            names = sorted(p for p, d in plan.leaves.items() if d != "string")[:12]
            raise RosReadError(path, f"roamcal has no built-in reading of {info.msgtype} as "
                                     f"kind {want.kind.value}; map its fields in the config, e.g. "
                                     f"sensors.{want.name}.fields: {{column: field}} (fields: "
                                     f"{', '.join(names)})", info.topic)
        return std, False
    for col, fpath in fields.items():
        if not plan.has(fpath):
            names = sorted(p for p, d in plan.leaves.items() if d != "string")[:20]
            raise RosReadError(path, f"sensors.{want.name}.fields.{col}: {info.msgtype} has no "
                                     f"numeric field {fpath!r}; fields are {', '.join(names)}",
                               info.topic)
    values = dict(std.values) if std else {}
    var = {c: p for c, p in fields.items() if c.startswith("var_")}
    values.update({c: p for c, p in fields.items() if not c.startswith("var_")})
    spec = KIND_COLUMNS[want.kind]
    if not any(all(c in values for c in g) for g in spec.required):
        need = " or ".join("/".join(g) for g in spec.required)
        raise RosReadError(path, f"sensors.{want.name}.fields must name the columns {need} "
                                 f"for kind {want.kind.value}", info.topic)
    required = next(g for g in spec.required if all(c in values for c in g))
    req = {c: values[c] for c in required}
    opt = tuple(Group({c: p}) for c, p in values.items() if c not in req)
    covs = std.covariances if std and not var else ((Group(var),) if var else ())
    no_fix = std.no_fix if std else None
    return Extractor(req, optional=opt if not std else std.optional + opt, covariances=covs,
                     no_fix=no_fix), std is None


@dataclass(frozen=True)
class Prepared:
    """What reading one sensor from its topic needs: layout, extractor, field paths."""

    want: Wanted
    plan: cdr.Plan
    ext: Extractor
    custom: bool  # values came from fields: of a non-standard type (units: apply)
    has_header: bool
    paths: tuple[str, ...]


def prepare(path: str, info: TopicInfo, want: Wanted) -> Prepared:
    """Work out which fields a sensor reads from its topic (errors name the config key)."""
    plan = plan_for(path, info)
    ext, custom = _extractor(path, info, want, plan)
    has_header = plan.has("header.stamp.sec") and plan.has("header.stamp.nanosec")
    paths = tuple(dict.fromkeys([
        *ext.values.values(),
        *(p for g in (*ext.optional, *ext.covariances) for p in g.columns.values()),
        *(g.flag for g in (*ext.optional, *ext.covariances) if g.flag),
        *([ext.no_fix] if ext.no_fix else []),
        *(["header.stamp.sec", "header.stamp.nanosec"] if has_header else []),
    ]))
    return Prepared(want, plan, ext, custom, has_header, paths)


def topic_paths(preps: list[Prepared], topic: str) -> list[str]:
    """Union of the field paths every sensor of one topic reads."""
    return list(dict.fromkeys(p for prep in preps if prep.want.topic == topic
                              for p in prep.paths))
