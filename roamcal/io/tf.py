"""Sensor frames of a log: its ``/tf_static`` (and ``/tf``) transforms and each topic's frame id.

``roamcal inspect --write-config`` places sensors from these: the transform chain from the base
frame to the ``header.frame_id`` of the sensor's messages. Only a few messages are decoded: every
tf2_msgs/TFMessage of ``/tf_static``, the ``/tf`` messages up to the point where every wanted
topic has shown its frame id, and the first message of each wanted topic.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from roamcal.errors import LogReadError
from roamcal.io import detect_format
from roamcal.io.ros.types import normalize_msgtype
from roamcal.io.tf_poses import TF_MESSAGE, is_static_topic, strip_frame

MAX_TF_MESSAGES = 50  # /tf messages read at most (dynamic transforms repeat)


@dataclass(frozen=True)
class Transform:
    """The child frame's pose in the parent frame (quaternion w, x, y, z; Hamilton)."""

    parent: str
    child: str
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]
    topic: str  # /tf_static or /tf


@dataclass
class LogFrames:
    """What a log says about its frames: transforms and each topic's header frame id."""

    transforms: list[Transform] = field(default_factory=list)
    frame_ids: dict[str, str] = field(default_factory=dict)  # topic -> header.frame_id


def _transforms(msg: Any, topic: str) -> list[Transform]:
    out = []
    for ts in msg.transforms:
        t, q = ts.transform.translation, ts.transform.rotation
        out.append(Transform(strip_frame(ts.header.frame_id), strip_frame(ts.child_frame_id),
                             (float(t.x), float(t.y), float(t.z)),
                             (float(q.w), float(q.x), float(q.y), float(q.z)), topic))
    return out


def _header_frame(data: bytes, ros1: bool) -> str | None:
    """Return header.frame_id of a serialized message that starts with a std_msgs/Header."""
    at = 12 if ros1 else 4 + 8  # ROS 1: seq, sec, nsec; CDR: encapsulation, sec, nanosec
    if len(data) < at + 4:
        return None
    (n,) = struct.unpack_from("<I", data, at)
    raw = data[at + 4:at + 4 + n]
    if len(raw) != n:
        return None
    return strip_frame(raw.rstrip(b"\0").decode("utf-8", "replace"))


def starts_with_header(msgdef: str) -> bool:
    """True when a message definition's first field is a std_msgs/Header."""
    for line in msgdef.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line or "=" in line:  # comments and constants take no place in the message
            continue
        if line.startswith("MSG:") or line.startswith("==="):
            return False
        return line.split()[0] in ("Header", "std_msgs/Header", "std_msgs/msg/Header")
    return False


def _mcap_frames(path: Path, topics: set[str], tf_messages: int = MAX_TF_MESSAGES) -> LogFrames:
    from mcap.reader import make_reader

    from roamcal.io.writer import typestore

    got = LogFrames()
    with path.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        if summary is None:
            return got
        schemas, channels = summary.schemas, summary.channels.values()
        tf = {c.topic for c in channels
              if c.schema_id in schemas and normalize_msgtype(schemas[c.schema_id].name)
              == TF_MESSAGE}
        headed = {c.topic for c in channels if c.topic in topics and c.schema_id in schemas
                  and starts_with_header(schemas[c.schema_id].data.decode("utf-8", "replace"))}

        def tf_of(channel: Any, data: bytes) -> list[Transform]:
            ros1 = channel.message_encoding == "ros1"
            store = typestore(1 if ros1 else 2)
            msg = (store.deserialize_ros1(data, TF_MESSAGE) if ros1
                   else store.deserialize_cdr(data, TF_MESSAGE))
            return _transforms(msg, channel.topic)

        static = [t for t in tf if is_static_topic(t)]
        for _, channel, message in reader.iter_messages(topics=static) if static else ():
            got.transforms.extend(tf_of(channel, message.data))
        dynamic = [t for t in tf if t not in static]
        wanted = headed | set(dynamic)
        n_tf = 0
        for _, channel, message in reader.iter_messages(topics=sorted(wanted)) if wanted else ():
            if channel.topic in dynamic:
                n_tf += 1
                if n_tf <= tf_messages:
                    got.transforms.extend(tf_of(channel, message.data))
            elif channel.topic not in got.frame_ids:
                frame = _header_frame(message.data, channel.message_encoding == "ros1")
                if frame is not None:
                    got.frame_ids[channel.topic] = frame
            if headed <= set(got.frame_ids) and (not dynamic or n_tf >= tf_messages):
                break
    return got


