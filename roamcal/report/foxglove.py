"""estimate.mcap: the run's estimate in Foxglove's own schemas, to open beside the original log.

Every message is stamped (log time = publish time = message stamp) with the log's own clock,
the same as trajectory.csv's ``t``, so the file lines up with the log it came from. Frames:
``enu`` is the world frame (local East-North-Up at the datum, trajectory.csv's x, y, z),
``base_link`` the vehicle's base frame, and each sensor's frame is named after the sensor.

=================================  ===============================  =========================
topic                              schema (encoding)                one message per
=================================  ===============================  =========================
``/roamcal/pose``                  foxglove.PoseInFrame (protobuf)  trajectory row
``/roamcal/fix``                   foxglove.LocationFix             trajectory row with lat
``/roamcal/odom``                  nav_msgs/msg/Odometry (cdr)      trajectory row
``/roamcal/tf``                    foxglove.FrameTransform          trajectory row (enu →
                                                                    base_link)
``/roamcal/tf_static``             foxglove.FrameTransforms         run (base_link → sensor)
``/roamcal/gnss/<sensor>/fix``     foxglove.LocationFix             GNSS fix read
``/roamcal/residuals/<sensor>``    roamcal.residual.<kind> (json)   residual (per reading)
=================================  ===============================  =========================

Attitude-only runs have no position: poses, transforms and odometry carry the orientation at
the origin, ``/roamcal/fix`` is left out. Variances that are not estimated (orientation,
velocity; position in attitude-only runs) are written as -1 on the diagonal of the Odometry
covariances (sensor_msgs' convention for "no estimate"); its twist is the estimated velocity
in base_link, its angular rate is not estimated (0). The sensor frames come in one
FrameTransforms message, so Foxglove still has them all after a seek (it replays the last
message of each topic). Residuals are JSON with a JSON schema, the encoding Foxglove's Plot
panel reads field by field (``/roamcal/residuals/gnss.whitened.e``); foxglove has no scalar
protobuf schema, and KeyValuePair values are strings, which do not plot. Residuals keep 7
significant digits (float32's, as residuals.csv).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from roamcal import __version__
from roamcal.config import Config
from roamcal.fsutil import atomic_open
from roamcal.geometry import rpy_to_matrix
from roamcal.io.writer import typestore
from roamcal.solution import SensorResiduals, Solution
from roamcal.stream import MeasurementStream

WORLD_FRAME = "enu"
BASE_FRAME = "base_link"
POSE_TOPIC = "/roamcal/pose"
FIX_TOPIC = "/roamcal/fix"
ODOM_TOPIC = "/roamcal/odom"
TF_TOPIC = "/roamcal/tf"
TF_STATIC_TOPIC = "/roamcal/tf_static"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
#: Colour of GNSS fixes the robust kernel down-weighted (others keep the panel's colour).
DOWNWEIGHTED_RGBA = (1.0, 0.5, 0.0, 1.0)


def gnss_fix_topic(sensor: str) -> str:
    """Return the topic of a GNSS sensor's measured fixes."""
    return f"/roamcal/gnss/{sensor}/fix"


def residual_topic(sensor: str) -> str:
    """Return the topic of a sensor's residuals."""
    return f"/roamcal/residuals/{sensor}"


# ----------------------------------------------------------------------------- time


def stamps_ns(table: pd.DataFrame) -> np.ndarray:
    """Return a table's stamps as int64 ns: ``t_ns`` if present, else ``t`` (s) split exactly.

    ``t * 1e9`` in float64 would round epoch stamps to 256 ns; splitting off whole seconds
    first keeps them as trajectory.csv prints them.
    """
    if "t_ns" in table.columns:
        return table["t_ns"].to_numpy(dtype=np.int64)
    t = table["t"].to_numpy(dtype=float)
    whole = np.floor(t)
    return whole.astype(np.int64) * 1_000_000_000 + np.round((t - whole) * 1e9).astype(np.int64)


def _sec_nsec(t_ns: np.ndarray) -> tuple[list[int], list[int]]:
    sec, nsec = np.divmod(np.asarray(t_ns, dtype=np.int64), 1_000_000_000)
    return sec.tolist(), nsec.tolist()


# ----------------------------------------------------------------------------- writer


