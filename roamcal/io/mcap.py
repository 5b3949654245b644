"""MCAP files (ROS 2 CDR or ROS 1 messages) into sensors, at close to the speed of reading them.

The mcap library reads the container: header, summary (schemas, channels, chunk indexes) and
each Chunk record. mcap's own message iterator builds a Python object per message (about 140k
messages/s here), so inside a chunk we only walk the record headers and keep, per channel, the
byte offsets of its messages; runs of equal-length, evenly spaced messages become zero-copy
strided 2-D views that :mod:`roamcal.io.cdr` decodes column-wise. Files without a summary (or a
cut-off end) are read linearly with mcap's StreamReader, keeping what precedes the damage.
"""

from __future__ import annotations

import io
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from roamcal.config import Config
from roamcal.io.errors import McapReadError
from roamcal.io.ros.build import BlockDecoder, build_all
from roamcal.io.ros.mapping import is_tf_pose, prepare, read_topics, select_topics, topic_paths
from roamcal.io.ros.types import (
    Block,
    Part,
    RawTopic,
    TopicInfo,
    TopicScan,
    blocks_from_bytes,
    fielddefs_from_text,
    normalize_msgtype,
)
from roamcal.stream import SensorData

_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE = 0x03, 0x04, 0x05
_MSG_HEAD = struct.Struct("<BQHIQ")  # opcode, record length, channel, sequence, log time
_REC_HEAD = struct.Struct("<BQ")
_DATA_OFFSET = 31  # opcode 1 + length 8 + channel 2 + sequence 4 + log time 8 + publish time 8


@dataclass
class _Channel:
    """A channel's topic and definition, and the message blocks gathered so far."""

    topic: str
    msgtype: str
    encoding: str  # cdr | ros1 | other
    schema_encoding: str
    schema_text: str
    blocks: list[Block] = field(default_factory=list)
    count: int = 0
    decoder: BlockDecoder | None = None  # set when blocks are decoded as soon as read
    parts: list[Part] = field(default_factory=list)

    def add(self, block: Block) -> None:
        """Keep a block, or its decoded columns (freeing the chunk bytes early)."""
        if self.decoder is None:
            self.blocks.append(block)
        else:
            self.parts.append(self.decoder(block))


@dataclass
class _Gathered:
    """Everything read from one file: channels by id, and warnings (truncation)."""

    channels: dict[int, _Channel] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    stopped: str = ""  # where and why a linear read stopped early


def _channel(schema: Any, channel: Any) -> _Channel:
    """Describe an mcap Channel (and its Schema) record."""
    name = normalize_msgtype(schema.name) if schema is not None else "(no schema)"
    text = bytes(schema.data).decode("utf-8", "replace") if schema is not None else ""
    enc = schema.encoding if schema is not None else ""
    return _Channel(channel.topic, name, channel.message_encoding, enc, text)


def _decompress(path: str, chunk: Any, offset: int) -> bytes:
    """Return a chunk's records, uncompressed and CRC-checked."""
    from mcap import stream_reader

    try:
        if chunk.compression == "":
            data = chunk.data
            if len(data) != chunk.uncompressed_size:
                raise EOFError
        elif chunk.compression == "zstd" and stream_reader.zstandard is not None:
            data = stream_reader.zstandard.decompress(chunk.data, chunk.uncompressed_size)
        elif chunk.compression == "lz4" and stream_reader.lz4 is not None:
            data = stream_reader.lz4.decompress(chunk.data)
        else:
            raise McapReadError(path, f"chunk at byte {offset} uses compression "
                                      f"{chunk.compression!r}, which roamcal cannot decompress")
    except EOFError:
        raise
    except McapReadError:
        raise
    except Exception as err:
        raise McapReadError(path, f"chunk at byte {offset} is corrupt (cannot decompress: "
                                  f"{err})") from err
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise McapReadError(path, f"chunk at byte {offset} is corrupt (CRC mismatch); the file "
                                  f"is damaged")
    return data


