"""ROS messages into sensor tables: type → kind mapping, field extraction, stamps, drops.

Format readers (:mod:`roamcal.io.mcap`, :mod:`~roamcal.io.ros1`, :mod:`~roamcal.io.ros2`) list
a log's topics (:class:`TopicInfo`), ask :func:`select_topics` which to read, gather each
selected topic's raw serialized messages as :class:`RawTopic` blocks, and hand them to
:func:`build_sensor`. Decoding is column-wise (:mod:`roamcal.io.cdr`) with a per-message
rosbags fallback, so the same code serves ROS 2 CDR and ROS 1 serialization.

Time: the header stamp by default; the log (receive) time where the header stamp is zero, the
type has no header, or the config says ``stamp: log``. Values: standard ROS messages are SI
(magnetic field in tesla). Rows with non-finite values and NavSatFix NO_FIX rows are dropped and
counted; unknown or all-zero covariances become NaN variances (no ``var_`` columns when no row
has one), so the graph uses the config's or the kind's default noise.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from roamcal.config import Config, SensorConfig
from roamcal.errors import LogReadError
from roamcal.io import cdr
from roamcal.stream import (
    KIND_COLUMNS,
    DropCounts,
    SensorData,
    SensorKind,
    Source,
    count_order_problems,
)
from roamcal.units import factor, field_factor

K = SensorKind


def normalize_msgtype(name: str) -> str:
    """Return a message type as ``pkg/msg/Type`` (ROS 1 and MCAP ros1 schemas omit ``msg``)."""
    parts = name.strip().split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name.strip()


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a log: type, how many messages, their definition and serialization."""

    topic: str
    msgtype: str
    count: int
    ros1: bool = False  # ROS 1 serialization (else CDR)
    fielddefs: dict[str, Any] | None = None  # rosbags field definitions, including msgtype's


@dataclass(frozen=True)
class Block:
    """Messages of one topic and one byte length: rows of ``data``, with log times and order."""

    data: np.ndarray  # (n, length) uint8, possibly a strided view
    log_ns: np.ndarray  # (n,) int64
    idx: np.ndarray  # (n,) int64 arrival index within the topic


@dataclass(frozen=True)
class Part:
    """Messages of one block already decoded into columns (readers that stream decode early)."""

    cols: dict[str, np.ndarray]
    log_ns: np.ndarray
    idx: np.ndarray


@dataclass
class RawTopic:
    """A topic's messages as gathered by a reader: serialized blocks and/or decoded parts."""

    info: TopicInfo
    blocks: list[Block] = field(default_factory=list)
    parts: list[Part] = field(default_factory=list)

    @property
    def count(self) -> int:
        """Number of messages gathered."""
        return sum(len(b.log_ns) for b in (*self.blocks, *self.parts))


def blocks_from_bytes(datas: list[bytes], log_ns: Iterable[int], start: int = 0) -> list[Block]:
    """Group raw messages by length into blocks (one join per length; order kept by index)."""
    if not datas:
        return []
    t = np.fromiter(log_ns, dtype=np.int64, count=len(datas))
    lengths = np.fromiter(map(len, datas), dtype=np.int64, count=len(datas))
    order = np.arange(start, start + len(datas), dtype=np.int64)
    out: list[Block] = []
    uniq = np.unique(lengths)
    for length in uniq:
        if len(uniq) == 1:
            sel, chosen = slice(None), datas
        else:
            sel = np.flatnonzero(lengths == length)
            chosen = [datas[i] for i in sel]
        buf = np.frombuffer(b"".join(chosen), dtype=np.uint8)
        out.append(Block(buf.reshape(len(chosen), int(length)), t[sel], order[sel]))
    return out


# --- message type → columns -------------------------------------------------------------------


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

