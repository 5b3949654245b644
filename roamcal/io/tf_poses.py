"""Poses from tf: a ``kind: pose`` sensor on a tf2_msgs/TFMessage topic (``/tf``).

A SLAM or motion-capture system may publish its estimate only as ``map -> base_link`` on /tf,
and the common ROS localisation publishes ``map -> odom`` (amcl, slam_toolbox) beside the wheel
odometry's ``odom -> base_link``. The sensor's ``parent_frame`` and ``child_frame`` name the
chain; it is found through the log's transform tree, the dynamic links of the sensor's topic and
the constant links of every TFMessage topic ending in ``tf_static``. A link held the other way
round (``base_link -> odom`` for a chain ``odom -> base_link``) is inverted.

Stamps: those of the chain's dynamic link nearest ``parent_frame`` (the lead: ``map -> odom``
above, the localisation's own rate), where its value changes. Every other dynamic link is
interpolated at those stamps, its translation linearly and its rotation along the geodesic
(slerp); a stamp outside another link's time span is dropped and counted, as tf2 refuses to
extrapolate. A lead sample equal to the one before it is dropped and counted too: amcl and
slam_toolbox republish their last ``map -> odom`` at a fixed rate, and those poses would be the
wheel odometry below it, the very sensor being calibrated, counted as independent poses (on the
turtlebot log 133 of 921 stamps are new estimates, one per amcl update). Stamping at the fastest
link (the odometry's) would make that worse. A transform's time is its header stamp (its log
time where the stamp is zero, or with ``stamp: log``); note that amcl dates its ``map -> odom``
``transform_tolerance`` (nav2: 1 s) after the scan it comes from, as tf asks of a transform
valid until the next one. Repeated stamps of one link keep the last received; transforms with
non-finite values or a zero quaternion are dropped.

TFMessage carries no covariance, so every pose gets the config's or the kind's default noise
(``noise.position``, ``noise.rotation``), as the import warnings say.
"""

from __future__ import annotations

import difflib
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from roamcal import geometry as geo
from roamcal.io.errors import RosReadError
from roamcal.io.ros.types import RawTopic, topic_typestore
from roamcal.stream import DropCounts, SensorData, SensorKind, Source, screen

TF_MESSAGE = "tf2_msgs/msg/TFMessage"
MAX_FRAMES_NAMED = 10  # frames listed in an error message


def is_static_topic(topic: str) -> bool:
    """Tell whether a TFMessage topic holds constant links (``/tf_static``, ``/ns/tf_static``)."""
    return topic.rstrip("/").endswith("tf_static")


def strip_frame(frame: str) -> str:
    """Drop tf's optional leading slash."""
    return frame.strip().lstrip("/")


@dataclass(frozen=True)
class Link:
    """One parent -> child edge of the tf tree: its samples sorted by stamp (one if static)."""

    parent: str
    child: str
    static: bool
    t_ns: np.ndarray  # (n,) int64, increasing
    p: np.ndarray  # (n, 3) the child's origin in the parent frame, m
    r: np.ndarray  # (n, 3, 3) child-to-parent rotations

    def __str__(self) -> str:
        return f"{self.parent} -> {self.child}"


@dataclass
class _Samples:
    """Transforms of one link as read, before sorting."""

    t_ns: list[int]
    values: list[tuple[float, ...]]  # x y z qw qx qy qz


def _decoder(path: str, raw: RawTopic) -> Any:
    """Return a function from one serialized message to its rosbags object."""
    from rosbags.serde import SerdeError

    store = topic_typestore(raw.info)
    deser = store.deserialize_ros1 if raw.info.ros1 else store.deserialize_cdr

    def decode(data: bytes, idx: int) -> Any:
        try:
            return deser(data, TF_MESSAGE)
        except (SerdeError, ValueError, IndexError, AttributeError, TypeError, KeyError) as err:
            raise RosReadError(path, f"message {idx} cannot be decoded as {TF_MESSAGE} ({err}); "
                                     f"the log is corrupt", raw.info.topic) from err

    return decode


