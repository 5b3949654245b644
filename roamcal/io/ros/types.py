"""ROS message types and raw messages: the records every ROS format reader hands on.

A reader lists a log's topics as :class:`TopicInfo` (type, count, rosbags field definitions),
and gathers each selected topic's serialized messages as :class:`Block` rows (or, when it
decodes while reading, as :class:`Part` columns) in a :class:`RawTopic`. Definitions come from
the log itself (ros1msg, ros2msg or ros2idl text), with the standard types rosbags ships (ROS 1
Noetic, ROS 2 Humble) as the fallback for logs recorded without them.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from roamcal.io import cdr
from roamcal.io.errors import RosReadError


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
class TopicScan:
    """A topic's summary for ``roamcal inspect``: its info and the log time of every message."""

    info: TopicInfo
    log_ns: np.ndarray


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


def standard_typestore(*, ros1: bool) -> Any:
    """Return a new rosbags typestore of the standard types (ROS 1 Noetic or ROS 2 Humble)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)


def topic_typestore(info: TopicInfo) -> Any:
    """Build a rosbags typestore holding the topic's type (for the per-message fallback)."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.EMPTY)
    store.register(info.fielddefs or {})
    return store


def fielddefs_from_text(path: str, msgtype: str, encoding: str, text: str, *, ros1: bool
                        ) -> dict[str, Any]:
    """Parse a log's message definition (ros1msg, ros2msg or ros2idl text) into field defs.

    An empty definition falls back to the standard types rosbags ships (ROS 1 Noetic or ROS 2
    Humble), so logs recorded without definitions still read standard messages.
    """
    from rosbags.typesys import TypesysError, get_types_from_idl, get_types_from_msg

    base = dict(standard_typestore(ros1=ros1).fielddefs)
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
        raise RosReadError(path, f"cannot parse the definition of {msgtype} ({err})") from err


def plan_for(path: str, info: TopicInfo) -> cdr.Plan:
    """Compile the column-wise layout of a topic's type from the log's definitions."""
    defs = info.fielddefs or {}
    try:
        return cdr.compile_plan(defs, info.msgtype)
    except cdr.DecodeError as err:
        raise RosReadError(path, f"the log carries no complete definition of message type "
                                 f"{info.msgtype} ({err}), and it is not a standard ROS type; "
                                 f"record with definitions (MCAP, ROS 2 bag >= Iron)",
                           info.topic) from err
