"""Column-wise decoding of serialized ROS messages (CDR for ROS 2, packed for ROS 1) with numpy.

A message definition (rosbags field definitions, taken from the log itself) is compiled once into
a flat list of operations. A *block* is a 2-D uint8 array holding many messages of one topic and
one byte length, one message per row (often a zero-copy strided view into an MCAP chunk). Running
the operations over a block walks every message at once: field offsets stay plain integers while
all messages share a layout, and become per-row offset arrays only after a string or sequence of
varying length (e.g. header.frame_id). Only the requested leaf paths are read, each as one numpy
column; nothing is built per message. Anything unusual raises :class:`DecodeError` and the caller
falls back to per-message deserialization.

ROS 2 CDR (XCDR1): a 4-byte encapsulation header, then fields naturally aligned (up to 8 bytes)
relative to the end of that header; strings and sequences carry a uint32 length first. ROS 1:
packed little-endian, no alignment, no header; strings without the NUL.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

PRIMITIVES: dict[str, str] = {
    "bool": "u1", "byte": "u1", "char": "u1", "uint8": "u1", "int8": "i1",
    "int16": "i2", "uint16": "u2", "int32": "i4", "uint32": "u4",
    "int64": "i8", "uint64": "u8", "float32": "f4", "float64": "f8",
}

Pos = int | np.ndarray


class DecodeError(Exception):
    """The column-wise decoder cannot handle this type or block; use the per-message path."""


@dataclass(frozen=True)
class Op:
    """One step of a compiled message layout."""

    kind: str  # p primitive, s string, a fixed array, q sequence, qs/qm string/message
    #            sequence, x unsupported (the caller falls back to per-message decoding)
    path: str
    dtype: str = ""
    count: int = 0
    sub: tuple[Op, ...] = ()


@dataclass(frozen=True)
class Plan:
    """A compiled message type: its operations and the leaf paths a user may name."""

    msgtype: str
    ops: tuple[Op, ...]
    leaves: dict[str, str]  # leaf path pattern ("a.b", "seq[]") -> primitive dtype or "string"

    def has(self, path: str) -> bool:
        """Tell whether a field path (``a.b``, ``velocity[0]``) names a numeric leaf."""
        kind = self.leaves.get(path) or self.leaves.get(re.sub(r"\[\d+\]$", "[]", path))
        return kind is not None and kind != "string"


def compile_plan(fielddefs: dict[str, Any], msgtype: str) -> Plan:
    """Compile a message type from rosbags field definitions (``typestore.fielddefs``)."""
    leaves: dict[str, str] = {}
    ops = tuple(_compile(fielddefs, msgtype, "", leaves, depth=0))
    return Plan(msgtype, ops, leaves)


def _compile(defs: dict[str, Any], msgtype: str, prefix: str, leaves: dict[str, str],
             depth: int) -> list[Op]:
    """Flatten one message type's fields into operations (nested types inline)."""
    if depth > 16:
        raise DecodeError(f"{msgtype}: nesting too deep")
    if msgtype not in defs:
        raise DecodeError(f"no definition of {msgtype}")
    ops: list[Op] = []
    for name, (node, detail) in defs[msgtype][1]:
        path = f"{prefix}{name}"
        node = int(node)
        if node == 1:  # BASE
            base = detail[0]
            if base == "string":
                ops.append(Op("s", path))
                leaves[path] = "string"
            elif base in PRIMITIVES:
                ops.append(Op("p", path, PRIMITIVES[base]))
                leaves[path] = PRIMITIVES[base]
            else:
                ops.append(Op("x", path))  # e.g. wstring: only the per-message path reads it
        elif node == 2:  # NAME
            ops.extend(_compile(defs, detail, f"{path}.", leaves, depth + 1))
        elif node == 3:  # ARRAY
            (snode, sdetail), length = detail
            if int(snode) == 1 and sdetail[0] in PRIMITIVES:
                ops.append(Op("a", path, PRIMITIVES[sdetail[0]], int(length)))
                leaves[f"{path}[]"] = PRIMITIVES[sdetail[0]]
            elif int(snode) == 1 and sdetail[0] == "string":
                ops.extend(Op("s", f"{path}[{i}]") for i in range(int(length)))
            elif int(snode) == 2:
                for i in range(int(length)):
                    ops.extend(_compile(defs, sdetail, f"{path}[{i}].", leaves, depth + 1))
            else:
                ops.append(Op("x", path))
        elif node == 4:  # SEQUENCE
            snode, sdetail = detail[0]
            if int(snode) == 1 and sdetail[0] in PRIMITIVES:
                ops.append(Op("q", path, PRIMITIVES[sdetail[0]]))
                leaves[f"{path}[]"] = PRIMITIVES[sdetail[0]]
            elif int(snode) == 1 and sdetail[0] == "string":
                ops.append(Op("qs", path))
            elif int(snode) == 2:
                sub = tuple(_compile(defs, sdetail, f"{path}[].", {}, depth + 1))
                ops.append(Op("qm", path, sub=sub))
            else:
                ops.append(Op("x", path))
        else:
            ops.append(Op("x", path))
    return ops