def _read_topic(path: str, raw: RawTopic, stamp_log: bool,
                into: dict[tuple[str, str], _Samples]) -> int:
    """Add every transform of one tf topic to ``into``; return how many were unusable."""
    decode = _decoder(path, raw)
    bad = 0
    for block in raw.blocks:
        for row, log_ns, idx in zip(block.data, block.log_ns.tolist(), block.idx.tolist(),
                                    strict=True):
            for ts in decode(row.tobytes(), idx).transforms:
                t, q = ts.transform.translation, ts.transform.rotation
                vals = (float(t.x), float(t.y), float(t.z),
                        float(q.w), float(q.x), float(q.y), float(q.z))
                if not np.all(np.isfinite(vals)) or not any(vals[3:]):
                    bad += 1
                    continue
                stamp = int(ts.header.stamp.sec) * 1_000_000_000 + int(ts.header.stamp.nanosec)
                key = (strip_frame(ts.header.frame_id), strip_frame(ts.child_frame_id))
                got = into.setdefault(key, _Samples([], []))
                got.t_ns.append(log_ns if stamp_log or stamp == 0 else stamp)
                got.values.append(vals)
    return bad


def _link(parent: str, child: str, s: _Samples, static: bool) -> Link:
    """Sort a link's samples by stamp, keeping the last received of a repeated stamp."""
    t = np.asarray(s.t_ns, dtype=np.int64)[::-1]
    v = np.asarray(s.values, dtype=np.float64)[::-1]
    if static:  # constant: the last one published holds
        t, v = t[:1], v[:1]
    _, first = np.unique(t, return_index=True)  # the first of the reversed = the last received
    t, v = t[first], v[first]
    return Link(parent, child, static, t, v[:, :3], geo.quat_to_matrix(v[:, 3:]))


def read_links(path: str, dynamic: RawTopic, static: Iterable[RawTopic], stamp_log: bool
               ) -> tuple[dict[tuple[str, str], Link], int]:
    """Read a log's tf tree: the dynamic topic's links and the static topics' (dynamic wins).

    Returns the links by (parent, child) and the count of unusable transforms dropped.
    """
    dyn: dict[tuple[str, str], _Samples] = {}
    fixed: dict[tuple[str, str], _Samples] = {}
    bad = _read_topic(path, dynamic, stamp_log, dyn)
    for raw in static:
        bad += _read_topic(path, raw, stamp_log, fixed)
    links = {k: _link(*k, s, static=True) for k, s in fixed.items()}
    links.update({k: _link(*k, s, static=False) for k, s in dyn.items()})
    return links, bad


def _frames_text(frames: Iterable[str]) -> str:
    """Name at most MAX_FRAMES_NAMED frames, saying how many there are."""
    names = sorted(frames)
    shown = ", ".join(names[:MAX_FRAMES_NAMED])
    return shown + (f", ... ({len(names)} frames)" if len(names) > MAX_FRAMES_NAMED else "")


def _tree(adj: dict[str, list[tuple[str, Link, bool]]], start: str) -> dict[str, tuple[str, Link,
                                                                                     bool] | None]:
    """Breadth-first search from ``start``: each reached frame's predecessor edge."""
    prev: dict[str, tuple[str, Link, bool] | None] = {start: None}
    todo = deque([start])
    while todo:
        at = todo.popleft()
        for nxt, link, inverted in adj.get(at, ()):
            if nxt not in prev:
                prev[nxt] = (at, link, inverted)
                todo.append(nxt)
    return prev