class _Channels:
    """One MCAP writer for protobuf, ROS 2 CDR and JSON channels; messages go out time-sorted.

    mcap-protobuf-support's and mcap-ros2-support's writers each own a whole file (the ROS 2
    one with the ``ros2`` profile, which allows CDR only), so both kinds of channel are put on
    one plain mcap writer: protobuf schemas through mcap_protobuf's ``register_schema``, the
    Odometry through the log writers' ROS 2 typestore (roamcal.io.writer.typestore: rosbags'
    ``generate_msgdef`` and ``serialize_cdr``).
    """

    def __init__(self, fh: Any) -> None:
        from mcap.writer import CompressionType, Writer

        self.writer = Writer(fh, compression=CompressionType.ZSTD)
        self.writer.start(profile="", library=f"roamcal {__version__}")
        self._schemas: dict[Any, int] = {}
        self._stamps: list[np.ndarray] = []
        self._channels: list[np.ndarray] = []
        self._data: list[bytes] = []

    def protobuf(self, topic: str, message_class: Any) -> int:
        """Register a protobuf channel; return its id."""
        from mcap_protobuf.schema import register_schema

        if message_class not in self._schemas:
            self._schemas[message_class] = register_schema(self.writer, message_class)
        return self.writer.register_channel(topic, "protobuf", self._schemas[message_class])

    def ros2(self, topic: str, msgtype: str) -> int:
        """Register a ROS 2 CDR channel with its ros2msg schema; return its id."""
        if msgtype not in self._schemas:
            msgdef, _ = typestore(2).generate_msgdef(msgtype, ros_version=2)
            self._schemas[msgtype] = self.writer.register_schema(msgtype, "ros2msg",
                                                                 msgdef.encode())
        return self.writer.register_channel(topic, "cdr", self._schemas[msgtype])

    def json(self, topic: str, name: str, schema: dict[str, Any]) -> int:
        """Register a JSON channel with a JSON schema; return its id."""
        data = json.dumps(schema).encode()
        key = (name, data)
        if key not in self._schemas:
            self._schemas[key] = self.writer.register_schema(name, "jsonschema", data)
        return self.writer.register_channel(topic, "json", self._schemas[key])

    def add(self, channel_id: int, t_ns: np.ndarray, data: list[bytes]) -> None:
        """Queue one channel's messages (stamps in ns)."""
        self._stamps.append(np.asarray(t_ns, dtype=np.int64))
        self._channels.append(np.full(len(data), channel_id, dtype=np.int64))
        self._data.extend(data)

    def finish(self) -> int:
        """Write the queued messages in time order, then the index; return how many."""
        if self._data:
            stamps = np.concatenate(self._stamps)
            channels = np.concatenate(self._channels)
            order = np.argsort(stamps, kind="stable")
            seq: dict[int, int] = {}
            add, data = self.writer.add_message, self._data
            for i, t, c in zip(order.tolist(), stamps[order].tolist(),
                               channels[order].tolist(), strict=True):
                seq[c] = seq.get(c, -1) + 1
                add(channel_id=c, log_time=t, data=data[i], publish_time=t, sequence=seq[c])
        self.writer.finish()
        return len(self._data)


# ----------------------------------------------------------------------------- trajectory


def _has(table: pd.DataFrame, cols: str) -> bool:
    return set(cols.split()) <= set(table.columns)


def _column(table: pd.DataFrame, name: str, default: float = math.nan) -> np.ndarray:
    if name in table.columns:
        return table[name].to_numpy(dtype=float)
    return np.full(len(table), default)


def _positions(traj: pd.DataFrame) -> np.ndarray:
    """Return (n, 3) positions in ENU, zeros where the run estimated none (attitude-only)."""
    xyz = np.column_stack([_column(traj, c) for c in "xyz"])
    return np.where(np.isfinite(xyz), xyz, 0.0)


def _quats_xyzw(traj: pd.DataFrame) -> np.ndarray:
    return traj[["qx", "qy", "qz", "qw"]].to_numpy(dtype=float)


def _poses(ch: _Channels, traj: pd.DataFrame, t_ns: np.ndarray) -> None:
    """Queue /roamcal/pose and /roamcal/tf (enu → base_link), one message per row."""
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

    sec, nsec = _sec_nsec(t_ns)
    p, q = _positions(traj).tolist(), _quats_xyzw(traj).tolist()
    poses, tfs = [], []
    for s, ns, (x, y, z), (qx, qy, qz, qw) in zip(sec, nsec, p, q, strict=True):
        pose = PoseInFrame(frame_id=WORLD_FRAME)
        pose.timestamp.seconds, pose.timestamp.nanos = s, ns
        pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = x, y, z
        o = pose.pose.orientation
        o.x, o.y, o.z, o.w = qx, qy, qz, qw
        poses.append(pose.SerializeToString())
        tf = FrameTransform(parent_frame_id=WORLD_FRAME, child_frame_id=BASE_FRAME)
        tf.timestamp.CopyFrom(pose.timestamp)
        tf.translation.CopyFrom(pose.pose.position)
        tf.rotation.CopyFrom(o)
        tfs.append(tf.SerializeToString())
    ch.add(ch.protobuf(POSE_TOPIC, PoseInFrame), t_ns, poses)
    ch.add(ch.protobuf(TF_TOPIC, FrameTransform), t_ns, tfs)