def _run_length(data: bytes, start: int, end: int, stride: int, length: int, cid: int) -> int:
    """Count the message records of one channel and length that follow evenly from ``start``.

    Checked in growing windows through zero-copy strided views of the opcode, length and
    channel fields, so a chunk of one topic is walked in a few numpy calls, not a Python loop.
    """
    total, window = 0, 64
    while True:
        first = start + total * stride
        room = (end - first - _DATA_OFFSET) // stride + 1 if end - first >= _DATA_OFFSET else 0
        k = min(window, room)
        if k <= 0:
            return total
        ops = np.ndarray((k,), np.uint8, data, first, (stride,))
        lens = np.ndarray((k,), "<u8", data, first + 1, (stride,))
        chans = np.ndarray((k,), "<u2", data, first + 9, (stride,))
        good = (ops == _OP_MESSAGE) & (lens == length) & (chans == cid)
        ok = int(k if good.all() else np.argmin(good))
        total += ok
        if ok < k or k < window:
            return total
        window *= 4


class _Offsets:
    """Record offsets and lengths of one channel's messages in a chunk: single ints and runs."""

    __slots__ = ("lengths", "pieces", "pos")

    def __init__(self) -> None:
        self.pos: list[int] = []
        self.lengths: list[int] = []
        self.pieces: list[tuple[np.ndarray, np.ndarray]] = []

    def add_run(self, start: int, stride: int, count: int, length: int) -> None:
        self.flush()
        self.pieces.append((start + stride * np.arange(count, dtype=np.int64),
                            np.full(count, length, np.int64)))

    def flush(self) -> None:
        if self.pos:
            self.pieces.append((np.asarray(self.pos, np.int64),
                                np.asarray(self.lengths, np.int64)))
            self.pos, self.lengths = [], []

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        self.flush()
        if len(self.pieces) == 1:
            return self.pieces[0]
        return (np.concatenate([p for p, _ in self.pieces]),
                np.concatenate([n for _, n in self.pieces]))


