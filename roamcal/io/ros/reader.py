"""ROS 1 bags and ROS 2 bag folders read through rosbags: topics, raw messages, then sensors.

rosbags' AnyReader opens the container and lists its connections; every chunk is decompressed
once, in one pass over the selected topics. The raw messages then go through the mapping
(:mod:`roamcal.io.ros.mapping`) and the column-wise builder (:mod:`roamcal.io.ros.build`).
rosbags' own errors (and the assertions, sqlite and decompressor errors a damaged bag raises
inside it) are translated here, at the boundary, into :class:`Ros1ReadError` (or its
:class:`BagIndexDamaged`, which :mod:`roamcal.io.ros1` recovers from) and :class:`Ros2ReadError`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from roamcal.config import Config
from roamcal.errors import LogReadError
from roamcal.io.errors import BagIndexDamaged, Ros1ReadError, Ros2ReadError
from roamcal.io.ros.build import build_all
from roamcal.io.ros.mapping import read_topics, select_topics
from roamcal.io.ros.types import (
    RawTopic,
    TopicInfo,
    TopicScan,
    blocks_from_bytes,
    normalize_msgtype,
    standard_typestore,
)
from roamcal.stream import SensorData


def _rosbags_errors() -> tuple[type[BaseException], ...]:
    """Exceptions rosbags and its decompressors raise on bad input."""
    import sqlite3
    import struct
    import zlib

    import apsw  # rosbags reads sqlite3 bags through it
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as Reader1Error
    from rosbags.rosbag2 import ReaderError as Reader2Error
    from rosbags.serde import SerdeError
    from rosbags.typesys import TypesysError

    return (apsw.Error, AnyReaderError, Reader1Error, Reader2Error, SerdeError, TypesysError,
            OSError, ValueError, EOFError, KeyError, IndexError, struct.error, zlib.error,
            RuntimeError, AssertionError, sqlite3.Error, OverflowError, MemoryError)


def open_bag(path: str, *, ros1: bool) -> Any:
    """Open a rosbags AnyReader with standard types as the default for logs without definitions."""
    from rosbags.highlevel import AnyReader

    return AnyReader([Path(path)], default_typestore=standard_typestore(ros1=ros1))


def _topics(reader: Any, ros1: bool) -> dict[str, tuple[TopicInfo, list[Any]]]:
    """Group a rosbags reader's connections by topic, with field definitions of each type."""
    defs = dict(reader.typestore.fielddefs)
    for name, value in standard_typestore(ros1=ros1).fielddefs.items():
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


def _bag_error(path: str, ros1: bool, err: BaseException) -> LogReadError:
    """Translate a rosbags failure into one line naming the file and what to do."""
    text = " ".join(str(err).split()) or type(err).__name__
    if ros1:
        if "index" in text.lower():
            return BagIndexDamaged(path, f"cannot read this ROS 1 bag: {text}; if the recording "
                                         f"was cut short, `rosbag reindex` rebuilds the index")
        return Ros1ReadError(path, f"cannot read this ROS 1 bag: {text}")
    return Ros2ReadError(path, f"cannot read this ROS 2 bag folder: {text}")


def read_bag(path: str, config: Config | None, *, ros1: bool) -> list[SensorData]:
    """Read a ROS 1 bag or ROS 2 bag folder through rosbags into sensors."""
    errors = _rosbags_errors()
    try:
        with open_bag(path, ros1=ros1) as reader:
            topics = _topics(reader, ros1)
            infos = {t: info for t, (info, _) in topics.items()}
            wanted = select_topics(path, infos, config)
            chosen = read_topics(infos, wanted)
            got: dict[str, tuple[list[bytes], list[int]]] = {t: ([], []) for t in chosen}
            conns = [c for t in chosen for c in topics[t][1]]
            n = 0
            try:  # one pass: every chunk is decompressed once, whatever the topic count
                for conn, t, data in reader.messages(conns) if conns else ():
                    if data is None or not isinstance(t, int):  # a damaged sqlite3 row
                        raise ValueError("a message without data or log time")
                    lists = got[conn.topic]
                    lists[0].append(data)
                    lists[1].append(t)
                    n += 1
            except errors as err:
                text = " ".join(str(err).split()) or type(err).__name__
                error = Ros1ReadError if ros1 else Ros2ReadError
                raise error(path, f"a chunk is corrupt or cut off after {n} messages "
                                  f"({text})") from err
            raws = {t: RawTopic(topics[t][0], blocks_from_bytes(*got[t])) for t in chosen}
    except LogReadError:
        raise
    except errors as err:
        raise _bag_error(path, ros1, err) from err
    return build_all(path, raws, wanted)


def scan_bag(path: str, *, ros1: bool) -> list[TopicScan]:
    """List a ROS 1/2 bag's topics with every message's log time (no decoding)."""
    errors = _rosbags_errors()
    try:
        with open_bag(path, ros1=ros1) as reader:
            topics = _topics(reader, ros1)
            stamps: dict[str, list[int]] = {t: [] for t in topics}
            indexes = [getattr(r, "indexes", None) for r in reader.readers] if ros1 else [None]
            if all(isinstance(i, dict) for i in indexes):  # ROS 1: times from the bag's index
                for conn in reader.connections:
                    stamps[conn.topic].extend(e.time for e in conn.owner.indexes[conn.id])
            else:
                for conn, t, _ in reader.messages():
                    if not isinstance(t, int):  # a damaged sqlite3 row
                        raise ValueError("a message without a log time")
                    stamps[conn.topic].append(t)
            return [TopicScan(info, np.asarray(stamps[topic], dtype=np.int64))
                    for topic, (info, _) in topics.items()]
    except errors as err:
        raise _bag_error(path, ros1, err) from err