def _location_fixes(t_ns: np.ndarray, lla: np.ndarray, sigma: np.ndarray, frame_id: str,
                    flagged: np.ndarray | None = None) -> list[bytes]:
    """Return serialized LocationFix messages; ``sigma`` (n, 3) is E, N, U in m (NaN: unknown)."""
    from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix

    known = np.isfinite(sigma).all(axis=1)
    var = np.where(known[:, None], sigma ** 2, 0.0)
    cov_type = np.where(known, LocationFix.DIAGONAL_KNOWN, LocationFix.UNKNOWN).tolist()
    flags = (np.zeros(len(t_ns), dtype=bool) if flagged is None else flagged).tolist()
    sec, nsec = _sec_nsec(t_ns)
    out = []
    for s, ns, (lat, lon, alt), (ve, vn, vu), ct, flag in zip(
            sec, nsec, lla.tolist(), var.tolist(), cov_type, flags, strict=True):
        fix = LocationFix(frame_id=frame_id, latitude=lat, longitude=lon, altitude=alt,
                          position_covariance=[ve, 0.0, 0.0, 0.0, vn, 0.0, 0.0, 0.0, vu],
                          position_covariance_type=ct)
        fix.timestamp.seconds, fix.timestamp.nanos = s, ns
        if flag:
            fix.color.r, fix.color.g, fix.color.b, fix.color.a = DOWNWEIGHTED_RGBA
        out.append(fix.SerializeToString())
    return out


def _fix_track(ch: _Channels, traj: pd.DataFrame, t_ns: np.ndarray) -> None:
    """Queue /roamcal/fix: the base's lat/lon/alt with the ENU position sigmas."""
    from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix

    if not _has(traj, "lat lon alt"):
        return
    lla = traj[["lat", "lon", "alt"]].to_numpy(dtype=float)
    keep = np.isfinite(lla).all(axis=1)
    if not keep.any():
        return
    sigma = np.column_stack([_column(traj, f"sigma_{a}") for a in "xyz"])
    ch.add(ch.protobuf(FIX_TOPIC, LocationFix), t_ns[keep],
           _location_fixes(t_ns[keep], lla[keep], sigma[keep], BASE_FRAME))


def _covariance(var3: np.ndarray) -> np.ndarray:
    """Return (n, 36) row-major 6×6 covariances: ``var3`` (n, 3) on the first block, -1 after."""
    cov = np.zeros((len(var3), 6, 6))
    idx = np.arange(3)
    cov[:, idx, idx] = var3
    cov[:, idx + 3, idx + 3] = -1.0
    return cov.reshape(len(var3), 36)


def _odometry(ch: _Channels, traj: pd.DataFrame, t_ns: np.ndarray) -> None:
    """Queue /roamcal/odom: nav_msgs/Odometry, pose in enu, twist in base_link."""
    store = typestore(2)
    types = store.types
    header_t, time_t = types["std_msgs/msg/Header"], types["builtin_interfaces/msg/Time"]
    point_t, quat_t = types["geometry_msgs/msg/Point"], types["geometry_msgs/msg/Quaternion"]
    vec_t, pose_t = types["geometry_msgs/msg/Vector3"], types["geometry_msgs/msg/Pose"]
    twist_t = types["geometry_msgs/msg/Twist"]
    pwc_t = types["geometry_msgs/msg/PoseWithCovariance"]
    twc_t = types["geometry_msgs/msg/TwistWithCovariance"]
    odom_t = types[ODOMETRY_TYPE]

    quats = _quats_xyzw(traj)
    v_world = np.column_stack([_column(traj, f"v{a}") for a in "xyz"])
    v_known = np.isfinite(v_world).all(axis=1)
    v_base = Rotation.from_quat(quats).inv().apply(np.where(v_known[:, None], v_world, 0.0))
    sigma = np.column_stack([_column(traj, f"sigma_{a}") for a in "xyz"])
    pos_known = np.isfinite(_column(traj, "x"))[:, None]
    pose_cov = _covariance(np.where(pos_known & np.isfinite(sigma), sigma ** 2, -1.0))
    twist_cov = _covariance(np.full((len(traj), 3), -1.0))  # no velocity sigmas: unknown
    sec, nsec = _sec_nsec(t_ns)
    out = []
    for i, (s, ns, p, q, v) in enumerate(zip(sec, nsec, _positions(traj).tolist(),
                                             quats.tolist(), v_base.tolist(), strict=True)):
        msg = odom_t(
            header=header_t(stamp=time_t(sec=s, nanosec=ns), frame_id=WORLD_FRAME),
            child_frame_id=BASE_FRAME,
            pose=pwc_t(pose=pose_t(position=point_t(x=p[0], y=p[1], z=p[2]),
                                   orientation=quat_t(x=q[0], y=q[1], z=q[2], w=q[3])),
                       covariance=pose_cov[i]),
            twist=twc_t(twist=twist_t(linear=vec_t(x=v[0], y=v[1], z=v[2]),
                                      angular=vec_t(x=0.0, y=0.0, z=0.0)),
                        covariance=twist_cov[i]))
        out.append(bytes(store.serialize_cdr(msg, ODOMETRY_TYPE)))
    ch.add(ch.ros2(ODOM_TOPIC, ODOMETRY_TYPE), t_ns, out)