def _walk_chunk(path: str, data: bytes, offset: int, got: _Gathered,
                wanted: set[int] | None, keep_data: bool) -> None:
    """Collect the message offsets of each wanted channel in one chunk's records."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Schema

    per: dict[int, _Offsets] = {}
    schemas: dict[int, Any] = {}
    pos, end = 0, len(data)
    unpack_msg, unpack_rec = _MSG_HEAD.unpack_from, _REC_HEAD.unpack_from
    prev, misses = (-1, -1, -1), 0  # last message record (offset, length, channel)
    try:
        while pos < end:
            if end - pos >= 31:
                op, length, cid, _, _ = unpack_msg(data, pos)
            else:
                op, length = unpack_rec(data, pos)
            nxt = pos + 9 + length
            if nxt > end:
                raise ValueError("record runs past the end of the chunk")
            if op == _OP_MESSAGE:
                keep = wanted is None or cid in wanted
                if keep:
                    offs = per.get(cid)
                    if offs is None:
                        offs = per[cid] = _Offsets()
                    offs.pos.append(pos)
                    offs.lengths.append(length)
                if misses < 8 and prev[1] == length and prev[2] == cid and \
                        prev[0] + 9 + length == pos:
                    run = _run_length(data, nxt, end, 9 + length, length, cid)
                    if run:
                        if keep:
                            offs.add_run(nxt, 9 + length, run, length)
                        nxt += run * (9 + length)
                    if run < 16:
                        misses += 1
                    prev = (nxt - 9 - length, length, cid)
                else:
                    prev = (pos, length, cid)
            elif op == _OP_SCHEMA:
                rec = Schema.read(ReadDataStream(io.BytesIO(data[pos + 9:nxt])))
                schemas[rec.id] = rec
            elif op == _OP_CHANNEL:
                rec = Channel.read(ReadDataStream(io.BytesIO(data[pos + 9:nxt])))
                if rec.id not in got.channels:
                    got.channels[rec.id] = _channel(schemas.get(rec.schema_id), rec)
            pos = nxt
    except (struct.error, ValueError, UnicodeDecodeError) as err:
        raise McapReadError(path, f"chunk at byte {offset} is corrupt ({err})") from err
    for cid, offs in per.items():
        ch = got.channels.get(cid)
        if ch is None:
            raise McapReadError(path, f"chunk at byte {offset} has messages of unknown "
                                      f"channel {cid}; the file is corrupt")
        positions, lens = offs.arrays()
        try:
            t = _gather_u8(data, positions + 15)
        except ValueError as err:
            raise McapReadError(path, f"chunk at byte {offset}: {err}", ch.topic) from None
        _add_blocks(ch, data, positions, lens - 22, t, keep_data)


#: Log times are uint64 in MCAP but int64 ns in roamcal's tables.
_MAX_LOG_NS = 2**63


def _gather_u8(data: bytes, at: np.ndarray) -> np.ndarray:
    """Read little-endian uint64 values at byte offsets (the log times of message records).

    Raises ValueError for a time at or past 2^63 ns (the year 2262), which int64 cannot hold.
    """
    if len(at) > 1 and (np.diff(at) == at[1] - at[0]).all() and at[1] > at[0]:
        raw = np.ndarray((len(at),), "<u8", data, int(at[0]), (int(at[1] - at[0]),))
    elif len(at) == 1:
        raw = np.ndarray((1,), "<u8", data, int(at[0]))
    else:
        buf = np.frombuffer(data, np.uint8)
        raw = buf[at[:, None] + np.arange(8)].view("<u8")[:, 0]
    if len(raw) and int(raw.max()) >= _MAX_LOG_NS:
        raise ValueError(f"a message's log time is {int(raw.max())} ns, at or past 2^63 ns "
                         f"(the year 2262): the clock or the bytes are corrupt")
    return raw.astype(np.int64)


def _add_blocks(ch: _Channel, data: bytes, pos: np.ndarray, lengths: np.ndarray,
                t: np.ndarray, keep_data: bool) -> None:
    """Append a chunk's messages of one channel as blocks (strided views where spacing allows)."""
    n = len(pos)
    idx = np.arange(ch.count, ch.count + n, dtype=np.int64)
    ch.count += n
    if not keep_data:
        ch.blocks.append(Block(np.empty((n, 0), np.uint8), t, idx))
        return
    first = int(lengths[0])
    if (lengths == first).all() and (n == 1 or (np.diff(pos) == pos[1] - pos[0]).all()):
        stride = int(pos[1] - pos[0]) if n > 1 else first + _DATA_OFFSET
        view = np.ndarray((n, first), dtype=np.uint8, buffer=data,
                          offset=int(pos[0]) + _DATA_OFFSET, strides=(stride, 1))
        ch.add(Block(view, t, idx))
        return
    for length in np.unique(lengths):
        sel = np.flatnonzero(lengths == length)
        m = int(length)
        joined = b"".join([data[p + _DATA_OFFSET:p + _DATA_OFFSET + m] for p in pos[sel].tolist()])
        rows = np.frombuffer(joined, dtype=np.uint8).reshape(len(sel), m)
        ch.add(Block(rows, t[sel], idx[sel]))


def _open(path: str) -> Any:
    """Open a file, rejecting empty and non-MCAP files with one clear message."""
    p = Path(path)
    try:
        size = p.stat().st_size
        fh = p.open("rb")
    except OSError as err:
        raise McapReadError(path, f"cannot open ({err.strerror})") from err
    if size == 0:
        fh.close()
        raise McapReadError(path, "the file is empty; expected an MCAP log")
    head = fh.read(8)
    fh.seek(0)
    if head != b"\x89MCAP0\r\n":
        fh.close()
        raise McapReadError(path, "not an MCAP file (its first bytes are not the MCAP magic)")
    return fh