def find_chain(links: dict[tuple[str, str], Link], parent: str, child: str, where: str,
               path: str, topic: str) -> list[tuple[Link, bool]]:
    """Return the links from ``parent`` to ``child``, each with whether it is used inverted.

    ``where`` is the config key prefix (``sensors.<name>``) the errors name.
    """
    adj: dict[str, list[tuple[str, Link, bool]]] = {}
    for link in links.values():
        adj.setdefault(link.parent, []).append((link.child, link, False))
        adj.setdefault(link.child, []).append((link.parent, link, True))
    if not adj:
        raise RosReadError(path, f"{where}: the log's tf holds no transforms; a pose from tf "
                                 f"needs {parent} -> {child} on {topic}", topic)
    for key, frame in (("parent_frame", parent), ("child_frame", child)):
        if frame not in adj:
            near = difflib.get_close_matches(frame, list(adj), n=1, cutoff=0.6)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            raise RosReadError(path, f"{where}.{key}: no frame {frame!r} in the log's tf{hint}; "
                                     f"its frames are {_frames_text(adj)}", topic)
    prev = _tree(adj, parent)
    if child not in prev:
        raise RosReadError(path, f"{where}: frames {parent!r} and {child!r} are not connected in "
                                 f"the log's tf ({parent}'s tree: {_frames_text(prev)}; "
                                 f"{child}'s: {_frames_text(_tree(adj, child))}); name frames of "
                                 f"one tree", topic)
    chain: list[tuple[Link, bool]] = []
    at = child
    while (step := prev[at]) is not None:
        at, link, inverted = step
        chain.append((link, inverted))
    return chain[::-1]


def chain_text(chain: list[tuple[Link, bool]], parent: str) -> str:
    """``map -> odom -> base_link`` (the frames in the order the chain walks them)."""
    frames = [parent]
    for link, inverted in chain:
        frames.append(link.parent if inverted else link.child)
    return " -> ".join(frames)