# ----------------------------------------------------------------------------- sensors


def sensor_frames(solution: Solution, config: Config) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Return per sensor its frame in base_link: (translation m, quaternion x, y, z, w).

    The GNSS antenna's translation is its estimated ``lever_arm`` and an IMU's rotation its
    estimated ``rotation_rpy`` (Rz·Ry·Rx, as the models use); the rest is the config's
    ``position`` / ``rotation_rpy``.
    """
    out = {}
    for name, sc in config.sensors.items():
        xyz = np.asarray(sc.position, dtype=float)
        rpy = np.asarray(sc.rotation_rpy, dtype=float)
        for p in solution.params:
            if p.sensor == name and p.name == "lever_arm":
                xyz = np.asarray(p.value, dtype=float)
            elif p.sensor == name and p.name == "rotation_rpy":
                rpy = np.asarray(p.value, dtype=float)
        out[name] = (xyz, Rotation.from_matrix(rpy_to_matrix(rpy)).as_quat())
    return out


def _static_frames(ch: _Channels, solution: Solution, config: Config, t0_ns: int) -> None:
    """Queue /roamcal/tf_static: one FrameTransforms with base_link → every sensor."""
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms

    frames = sensor_frames(solution, config)
    if not frames:
        return
    msg = FrameTransforms()
    (sec,), (nsec,) = _sec_nsec(np.array([t0_ns]))
    for name, (xyz, q) in frames.items():
        tf = msg.transforms.add(parent_frame_id=BASE_FRAME, child_frame_id=name)
        tf.timestamp.seconds, tf.timestamp.nanos = sec, nsec
        tf.translation.x, tf.translation.y, tf.translation.z = xyz.tolist()
        tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = q.tolist()
    ch.add(ch.protobuf(TF_STATIC_TOPIC, FrameTransforms), np.array([t0_ns]),
           [msg.SerializeToString()])


def _gnss_fixes(ch: _Channels, stream: MeasurementStream, solution: Solution) -> None:
    """Queue each GNSS sensor's measured fixes (with their sigmas), down-weighted ones coloured."""
    from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix

    from roamcal.report.plotdata import gnss_fixes

    for name, fixes in gnss_fixes(stream, solution, solution.datum).items():
        if not _has(fixes, "lat lon alt") or fixes.empty:
            continue
        table = stream[name].table
        sigma = np.sqrt(np.column_stack([_column(table, f"var_{a}") for a in "enu"]))
        t_ns = fixes["t_ns"].to_numpy(dtype=np.int64)
        data = _location_fixes(t_ns, fixes[["lat", "lon", "alt"]].to_numpy(dtype=float), sigma,
                               name, fixes["downweighted"].to_numpy(dtype=bool))
        ch.add(ch.protobuf(gnss_fix_topic(name), LocationFix), t_ns, data)


# ----------------------------------------------------------------------------- residuals


def residual_schema(res: SensorResiduals) -> dict[str, Any]:
    """Return the JSON schema of one sensor's residual messages (units in the descriptions)."""
    def group(what: str, unit: bool) -> dict[str, Any]:
        return {"type": "object", "description": what, "properties": {
            c: {"type": ["number", "null"], "description": u if unit else "sigmas"}
            for c, u in zip(res.components, res.units, strict=True)}}

    return {
        "title": f"roamcal.residual.{res.kind}", "type": "object",
        "description": f"{res.sensor}: residual = prediction - reading, per component",
        "properties": {
            "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"},
                                                           "nsec": {"type": "integer"}}},
            "residual": group("prediction - reading, in the component's unit", True),
            "whitened": group("residual / sigma (~N(0, 1) when the noise setting fits)", False),
            "whitened_norm": {"type": ["number", "null"],
                              "description": "norm of the whitened residual over components"},
            "downweighted": {"type": "boolean", "description": "robust kernel reduced it"},
            "outlier": {"type": "boolean", "description": "rejected before the solve"},
        },
    }