EXTRACTORS_TYPES = frozenset(t for t, _ in EXTRACTORS)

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
            known = given in EXTRACTORS_TYPES or given in (info.fielddefs or {})
            what = "" if known else " (a type neither defined in the log nor a standard one)"
            raise LogReadError(path, f"sensors.{name}.msgtype in the config is "
                                     f"{sensor.msgtype}{what}, but the topic carries "
                                     f"{info.msgtype}; fix or remove msgtype:", sensor.topic)
        out.append(Wanted(sensor.topic, name, sensor.kind, sensor))
    return out


# --- decoding -------------------------------------------------------------------------------


def plan_for(path: str, info: TopicInfo) -> cdr.Plan:
    """Compile the column-wise layout of a topic's type from the log's definitions."""
    defs = info.fielddefs or {}
    try:
        return cdr.compile_plan(defs, info.msgtype)
    except cdr.DecodeError as err:
        raise LogReadError(path, f"the log carries no complete definition of message type "
                                 f"{info.msgtype} ({err}), and it is not a standard ROS type; "
                                 f"record with definitions (MCAP, ROS 2 bag >= Iron)",
                           info.topic) from err


def _typestore(info: TopicInfo) -> Any:
    """Build a rosbags typestore holding the topic's type (for the per-message fallback)."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.EMPTY)
    store.register(info.fielddefs or {})
    return store


def _get(obj: Any, path: str) -> float:
    """Follow a field path (``a.b``, ``v[0]``) through a deserialized message."""
    for part in re.findall(r"[^.\[\]]+|\[\d+\]", path):
        if part.startswith("["):
            i = int(part[1:-1])
            if i >= len(obj):
                return float("nan")
            obj = obj[i]
        else:
            obj = getattr(obj, part)
    return float(obj)


def _fallback(path: str, info: TopicInfo, block: Block, paths: list[str], store: Any
              ) -> dict[str, np.ndarray]:
    """Decode a block message by message with rosbags (types the column decoder cannot do)."""
    from rosbags.serde import SerdeError

    deser = store.deserialize_ros1 if info.ros1 else store.deserialize_cdr
    out = {p: np.empty(len(block.log_ns)) for p in paths}
    for i, row in enumerate(block.data):
        try:
            msg = deser(row.tobytes(), info.msgtype)
            for p in paths:
                out[p][i] = _get(msg, p)
        except (SerdeError, ValueError, IndexError, AttributeError, TypeError) as err:
            raise LogReadError(path, f"message {int(block.idx[i])} cannot be decoded as "
                                     f"{info.msgtype} ({err}); the log is corrupt",
                               info.topic) from err
    return out


class BlockDecoder:
    """Decode blocks of one topic into columns: column-wise, else message by message."""

    def __init__(self, path: str, info: TopicInfo, plan: cdr.Plan, paths: list[str]) -> None:
        self.path, self.info, self.plan, self.paths = path, info, plan, paths
        self.store: Any = None

    def __call__(self, block: Block) -> Part:
        try:
            cols = cdr.decode_block(self.plan, block.data, self.paths, ros1=self.info.ros1)
            cols = {p: np.array(c, dtype=np.float64) for p, c in cols.items()}
        except cdr.DecodeError:
            self.store = self.store or _typestore(self.info)
            cols = _fallback(self.path, self.info, block, self.paths, self.store)
        return Part(cols, block.log_ns, block.idx)


def decode(path: str, raw: RawTopic, paths: list[str], plan: cdr.Plan
           ) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Decode field paths of every message into float64 columns, in arrival order; log times.

    Each block is copied out right after decoding, while its bytes are still in cache.
    """
    decoder = BlockDecoder(path, raw.info, plan, paths)
    parts = [*raw.parts, *(decoder(b) for b in raw.blocks)]
    if not parts:
        return {p: np.empty(0) for p in paths}, np.empty(0, dtype=np.int64)
    cols = {p: np.concatenate([part.cols[p] for part in parts]) for p in paths}
    idx = np.concatenate([part.idx for part in parts])
    log_ns = np.concatenate([part.log_ns for part in parts])
    if len(idx) > 1 and not (np.diff(idx) > 0).all():
        order = np.argsort(idx, kind="stable")
        log_ns = log_ns[order]
        cols = {p: c[order] for p, c in cols.items()}
    return cols, log_ns