def _summary(fh: Any) -> Any:
    """Return the file's summary, or None when it has none or its end is damaged."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    try:
        summary = make_reader(fh).get_summary()
    except (McapError, struct.error, OSError, ValueError, UnicodeDecodeError):
        return None
    if summary is None or not summary.chunk_indexes:
        return None
    return summary


def _gather(path: str, select: Any, keep_data: bool = True) -> _Gathered:
    """Read the file; ``select(channels) -> set of ids | None`` picks channels to keep."""
    with _open(path) as fh:
        summary = _summary(fh)
        if summary is not None:
            return _gather_indexed(path, fh, summary, select, keep_data)
        fh.seek(0)
        got = _gather_linear(path, fh, select, keep_data)
    if got.warnings and not any(ch.count for ch in got.channels.values()):
        raise McapReadError(path, f"no messages can be read: the file is {got.stopped}, "
                                  f"before its first complete chunk")
    return got


def _gather_indexed(path: str, fh: Any, summary: Any, select: Any, keep_data: bool) -> _Gathered:
    """Read the chunks the summary indexes that hold wanted channels."""
    from mcap.data_stream import ReadDataStream
    from mcap.exceptions import McapError
    from mcap.records import Chunk

    got = _Gathered()
    for cid, channel in summary.channels.items():
        got.channels[cid] = _channel(summary.schemas.get(channel.schema_id), channel)
    wanted = select(got.channels)
    for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        if wanted is not None and not (set(ci.message_index_offsets) & wanted):
            continue
        offset = ci.chunk_start_offset
        try:
            fh.seek(offset)
            op = fh.read(1)
            if op != b"\x06":
                raise ValueError("no chunk record at its indexed offset")
            fh.seek(offset + 9)
            chunk = Chunk.read(ReadDataStream(fh))
            data = _decompress(path, chunk, offset)
        except (McapError, struct.error, ValueError, UnicodeDecodeError, EOFError,
                MemoryError) as err:
            raise McapReadError(path, f"chunk at byte {offset} is corrupt or cut off "
                                      f"({type(err).__name__}: {err})") from err
        _walk_chunk(path, data, offset, got, wanted, keep_data)
    return got


def _gather_linear(path: str, fh: Any, select: Any, keep_data: bool) -> _Gathered:
    """Read the file front to back; a cut-off end keeps what came before, with a warning."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Chunk, Message, Schema
    from mcap.stream_reader import StreamReader

    got = _Gathered()
    schemas: dict[int, Any] = {}
    loose: dict[int, tuple[list[bytes], list[int]]] = {}
    reader = StreamReader(fh, emit_chunks=True)
    size = Path(path).stat().st_size
    last_t: int | None = None
    try:
        for record in reader.records:
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                got.channels.setdefault(record.id,
                                        _channel(schemas.get(record.schema_id), record))
            elif isinstance(record, Chunk):
                offset = fh.tell()
                data = _decompress(path, record, offset)
                _walk_chunk(path, data, offset, got, None, keep_data)
                last_t = record.message_end_time
            elif isinstance(record, Message):
                if not 0 <= record.log_time < _MAX_LOG_NS:
                    raise McapReadError(path, f"message at byte {fh.tell()}: log time "
                                              f"{record.log_time} ns is at or past 2^63 ns (the "
                                              f"year 2262); the clock or the bytes are corrupt")
                lists = loose.setdefault(record.channel_id, ([], []))
                lists[0].append(record.data)
                lists[1].append(record.log_time)
                last_t = record.log_time
    except (McapError, struct.error, EOFError, ValueError, UnicodeDecodeError) as err:
        at = fh.tell()
        when = f" (up to log time {last_t * 1e-9:.3f} s)" if last_t is not None else ""
        got.stopped = (f"cut off or damaged at byte {at} of {size}: "
                       f"{' '.join(str(err).split()) or type(err).__name__}")
        got.warnings.append(f"{path}: the file ends early ({got.stopped}); imported the "
                            f"messages before that point{when}")
    for cid, (datas, stamps) in loose.items():
        ch = got.channels.get(cid)
        if ch is None:
            continue
        ch.blocks.extend(blocks_from_bytes(datas, stamps, ch.count))
        ch.count += len(datas)
    wanted = select(got.channels)
    if wanted is not None:
        for cid, ch in got.channels.items():
            if cid not in wanted:
                ch.blocks.clear()
    return got