def _seven_digits(a: np.ndarray) -> np.ndarray:
    """Round to 7 significant digits (float32's, as residuals.csv keeps): short JSON numbers."""
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = 10.0 ** (6 - np.floor(np.log10(np.abs(a))))
        rounded = np.round(a * scale) / scale
    return np.where(np.isfinite(rounded), rounded, a)


def _finite_or_none(a: np.ndarray) -> list[list[float | None]]:
    a = _seven_digits(a)
    obj = a.astype(object)
    obj[~np.isfinite(a)] = None
    return obj.tolist()


def _flag(table: pd.DataFrame, name: str) -> list[bool]:
    if name in table.columns:
        return table[name].to_numpy(dtype=bool).tolist()
    return [False] * len(table)


def residual_messages(res: SensorResiduals) -> Iterator[dict[str, Any]]:
    """Yield one JSON-ready message per reading of a sensor's residual table."""
    table, comps = res.table, res.components
    raw = table.loc[:, list(comps)].to_numpy(dtype=float)
    white = np.column_stack([_column(table, f"w_{c}") for c in comps])
    norm = np.sqrt(np.sum(white ** 2, axis=1))
    sec, nsec = _sec_nsec(table["t_ns"].to_numpy(dtype=np.int64))
    for s, ns, r, w, n, d, o in zip(sec, nsec, _finite_or_none(raw), _finite_or_none(white),
                                    _finite_or_none(norm[:, None]), _flag(table, "downweighted"),
                                    _flag(table, "outlier"), strict=True):
        yield {"timestamp": {"sec": s, "nsec": ns}, "residual": dict(zip(comps, r, strict=True)),
               "whitened": dict(zip(comps, w, strict=True)), "whitened_norm": n[0],
               "downweighted": d, "outlier": o}


def _residuals(ch: _Channels, solution: Solution) -> None:
    """Queue one JSON residual channel per sensor."""
    dumps = json.JSONEncoder(allow_nan=False, separators=(",", ":")).encode
    for name, res in solution.residuals.items():
        if res.table.empty or not res.components:
            continue
        schema = residual_schema(res)
        data = [dumps(m).encode() for m in residual_messages(res)]
        ch.add(ch.json(residual_topic(name), schema["title"], schema),
               res.table["t_ns"].to_numpy(dtype=np.int64), data)


# ----------------------------------------------------------------------------- entry point


def _metadata(solution: Solution) -> dict[str, str]:
    """Return the file's metadata record: version, frame names and the datum of ``enu``."""
    meta = {"version": __version__, "world_frame": WORLD_FRAME, "base_frame": BASE_FRAME}
    if solution.datum is not None:
        meta.update(datum_lat=repr(solution.datum.lat), datum_lon=repr(solution.datum.lon),
                    datum_alt=repr(solution.datum.alt))
    return meta


def write_estimate_mcap(path: str | Path, solution: Solution,
                        stream: MeasurementStream | None, config: Config) -> Path | None:
    """Write estimate.mcap atomically; return its path (None without trajectory rows).

    ``stream`` (the log's measurements) adds the GNSS fix channels; without it they are left
    out. Stamps before 1970 (a CSV clock with negative times) cannot be MCAP log times.
    """
    traj = solution.trajectory
    if traj.empty or not _has(traj, "t qw qx qy qz"):
        return None
    t_ns = stamps_ns(traj)
    if t_ns.min() < 0:
        return None
    with atomic_open(path, "wb") as fh:
        ch = _Channels(fh)
        ch.writer.add_metadata("roamcal", _metadata(solution))
        _poses(ch, traj, t_ns)
        _fix_track(ch, traj, t_ns)
        _odometry(ch, traj, t_ns)
        _static_frames(ch, solution, config, int(t_ns[0]))
        if stream is not None:
            _gnss_fixes(ch, stream, solution)
        _residuals(ch, solution)
        ch.finish()
    return Path(path)


__all__ = ["BASE_FRAME", "WORLD_FRAME", "gnss_fix_topic",
           "residual_topic", "sensor_frames", "write_estimate_mcap"]