class _Walker:
    """Run a plan over one block, reading the wanted paths into columns."""

    def __init__(self, block: np.ndarray, ros1: bool, wanted: dict[str, list[int] | None]) -> None:
        self.arr = block
        self.n, self.size = block.shape
        self.ros1 = ros1
        self.base = 0 if ros1 else 4
        self.wanted = wanted
        self.out: dict[str, np.ndarray] = {}
        self.order = "<"
        if not ros1:
            head = block[:, :2]
            if self.n and not (head[:, 0] == 0).all():
                raise DecodeError("unknown CDR encapsulation")
            kinds = np.unique(head[:, 1])
            if len(kinds) != 1 or int(kinds[0]) not in (0, 1):
                raise DecodeError("mixed or unsupported CDR encapsulation")
            self.order = "<" if int(kinds[0]) == 1 else ">"
        self.rows = np.arange(self.n)[:, None]

    def align(self, pos: Pos, size: int) -> Pos:
        if self.ros1 or size == 1:
            return pos
        return ((pos - self.base + size - 1) & -size) + self.base

    def read(self, pos: Pos, dtype: str, active: np.ndarray | None = None) -> np.ndarray:
        """Read one primitive per row at pos (rows not active read from offset 0)."""
        dt = np.dtype(self.order + dtype)
        size = dt.itemsize
        if isinstance(pos, int):
            if pos + size > self.size:
                raise DecodeError("message shorter than its definition")
            return self.arr[:, pos:pos + size].view(dt)[:, 0]
        if active is not None:
            pos = np.where(active, pos, 0)
        if self.n and int(pos.max()) + size > self.size:
            raise DecodeError("message shorter than its definition")
        raw = self.arr[self.rows, pos[:, None] + np.arange(size)]
        return np.ascontiguousarray(raw).view(dt)[:, 0]

    def settle(self, pos: Pos) -> Pos:
        """Turn an offset array back into an int when every row agrees."""
        if isinstance(pos, int):
            return pos
        if self.n == 0:
            return 0
        first = int(pos[0])
        return first if (pos == first).all() else pos

    def run(self, ops: tuple[Op, ...], pos: Pos, active: np.ndarray | None = None) -> Pos:
        for op in ops:
            pos = getattr(self, f"op_{op.kind}")(op, pos, active)
        return pos

    def op_x(self, op: Op, pos: Pos, active: np.ndarray | None) -> Pos:
        raise DecodeError(f"field {op.path} has a type the column decoder does not read")

    def op_p(self, op: Op, pos: Pos, active: np.ndarray | None) -> Pos:
        size = int(op.dtype[1])
        pos = self.align(pos, size)
        if active is None and op.path in self.wanted:
            self.out[op.path] = self.read(pos, op.dtype)
        elif active is not None and (isinstance(pos, int) and pos + size > self.size):
            raise DecodeError("message shorter than its definition")
        return pos + size

    def op_s(self, op: Op, pos: Pos, active: np.ndarray | None) -> Pos:
        pos = self.align(pos, 4)
        length = self.read(pos, "u4", active).astype(np.int64)
        new = pos + 4 + length
        if active is not None:
            new = np.where(active, new, pos)
        return self.settle(new)

    def op_a(self, op: Op, pos: Pos, active: np.ndarray | None) -> Pos:
        size = int(op.dtype[1])
        pos = self.align(pos, size)
        idx = self.wanted.get(f"{op.path}[]") if active is None else None
        for i in idx or ():
            if i < op.count:
                self.out[f"{op.path}[{i}]"] = self.read(pos + i * size, op.dtype)
        end = pos + size * op.count
        if isinstance(end, int) and end > self.size:
            raise DecodeError("message shorter than its definition")
        return end

    def op_q(self, op: Op, pos: Pos, active: np.ndarray | None) -> Pos:
        size = int(op.dtype[1])
        pos = self.align(pos, 4)
        count = self.read(pos, "u4", active).astype(np.int64)
        if active is not None:
            count = np.where(active, count, 0)
        pos = pos + 4
        nonzero = count > 0
        start = np.where(nonzero, self.align(pos, size), pos) if size > 1 else pos
        start = self.settle(start) if isinstance(start, np.ndarray) else start
        idx = self.wanted.get(f"{op.path}[]") if active is None else None
        for i in idx or ():
            has = count > i
            col = np.full(self.n, np.nan)
            if has.any():
                at = np.broadcast_to(np.asarray(start + i * size, dtype=np.int64), (self.n,))
                col[has] = self.read(at, op.dtype, has)[has]
            self.out[f"{op.path}[{i}]"] = col
        end = start + count * size
        if self.n and int(np.max(end)) > self.size:
            raise DecodeError("sequence runs past the end of the message")
        return self.settle(end)

    def _loop(self, pos: Pos, active: np.ndarray | None,
              body: Callable[[np.ndarray, np.ndarray], Pos]) -> Pos:
        pos = self.align(pos, 4)
        count = self.read(pos, "u4", active).astype(np.int64)
        if active is not None:
            count = np.where(active, count, 0)
        if self.n and int(count.max()) > self.size:
            raise DecodeError("sequence count larger than the message")
        pos = np.broadcast_to(np.asarray(pos + 4, dtype=np.int64), (self.n,)).copy()
        for k in range(int(count.max()) if self.n else 0):
            live = count > k
            new = body(pos, live)
            pos = np.where(live, new, pos)
        return self.settle(pos)

    def op_qs(self, op: Op, pos: Pos, active: np.ndarray | None) -> Pos:
        string = Op("s", op.path)
        return self._loop(pos, active, lambda p, live: self.op_s(string, p, live))

    def op_qm(self, op: Op, pos: Pos, active: np.ndarray | None) -> Pos:
        def body(p: np.ndarray, live: np.ndarray) -> Pos:
            out = self.run(op.sub, p, live)
            return np.broadcast_to(np.asarray(out), (self.n,))

        return self._loop(pos, active, body)


def wanted_paths(paths: list[str]) -> dict[str, list[int] | None]:
    """Group requested paths: plain leaves map to None, ``x[i]`` leaves to ``x[]`` and indices."""
    out: dict[str, list[int] | None] = {}
    for path in paths:
        m = re.fullmatch(r"(.*)\[(\d+)\]", path)
        if m:
            key = f"{m.group(1)}[]"
            idx = out.get(key) or []
            idx.append(int(m.group(2)))
            out[key] = idx
        else:
            out[path] = None
    return out


def decode_block(plan: Plan, block: np.ndarray, paths: list[str], *, ros1: bool
                 ) -> dict[str, np.ndarray]:
    """Decode the requested leaf paths of every message (row) of a block into columns."""
    walker = _Walker(block, ros1, wanted_paths(paths))
    end = walker.run(plan.ops, walker.base)
    if walker.n and int(np.max(end)) > walker.size:
        raise DecodeError("message shorter than its definition")
    missing = [p for p in paths if p not in walker.out]
    if missing:
        raise DecodeError(f"paths {missing} not decodable column-wise")
    return {p: walker.out[p] for p in paths}
