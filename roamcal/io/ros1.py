"""ROS 1 bags (uncompressed, bz2 or lz4 chunks) into sensors, through rosbags.

ROS 1 serialization is packed little-endian, so :mod:`roamcal.io.cdr` decodes the fixed-layout
types column-wise here too; the bag's own message definitions describe every type.

A bag cut short (the recorder killed, the disk full) has no index at its end, and rosbags'
reader needs that index (its failure arrives as :class:`~roamcal.io.errors.BagIndexDamaged`).
Such a bag is read front to back instead, chunk by chunk, with
rosbags' own record-header parser and decompressors, keeping every message before the damage.
"""

from __future__ import annotations

import io
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from roamcal.config import Config
from roamcal.io.errors import BagIndexDamaged, Ros1ReadError
from roamcal.io.ros.build import build_all
from roamcal.io.ros.mapping import read_topics, select_topics
from roamcal.io.ros.reader import read_bag, scan_bag
from roamcal.io.ros.types import (
    RawTopic,
    TopicInfo,
    TopicScan,
    blocks_from_bytes,
    fielddefs_from_text,
    normalize_msgtype,
)
from roamcal.stream import SensorData


@dataclass
class _Recovered:
    """Connections and messages found by a front-to-back read, and where it stopped."""

    topics: dict[int, tuple[str, str, str]] = field(default_factory=dict)  # topic, type, def
    data: dict[int, tuple[list[bytes], list[int]]] = field(default_factory=dict)
    stopped_at: int | None = None
    reason: str = ""


def _connection(rec: Any, header: Any, src: Any, got: _Recovered) -> None:
    """Read a connection record's data (itself a header) and remember the connection."""
    data = rec.Header.read(src)
    conn = header.get_uint32("conn")
    if conn not in got.topics:
        got.topics[conn] = (rec.normalize(header.get_string("topic")),
                            normalize_msgtype(data.get_string("type")),
                            data.get_string("message_definition"))


def _chunk_records(rec: Any, data: bytes, got: _Recovered, keep: bool) -> None:
    """Collect the connections and messages inside one decompressed chunk."""
    src = io.BytesIO(data)
    while src.tell() < len(data):
        header = rec.Header.read(src)
        op = header.get_uint8("op")
        if op == rec.RecordType.CONNECTION:
            _connection(rec, header, src, got)
        elif op == rec.RecordType.MSGDATA:
            body = rec.read_bytes(src, rec.read_uint32(src))
            conn, stamp = header.get_uint32("conn"), header.get_time("time")
            lists = got.data.setdefault(conn, ([], []))  # both lists grow together
            lists[0].append(body if keep else b"")
            lists[1].append(stamp)
        else:
            src.seek(rec.read_uint32(src), io.SEEK_CUR)


def _recover(path: Path, keep: bool = True) -> _Recovered:
    """Read a bag without its index, chunk by chunk, until the file ends or breaks."""
    from rosbags.rosbag1 import reader as rec

    got = _Recovered()
    size = path.stat().st_size
    with path.open("rb") as src:
        src.readline()  # the magic, checked before
        pos = src.tell()
        try:
            header = rec.Header.read(src, rec.RecordType.BAGHEADER)
            src.seek(rec.read_uint32(src), io.SEEK_CUR)
            while (pos := src.tell()) < size:
                header = rec.Header.read(src)
                op = header.get_uint8("op")
                if op == rec.RecordType.CHUNK:
                    compression = header.get_string("compression")
                    raw = rec.read_bytes(src, rec.read_uint32(src))
                    _chunk_records(rec, rec.decompressors[compression](raw), got, keep)
                elif op == rec.RecordType.CONNECTION:
                    _connection(rec, header, src, got)
                else:
                    src.seek(rec.read_uint32(src), io.SEEK_CUR)
                if src.tell() > size:
                    raise EOFError("the last record is cut off")
        except (rec.ReaderError, struct.error, KeyError, OSError, ValueError, EOFError,
                RuntimeError, AssertionError, IndexError, OverflowError, MemoryError) as err:
            got.stopped_at = pos
            got.reason = " ".join(str(err).split()) or type(err).__name__
    return got