# --- building a sensor ---------------------------------------------------------------------


def _extractor(path: str, info: TopicInfo, want: Wanted, plan: cdr.Plan) -> tuple[Extractor, bool]:
    """Return the extractor for a topic and whether its values came from ``fields:``."""
    std = EXTRACTORS.get((info.msgtype, want.kind))
    fields = dict(want.sensor.fields) if want.sensor else {}
    if not fields:
        if std is None:
            names = sorted(p for p, d in plan.leaves.items() if d != "string")[:12]
            raise LogReadError(path, f"roamcal has no built-in reading of {info.msgtype} as "
                                     f"kind {want.kind.value}; map its fields in the config, e.g. "
                                     f"sensors.{want.name}.fields: {{column: field}} (fields: "
                                     f"{', '.join(names)})", info.topic)
        return std, False
    for col, fpath in fields.items():
        if not plan.has(fpath):
            names = sorted(p for p, d in plan.leaves.items() if d != "string")[:20]
            raise LogReadError(path, f"sensors.{want.name}.fields.{col}: {info.msgtype} has no "
                                     f"numeric field {fpath!r}; fields are {', '.join(names)}",
                               info.topic)
    values = dict(std.values) if std else {}
    var = {c: p for c, p in fields.items() if c.startswith("var_")}
    values.update({c: p for c, p in fields.items() if not c.startswith("var_")})
    spec = KIND_COLUMNS[want.kind]
    if not any(all(c in values for c in g) for g in spec.required):
        need = " or ".join("/".join(g) for g in spec.required)
        raise LogReadError(path, f"sensors.{want.name}.fields must name the columns {need} "
                                 f"for kind {want.kind.value}", info.topic)
    required = next(g for g in spec.required if all(c in values for c in g))
    req = {c: values[c] for c in required}
    opt = tuple(Group({c: p}) for c, p in values.items() if c not in req)
    covs = std.covariances if std and not var else ((Group(var),) if var else ())
    no_fix = std.no_fix if std else None
    return Extractor(req, optional=opt if not std else std.optional + opt, covariances=covs,
                     no_fix=no_fix), std is None


def _group_valid(cols: dict[str, np.ndarray], group: Group, variance: bool) -> np.ndarray:
    """Rows where a group's values are usable."""
    arr = np.column_stack([cols[p] for p in group.columns.values()])
    ok = np.isfinite(arr).all(axis=1)
    if variance:
        ok &= (arr >= 0).all(axis=1) & (arr > 0).any(axis=1)
    elif len(group.columns) > 1:
        ok &= (arr != 0).any(axis=1)
    if group.flag is not None:
        ok &= cols[group.flag] != group.unknown
    return ok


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


def _stamps(prep: Prepared, cols: dict[str, np.ndarray], log_ns: np.ndarray, drops: DropCounts,
            warnings: list[str], label: str) -> np.ndarray:
    """Header stamps, or log times where the stamp is zero, missing or not wanted."""
    want = prep.want
    n = len(log_ns)
    if not prep.has_header or (want.sensor is not None and want.sensor.stamp == "log"):
        drops.log_time_used = n
        return log_ns.copy()
    # float64 holds int32 sec and uint32 nanosec exactly
    t = (cols["header.stamp.sec"].astype(np.int64) * 1_000_000_000
         + cols["header.stamp.nanosec"].astype(np.int64))
    zero = t == 0
    drops.log_time_used = int(zero.sum())
    if drops.log_time_used:
        warnings.append(f"{label}: {drops.log_time_used} of {n} messages have a zero header "
                        f"stamp; used their log time")
    return np.where(zero, log_ns, t)