def interpolate(link: Link, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return a dynamic link at ``t_ns``: translation linear, rotation slerp; and which lie inside.

    Stamps outside the link's first..last sample are not extrapolated (their values are the
    nearest sample's; the mask says to drop them).
    """
    t = link.t_ns
    inside = (t_ns >= t[0]) & (t_ns <= t[-1])
    if len(t) == 1:
        n = len(t_ns)
        return np.repeat(link.p, n, axis=0), np.repeat(link.r, n, axis=0), inside
    k = np.clip(np.searchsorted(t, t_ns, side="right") - 1, 0, len(t) - 2)
    frac = np.clip((t_ns - t[k]).astype(np.float64) / (t[k + 1] - t[k]).astype(np.float64),
                   0.0, 1.0)
    p = link.p[k] + frac[:, None] * (link.p[k + 1] - link.p[k])
    r0 = link.r[k]
    step = geo.so3_log(np.swapaxes(r0, 1, 2) @ link.r[k + 1])
    return p, r0 @ geo.so3_exp(frac[:, None] * step), inside


@dataclass(frozen=True)
class Composed:
    """A chain's poses, and how many stamps of its lead link were dropped, and why."""

    t_ns: np.ndarray  # (n,) the kept stamps of the lead link
    p: np.ndarray  # (n, 3) child_frame's origin in parent_frame
    r: np.ndarray  # (n, 3, 3) child-to-parent rotations
    repeated: int  # lead samples equal to the one before (republished, not new)
    outside: dict[str, int]  # other dynamic link -> stamps outside its time span


def compose(chain: list[tuple[Link, bool]], *, repeats: bool = False) -> Composed:
    """Compose a chain at the stamps of its first dynamic link (the lead).

    A lead sample equal to the one before it is a republication (amcl and slam_toolbox resend
    their last map -> odom at a fixed rate), not a new estimate: it is dropped unless
    ``repeats``. The chain must hold a dynamic link.
    """
    lead = next(link for link, _ in chain if not link.static)
    t = lead.t_ns
    n = len(t)
    keep = np.ones(n, dtype=bool)
    if not repeats:
        keep[1:] = (np.diff(lead.p, axis=0) != 0).any(axis=1) | (
            np.diff(lead.r, axis=0) != 0).any(axis=(1, 2))
    repeated = int(n - keep.sum())
    dropped: dict[str, int] = {}
    pos, rot = np.zeros((n, 3)), np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    for link, inverted in chain:
        if link.static:
            p, r = np.broadcast_to(link.p, (n, 3)), np.broadcast_to(link.r, (n, 3, 3))
        elif link is lead:
            p, r = link.p, link.r
        else:
            p, r, inside = interpolate(link, t)
            dropped[str(link)] = int((keep & ~inside).sum())
            keep &= inside
        if inverted:
            r = np.swapaxes(r, 1, 2)
            p = -np.einsum("nij,nj->ni", r, p)
        pos = pos + np.einsum("nij,nj->ni", rot, p)
        rot = rot @ r
    return Composed(t[keep], pos[keep], rot[keep], repeated, dropped)


def tf_chain(path: str, name: str, sensor: Any, raws: dict[str, RawTopic]
             ) -> tuple[list[tuple[Link, bool]], int]:
    """Find the chain a tf pose sensor names; also the count of unusable transforms.

    ``raws`` holds the sensor's tf topic and the log's tf_static topics. A chain of static links
    only is refused: it is no pose source.
    """
    topic = sensor.topic
    static = [r for t, r in raws.items() if t != topic and r.info.msgtype == TF_MESSAGE
              and is_static_topic(t)]
    links, bad = read_links(path, raws[topic], static, sensor.stamp == "log")
    where = f"sensors.{name}"
    chain = find_chain(links, sensor.parent_frame, sensor.child_frame, where, path, topic)
    if all(link.static for link, _ in chain):
        raise RosReadError(path, f"{where}: the chain {chain_text(chain, sensor.parent_frame)} "
                                 f"holds only tf_static links (constant): not a pose source; "
                                 f"name frames a dynamic /tf link joins, e.g. map or odom to "
                                 f"base_link", topic)
    return chain, bad


def _notes(label: str, lead: Link, got: Composed, bad: int, text: str) -> list[str]:
    """The import warnings of a tf pose sensor: what was dropped, and the default noise."""
    n = len(lead.t_ns)
    out = []
    if got.repeated:
        out.append(f"{label}: kept the {n - got.repeated} of {n} {lead} stamps where it changes; "
                   f"the other {got.repeated} republish the transform before them (not a new "
                   f"estimate: between updates the chain moves with the links below it)")
    for link, count in got.outside.items():
        if count:
            out.append(f"{label}: dropped {count} of {n} poses: their {lead} stamps lie outside "
                       f"the time span of {link} (tf does not extrapolate)")
    if bad:
        out.append(f"{label}: dropped {bad} transforms of the log's tf with non-finite values or "
                   f"a zero quaternion")
    out.append(f"{label}: {text} from tf carries no covariance; the config's or the kind's "
               f"default noise (noise.position, noise.rotation) is used for all "
               f"{len(got.t_ns)} poses")
    return out


def read_tf_pose(path: str, name: str, sensor: Any, raws: dict[str, RawTopic]) -> SensorData:
    """Build a pose sensor from the tf chain its config names (``parent_frame``/``child_frame``).

    ``raws`` holds the sensor's tf topic and the log's tf_static topics.
    """
    topic = sensor.topic
    chain, bad = tf_chain(path, name, sensor, raws)
    text = chain_text(chain, sensor.parent_frame)
    lead = next(link for link, _ in chain if not link.static)
    got = compose(chain)
    if not len(got.t_ns):
        spans = ", ".join(k for k, v in got.outside.items() if v)
        raise RosReadError(path, f"sensors.{name}: no stamp of {lead} lies within the time span "
                                 f"of {spans}: the chain {text} gives no pose (tf does not "
                                 f"extrapolate)", topic)
    q = geo.matrix_to_quat(got.r)
    table = {"t_ns": got.t_ns, "x": got.p[:, 0], "y": got.p[:, 1], "z": got.p[:, 2],
             "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2], "qz": q[:, 3]}
    drops = DropCounts(read=len(lead.t_ns), default_covariance=len(got.t_ns),
                       tf_repeated=got.repeated, tf_outside_span=sum(got.outside.values()))
    if sensor.stamp == "log":
        drops.log_time_used = len(lead.t_ns)
    return screen(SensorData(name=name, kind=SensorKind.POSE, table=pd.DataFrame(table),
                             source=Source(path, topic, TF_MESSAGE), drops=drops,
                             warnings=_notes(f"{name} ({topic})", lead, got, bad, text)))