def _topics(path: str, channels: dict[int, _Channel], defs_needed: bool
            ) -> dict[str, tuple[TopicInfo, list[int]]]:
    """Group channels into topics (several channels may share one)."""
    out: dict[str, tuple[TopicInfo, list[int]]] = {}
    for cid, ch in channels.items():
        ros1 = ch.encoding == "ros1"
        if ch.encoding not in ("cdr", "ros1"):
            continue
        defs = (fielddefs_from_text(path, ch.msgtype, ch.schema_encoding, ch.schema_text,
                                    ros1=ros1) if defs_needed else None)
        if ch.topic in out:
            info, ids = out[ch.topic]
            out[ch.topic] = (TopicInfo(ch.topic, info.msgtype, info.count + ch.count, ros1,
                                       info.fielddefs), [*ids, cid])
        else:
            out[ch.topic] = (TopicInfo(ch.topic, ch.msgtype, ch.count, ros1, defs), [cid])
    return out


def read(path: Path, config: Config | None) -> list[SensorData]:
    """Read the configured (or all recognised) topics of an MCAP file into sensors.

    With a summary, the topics are chosen before any chunk is read, so each chunk's messages
    are decoded into columns right away and the chunk's bytes freed.
    """
    spath = str(path)
    chosen: dict[str, Any] = {}

    def select(channels: dict[int, _Channel]) -> set[int]:
        if config is not None:
            configured = {s.topic for s in config.sensors.values() if s.topic}
            for ch in channels.values():
                if ch.topic in configured and ch.encoding not in ("cdr", "ros1"):
                    raise McapReadError(spath, f"messages are encoded as {ch.encoding!r}; roamcal "
                                               f"reads ROS 2 (cdr) and ROS 1 messages", ch.topic)
        topics = _topics(spath, channels, defs_needed=False)
        infos = {t: info for t, (info, _) in topics.items()}
        wanted = select_topics(spath, infos, config)
        ids = {cid for t in read_topics(infos, wanted) for cid in topics[t][1]}
        full = _topics(spath, {cid: channels[cid] for cid in ids}, defs_needed=True)
        preps = [prepare(spath, full[w.topic][0], w) for w in wanted
                 if not is_tf_pose(full[w.topic][0], w)]
        for topic, (info, cids) in full.items():
            if not any(p.want.topic == topic for p in preps):
                continue  # tf: kept as messages, composed into poses by build_all
            plan = next(p.plan for p in preps if p.want.topic == topic)
            decoder = BlockDecoder(spath, info, plan, topic_paths(preps, topic))
            for cid in cids:
                channels[cid].decoder = decoder
        chosen.update(wanted=wanted, preps=preps, topics=full)
        return ids

    got = _gather(spath, select)
    raws = {}
    for topic, (info, ids) in chosen["topics"].items():
        chans = [got.channels[cid] for cid in ids]
        blocks = [b for ch in chans for b in ch.blocks]
        parts = [p for ch in chans for p in ch.parts]
        if len(ids) > 1:  # renumber arrival order across channels by log time
            blocks, parts = _merge_channels(blocks, parts)
        raws[topic] = RawTopic(info, blocks, parts)
    sensors = build_all(spath, raws, chosen["wanted"], chosen["preps"])
    if sensors:
        sensors[0].warnings.extend(got.warnings)
    return sensors


def _merge_channels(blocks: list[Block], parts: list[Part]) -> tuple[list[Block], list[Part]]:
    """Order the messages of several channels of one topic by log time."""
    items = [*blocks, *parts]
    t = np.concatenate([b.log_ns for b in items])
    order = np.argsort(t, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    out_b, out_p, start = [], [], 0
    for b in items:
        n = len(b.log_ns)
        if isinstance(b, Block):
            out_b.append(Block(b.data, b.log_ns, rank[start:start + n]))
        else:
            out_p.append(Part(b.cols, b.log_ns, rank[start:start + n]))
        start += n
    return out_b, out_p


def scan(path: Path, warnings: list[str] | None = None) -> list[TopicScan]:
    """List an MCAP's topics with every message's log time (no payload decoding)."""
    spath = str(path)
    got = _gather(spath, lambda channels: None, keep_data=False)
    if warnings is not None:
        warnings.extend(got.warnings)
    out = []
    for ch in got.channels.values():
        t = (np.concatenate([b.log_ns for b in ch.blocks]) if ch.blocks
             else np.empty(0, np.int64))
        out.append(TopicScan(TopicInfo(ch.topic, ch.msgtype, len(t), ch.encoding == "ros1"),
                             np.sort(t)))
    return out