def _kept_rows(ext: Extractor, cols: dict[str, np.ndarray], n: int, drops: DropCounts,
               warnings: list[str], label: str) -> np.ndarray:
    """Rows to keep: drop NavSatFix NO_FIX and non-finite values, counting both."""
    keep = np.ones(n, dtype=bool)
    if ext.no_fix:
        no_fix = cols[ext.no_fix] < 0
        drops.no_fix = int(no_fix.sum())
        keep &= ~no_fix
    finite = np.ones(n, dtype=bool)
    for p in ext.values.values():
        finite &= np.isfinite(cols[p])
    drops.nonfinite = int((keep & ~finite).sum())
    if drops.nonfinite:
        warnings.append(f"{label}: dropped {drops.nonfinite} of {n} messages with NaN/inf values")
    if drops.no_fix:
        warnings.append(f"{label}: dropped {drops.no_fix} of {n} fixes with status NO_FIX")
    return keep & finite


def _columns(ext: Extractor, cols: dict[str, np.ndarray], keep: np.ndarray, drops: DropCounts,
             warnings: list[str], label: str) -> dict[str, np.ndarray]:
    """Value, optional and variance columns of the kept rows (unknown ones NaN or absent)."""
    table = {col: cols[p][keep] for col, p in ext.values.items()}
    for group in ext.optional:
        ok = _group_valid(cols, group, variance=False)[keep]
        if ok.any():
            for col, p in group.columns.items():
                table[col] = np.where(ok, cols[p][keep], np.nan)
    default_cov = np.zeros(int(keep.sum()), dtype=bool)
    for group in ext.covariances:
        ok = _group_valid(cols, group, variance=True)[keep]
        default_cov |= ~ok
        if ok.any():
            for col, p in group.columns.items():
                value = cols[p][keep]
                table[col] = np.where(ok & (value > 0), value, np.nan)
    if ext.covariances:
        drops.default_covariance = int(default_cov.sum())
        if drops.default_covariance:
            warnings.append(f"{label}: {drops.default_covariance} of {len(default_cov)} messages "
                            f"carry no usable covariance (zero or unknown); the config's or the "
                            f"kind's default noise is used for them")
    return table


def build_sensor(path: str, info: TopicInfo, prep: Prepared, cols: dict[str, np.ndarray],
                 log_ns: np.ndarray) -> SensorData:
    """Turn a topic's decoded columns into one sensor's table, counting and fixing problems."""
    want = prep.want
    drops = DropCounts(read=len(log_ns))
    warnings: list[str] = []
    label = f"{want.name} ({info.topic})"
    t = _stamps(prep, cols, log_ns, drops, warnings, label)
    keep = _kept_rows(prep.ext, cols, len(log_ns), drops, warnings, label)
    t = t[keep]
    table = {"t_ns": t, **_columns(prep.ext, cols, keep, drops, warnings, label)}
    units = _apply_units(table, info, want, prep.custom)
    drops.out_of_order, drops.duplicate_stamps = count_order_problems(t)
    if drops.out_of_order:
        warnings.append(f"{label}: {drops.out_of_order} stamps go back in time; sorted")
    return SensorData(name=want.name, kind=want.kind, table=pd.DataFrame(table),
                      source=Source(path, info.topic, info.msgtype), drops=drops,
                      warnings=warnings, units=units)


def _apply_units(table: dict[str, np.ndarray], info: TopicInfo, want: Wanted,
                 custom: bool) -> dict[str, str]:
    """Convert columns to roamcal's units in place; return the non-SI units kept."""
    given = dict(want.sensor.units) if want.sensor else {}
    units: dict[str, str] = {}
    if want.kind == K.MAGNETOMETER:
        if info.msgtype == "sensor_msgs/msg/MagneticField":
            target = given.get("mag", "T")
            scale = field_factor("T", target)
            units["mag"] = target
        else:
            scale = 1.0
            if "mag" in given:
                units["mag"] = given["mag"]
        if scale != 1.0:
            for axis in "xyz":
                table[f"mag_{axis}"] = table[f"mag_{axis}"] * scale
                if f"var_mag_{axis}" in table:
                    table[f"var_mag_{axis}"] = table[f"var_mag_{axis}"] * scale**2
    if custom:
        for key, unit in given.items():
            if key == "mag":
                continue
            f = factor(key, unit)
            for col in UNIT_COLUMNS.get(key, ()):
                if col in table and f != 1.0:
                    table[col] = table[col] * f
                    if f"var_{col}" in table:
                        table[f"var_{col}"] = table[f"var_{col}"] * f**2
    return units