def _recovered_topics(path: str, got: _Recovered, defs: bool
                      ) -> dict[str, tuple[TopicInfo, list[int]]]:
    """Group recovered connections by topic."""
    out: dict[str, tuple[TopicInfo, list[int]]] = {}
    for conn, (topic, msgtype, text) in got.topics.items():
        count = len(got.data.get(conn, ([], []))[1])
        fd = fielddefs_from_text(path, msgtype, "ros1msg", text, ros1=True) if defs else None
        if topic in out:
            info, conns = out[topic]
            out[topic] = (TopicInfo(topic, info.msgtype, info.count + count, True,
                                    info.fielddefs), [*conns, conn])
        else:
            out[topic] = (TopicInfo(topic, msgtype, count, True, fd), [conn])
    return out


def _warning(path: Path, got: _Recovered) -> str:
    """Say how much of a damaged bag was read."""
    n = sum(len(t) for _, t in got.data.values())
    last = max((max(t) for _, t in got.data.values() if t), default=None)
    when = f", up to log time {last * 1e-9:.3f} s" if last is not None else ""
    where = (f"it breaks at byte {got.stopped_at} of {path.stat().st_size} ({got.reason})"
             if got.stopped_at is not None else "it has no index")
    return (f"{path}: the bag's index is missing or damaged (a recording cut short?); "
            f"{where}; recovered {n} messages read chunk by chunk{when}")


def _read_recovered(path: Path, config: Config | None) -> list[SensorData]:
    """Import what a bag without a usable index holds, with a warning saying where it stopped."""
    got = _recover(path)
    if not got.data:
        raise Ros1ReadError(str(path), f"the bag's index is missing or damaged and no messages "
                                       f"could be recovered ({got.reason or 'no chunks'})")
    spath = str(path)
    topics = _recovered_topics(spath, got, defs=True)
    infos = {t: i for t, (i, _) in topics.items()}
    wanted = select_topics(spath, infos, config)
    raws = {}
    for topic in read_topics(infos, wanted):
        info, conns = topics[topic]
        pairs = sorted(((t, d) for c in conns for d, t in zip(*got.data.get(c, ([], [])),
                                                                  strict=True)),
                       key=lambda x: x[0]) if len(conns) > 1 else None
        if pairs is None:
            datas, stamps = got.data.get(conns[0], ([], []))
        else:
            stamps, datas = [p[0] for p in pairs], [p[1] for p in pairs]
        raws[topic] = RawTopic(info, blocks_from_bytes(list(datas), list(stamps)))
    sensors = build_all(spath, raws, wanted)
    if sensors:
        sensors[0].warnings.append(_warning(path, got))
    return sensors


def _check_file(path: Path) -> None:
    """Reject empty files and files that are not ROS 1 bags before rosbags sees them."""
    if path.is_dir():
        return
    try:
        with path.open("rb") as fh:
            head = fh.read(13)
    except OSError as err:
        raise Ros1ReadError(str(path), f"cannot open ({err.strerror})") from err
    if not head:
        raise Ros1ReadError(str(path), "the file is empty; expected a ROS 1 bag")
    if head != b"#ROSBAG V2.0\n":
        raise Ros1ReadError(str(path), "not a ROS 1 bag (it does not start with '#ROSBAG V2.0')")


def read(path: Path, config: Config | None) -> list[SensorData]:
    """Read the configured (or all recognised) topics of a ROS 1 bag."""
    _check_file(path)
    try:
        return read_bag(str(path), config, ros1=True)
    except BagIndexDamaged:
        pass
    return _read_recovered(path, config)


def scan(path: Path, warnings: list[str] | None = None) -> list[TopicScan]:
    """List a ROS 1 bag's topics with their log times."""
    _check_file(path)
    try:
        return scan_bag(str(path), ros1=True)
    except BagIndexDamaged:
        pass
    got = _recover(path, keep=False)
    if not got.data:
        raise Ros1ReadError(str(path), f"the bag's index is missing or damaged and no messages "
                                       f"could be recovered ({got.reason or 'no chunks'})")
    if warnings is not None:
        warnings.append(_warning(path, got))
    out = []
    for info, conns in _recovered_topics(str(path), got, defs=False).values():
        t = np.sort(np.concatenate([np.asarray(got.data.get(c, ([], []))[1], np.int64)
                                    for c in conns]))
        out.append(TopicScan(info, t))
    return out