def _rosbags_frames(path: Path, topics: set[str], ros1: bool,
                    tf_messages: int = MAX_TF_MESSAGES) -> LogFrames:
    from roamcal.io.ros.reader import open_bag

    got = LogFrames()
    with open_bag(str(path), ros1=ros1) as reader:
        tf = [c for c in reader.connections if normalize_msgtype(c.msgtype) == TF_MESSAGE]
        static = [c for c in tf if is_static_topic(c.topic)]
        for conn, _, data in reader.messages(static) if static else ():  # [] would read all
            got.transforms.extend(_transforms(reader.deserialize(data, conn.msgtype), conn.topic))
        dynamic = [c for c in tf if not is_static_topic(c.topic)]
        for n, (conn, _, data) in enumerate(reader.messages(dynamic) if dynamic else ()):
            if n >= tf_messages:
                break
            got.transforms.extend(_transforms(reader.deserialize(data, conn.msgtype), conn.topic))
        for topic in sorted(topics):
            conns = [c for c in reader.connections if c.topic == topic]
            for conn, _, data in reader.messages(conns) if conns else ():
                header = getattr(reader.deserialize(data, conn.msgtype), "header", None)
                if header is not None and hasattr(header, "frame_id"):
                    got.frame_ids[topic] = strip_frame(header.frame_id)
                break
    return got


def read_frames(path: str | Path, topics: Iterable[str], tf_messages: int = MAX_TF_MESSAGES
                ) -> LogFrames:
    """Read a bag/MCAP's transforms and the header frame id of each of ``topics``.

    Of ``/tf`` only the first ``tf_messages`` messages are read (its links repeat).

    CSV logs have neither (empty result). A log whose frames cannot be decoded gives what was
    read before the failure: frames only help to place sensors, they never stop an inspect.
    """
    p = Path(path)
    fmt = detect_format(p)
    wanted = set(topics)
    try:
        if fmt == "mcap":
            return _mcap_frames(p, wanted, tf_messages)
        if fmt == "ros1":
            return _rosbags_frames(p, wanted, ros1=True, tf_messages=tf_messages)
        if fmt == "ros2":
            from roamcal.io.ros2 import bag_folder, mcap_files

            files = mcap_files(bag_folder(p))
            if files is None:
                return _rosbags_frames(bag_folder(p), wanted, ros1=False,
                                       tf_messages=tf_messages)
            out = LogFrames()
            for f in files:
                part = _mcap_frames(f, wanted, tf_messages)
                out.transforms.extend(part.transforms)
                for k, v in part.frame_ids.items():
                    out.frame_ids.setdefault(k, v)
            return out
    except LogReadError:
        raise
    except Exception:  # damaged or unusual logs: no frames, inspect goes on
        return LogFrames()
    return LogFrames()


def _leaves(defs: dict[str, Any], msgtype: str, prefix: str = "", depth: int = 0) -> list[str]:
    """Return the numeric field paths of a message type (``a.b``, ``c[0..2]``, ``d[]``)."""
    from rosbags.typesys.base import Nodetype

    if msgtype not in defs or depth > 8:
        return []
    out: list[str] = []
    for name, (node, detail) in defs[msgtype][1]:
        path = f"{prefix}{name}"
        if node == Nodetype.BASE:
            if detail[0] != "string":
                out.append(path)
        elif node == Nodetype.NAME:
            if detail not in ("std_msgs/msg/Header", "builtin_interfaces/msg/Time"):
                out.extend(_leaves(defs, detail, path + ".", depth + 1))
        elif node in (Nodetype.ARRAY, Nodetype.SEQUENCE):
            (inner, idetail), size = detail
            if inner == Nodetype.BASE and idetail[0] != "string":
                out.append(f"{path}[0..{size - 1}]" if node == Nodetype.ARRAY and size
                           else f"{path}[]")
    return out


def message_fields(path: str | Path, topics: Iterable[str]) -> dict[str, list[str]]:
    """Return the numeric field paths of each topic's message type, from the log's definitions.

    Paths are what a config's ``fields:`` takes; ``x[0..8]`` is a fixed array, ``x[]`` a
    sequence (index it, e.g. ``velocity[0]``). Topics whose definition is missing are left out.
    """
    from roamcal.io.ros.types import fielddefs_from_text

    p = Path(path)
    wanted = set(topics)
    out: dict[str, list[str]] = {}
    fmt = detect_format(p)
    try:
        if fmt == "mcap":
            from mcap.reader import make_reader

            with p.open("rb") as fh:
                summary = make_reader(fh).get_summary()
            if summary is None:
                return out
            for ch in summary.channels.values():
                sc = summary.schemas.get(ch.schema_id)
                if ch.topic in wanted and sc is not None:
                    msgtype = normalize_msgtype(sc.name)
                    defs = fielddefs_from_text(str(p), msgtype, sc.encoding,
                                               sc.data.decode("utf-8", "replace"),
                                               ros1=ch.message_encoding == "ros1")
                    out[ch.topic] = _leaves(defs, msgtype)
        elif fmt in ("ros1", "ros2"):
            from roamcal.io.ros.reader import open_bag

            folder = p
            if fmt == "ros2":
                from roamcal.io.ros2 import bag_folder

                folder = bag_folder(p)
            with open_bag(str(folder), ros1=fmt == "ros1") as reader:
                defs = dict(reader.typestore.fielddefs)
                for conn in reader.connections:
                    if conn.topic in wanted:
                        out[conn.topic] = _leaves(defs, normalize_msgtype(conn.msgtype))
    except LogReadError:
        raise
    except Exception:  # definitions only decorate a stub; never stop an inspect
        return out
    return out