def build_all(path: str, raws: dict[str, RawTopic], wanted: list[Wanted],
              preps: list[Prepared] | None = None) -> list[SensorData]:
    """Build every selected sensor of one log, decoding each topic once."""
    if preps is None:
        preps = [prepare(path, raws[w.topic].info, w) for w in wanted]
    decoded = {}
    for topic, raw in raws.items():
        plan = next(p.plan for p in preps if p.want.topic == topic)
        decoded[topic] = decode(path, raw, topic_paths(preps, topic), plan)
    return [build_sensor(path, raws[p.want.topic].info, p, *decoded[p.want.topic])
            for p in preps]


# --- definitions ---------------------------------------------------------------------------


def fielddefs_from_text(path: str, msgtype: str, encoding: str, text: str, *, ros1: bool
                        ) -> dict[str, Any]:
    """Parse a log's message definition (ros1msg, ros2msg or ros2idl text) into field defs.

    An empty definition falls back to the standard types rosbags ships (ROS 1 Noetic or ROS 2
    Humble), so logs recorded without definitions still read standard messages.
    """
    from rosbags.typesys import (
        Stores,
        TypesysError,
        get_types_from_idl,
        get_types_from_msg,
        get_typestore,
    )

    base = dict(get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE).fielddefs)
    try:
        if not text.strip():
            return base
        if encoding.endswith("idl"):
            sep = "=" * 80 + "\n"
            typs: dict[str, Any] = {}
            if text.startswith(f"{sep}IDL: "):
                for chunk in text.split(sep)[1:]:
                    typs.update(get_types_from_idl(chunk.split("\n", 1)[1]))
            else:
                typs.update(get_types_from_idl(text))
            return {**base, **typs}
        return {**base, **get_types_from_msg(text, msgtype)}
    except (TypesysError, ValueError, KeyError, IndexError) as err:
        raise LogReadError(path, f"cannot parse the definition of {msgtype} ({err})") from err


# --- rosbags-backed readers (ROS 1 bags, ROS 2 bag folders) ----------------------------------


@dataclass(frozen=True)
class TopicScan:
    """A topic's summary for ``roamcal inspect``: its info and the log time of every message."""

    info: TopicInfo
    log_ns: np.ndarray


def _rosbags_errors() -> tuple[type[BaseException], ...]:
    """Exceptions rosbags and its decompressors raise on bad input."""
    import struct
    import zlib

    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as Reader1Error
    from rosbags.rosbag2 import ReaderError as Reader2Error
    from rosbags.serde import SerdeError
    from rosbags.typesys import TypesysError

    return (AnyReaderError, Reader1Error, Reader2Error, SerdeError, TypesysError, OSError,
            ValueError, EOFError, KeyError, IndexError, struct.error, zlib.error, RuntimeError)


def _open_anyreader(path: str, ros1: bool) -> Any:
    """Open a rosbags AnyReader with standard types as the default for logs without definitions."""
    from pathlib import Path

    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    return AnyReader([Path(path)], default_typestore=store)


def _rosbags_topics(reader: Any, ros1: bool) -> dict[str, tuple[TopicInfo, list[Any]]]:
    """Group a rosbags reader's connections by topic, with field definitions of each type."""
    from rosbags.typesys import Stores, get_typestore

    defs = dict(reader.typestore.fielddefs)
    fallback = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE).fielddefs
    for name, value in fallback.items():
        defs.setdefault(name, value)
    out: dict[str, tuple[TopicInfo, list[Any]]] = {}
    for conn in reader.connections:
        msgtype = normalize_msgtype(conn.msgtype)
        if conn.topic in out:
            info, conns = out[conn.topic]
            out[conn.topic] = (TopicInfo(conn.topic, info.msgtype, info.count + conn.msgcount,
                                         ros1, defs), [*conns, conn])
        else:
            out[conn.topic] = (TopicInfo(conn.topic, msgtype, conn.msgcount, ros1, defs), [conn])
    return out


def _check_file(path: str, ros1: bool) -> None:
    """Reject empty files and files that are not ROS 1 bags before rosbags sees them."""
    from pathlib import Path

    p = Path(path)
    if not ros1 or p.is_dir():
        return
    try:
        with p.open("rb") as fh:
            head = fh.read(13)
    except OSError as err:
        raise LogReadError(path, f"cannot open ({err.strerror})") from err
    if not head:
        raise LogReadError(path, "the file is empty; expected a ROS 1 bag")
    if head != b"#ROSBAG V2.0\n":
        raise LogReadError(path, "not a ROS 1 bag (it does not start with '#ROSBAG V2.0')")


def _bag_error(path: str, ros1: bool, err: BaseException) -> LogReadError:
    """Translate a rosbags failure into one line naming the file and what to do."""
    text = " ".join(str(err).split()) or type(err).__name__
    if ros1:
        damaged = "index" in text.lower()
        hint = "; if the recording was cut short, `rosbag reindex` rebuilds the index"
        out = LogReadError(path, f"cannot read this ROS 1 bag: {text}{hint if damaged else ''}")
        out.index_damaged = damaged  # type: ignore[attr-defined]  # ros1.read recovers these
        return out
    return LogReadError(path, f"cannot read this ROS 2 bag folder: {text}")


def read_with_rosbags(path: str, config: Config | None, *, ros1: bool) -> list[SensorData]:
    """Read a ROS 1 bag or ROS 2 bag folder through rosbags into sensors."""
    _check_file(path, ros1)
    errors = _rosbags_errors()
    try:
        with _open_anyreader(path, ros1) as reader:
            topics = _rosbags_topics(reader, ros1)
            infos = {t: info for t, (info, _) in topics.items()}
            wanted = select_topics(path, infos, config)
            chosen = list(dict.fromkeys(w.topic for w in wanted))
            got: dict[str, tuple[list[bytes], list[int]]] = {t: ([], []) for t in chosen}
            conns = [c for t in chosen for c in topics[t][1]]
            n = 0
            try:  # one pass: every chunk is decompressed once, whatever the topic count
                for conn, t, data in reader.messages(conns) if conns else ():
                    lists = got[conn.topic]
                    lists[0].append(data)
                    lists[1].append(t)
                    n += 1
            except errors as err:
                text = " ".join(str(err).split()) or type(err).__name__
                raise LogReadError(path, f"a chunk is corrupt or cut off after {n} messages "
                                         f"({text})") from err
            raws = {t: RawTopic(topics[t][0], blocks_from_bytes(*got[t])) for t in chosen}
    except LogReadError:
        raise
    except errors as err:
        raise _bag_error(path, ros1, err) from err
    return build_all(path, raws, wanted)


def scan_with_rosbags(path: str, *, ros1: bool) -> list[TopicScan]:
    """List a ROS 1/2 bag's topics with every message's log time (no decoding)."""
    _check_file(path, ros1)
    errors = _rosbags_errors()
    try:
        with _open_anyreader(path, ros1) as reader:
            topics = _rosbags_topics(reader, ros1)
            stamps: dict[str, list[int]] = {t: [] for t in topics}
            indexes = [getattr(r, "indexes", None) for r in reader.readers] if ros1 else [None]
            if all(isinstance(i, dict) for i in indexes):  # ROS 1: times from the bag's index
                for conn in reader.connections:
                    stamps[conn.topic].extend(e.time for e in conn.owner.indexes[conn.id])
            else:
                for conn, t, _ in reader.messages():
                    stamps[conn.topic].append(t)
            return [TopicScan(info, np.asarray(stamps[topic], dtype=np.int64))
                    for topic, (info, _) in topics.items()]
    except errors as err:
        raise _bag_error(path, ros1, err) from err
