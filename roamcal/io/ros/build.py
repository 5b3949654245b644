"""Decoded ROS message columns into sensor tables: stamps, dropped rows, variances, units.

Decoding is column-wise (:mod:`roamcal.io.cdr`) with a per-message rosbags fallback, so the same
code serves ROS 2 CDR and ROS 1 serialization; every field path of a topic is decoded once, for
all the sensors it feeds.

Time: the header stamp by default; the log (receive) time where the header stamp is zero, the
type has no header, or the config says ``stamp: log``. Rows with non-finite values and NavSatFix
NO_FIX rows are dropped and counted; unknown or all-zero covariances become NaN variances (no
``var_`` columns when no row has one), so the graph uses the config's or the kind's default noise.
"""

from __future__ import annotations

import re
from typing import Any

import numpy as np
import pandas as pd

from roamcal.io import cdr
from roamcal.io.errors import RosReadError
from roamcal.io.ros.mapping import (
    UNIT_COLUMNS,
    Extractor,
    Group,
    Prepared,
    Wanted,
    is_tf_pose,
    prepare,
    topic_paths,
)
from roamcal.io.ros.types import Block, Part, RawTopic, TopicInfo, topic_typestore
from roamcal.stream import (
    DropCounts,
    SensorData,
    SensorKind,
    Source,
    count_order_problems,
    screen,
    usable_variances,
    variance_note,
)
from roamcal.units import factor, field_factor

K = SensorKind


# --- decoding ------------------------------------------------------------------------------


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
            raise RosReadError(path, f"message {int(block.idx[i])} cannot be decoded as "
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
            self.store = self.store or topic_typestore(self.info)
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


def _group_valid(cols: dict[str, np.ndarray], group: Group, variance: bool) -> np.ndarray:
    """Rows where a group's values are usable."""
    arr = np.column_stack([cols[p] for p in group.columns.values()])
    if variance:
        ok = usable_variances(arr)[0]
    else:
        ok = np.isfinite(arr).all(axis=1)
        if len(group.columns) > 1:
            ok &= (arr != 0).any(axis=1)
    if group.flag is not None:
        ok &= cols[group.flag] != group.unknown
    return ok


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
        used = [ok & (cols[p][keep] > 0) for p in group.columns.values()]
        default_cov |= ~np.logical_and.reduce(used)  # any element unknown: default noise
        if ok.any():
            for (col, p), good in zip(group.columns.items(), used, strict=True):
                table[col] = np.where(good, cols[p][keep], np.nan)
    if ext.covariances:
        drops.default_covariance = int(default_cov.sum())
        if drops.default_covariance:
            warnings.append(variance_note(label, drops.default_covariance, len(default_cov)))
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
    return screen(SensorData(name=want.name, kind=want.kind, table=pd.DataFrame(table),
                             source=Source(path, info.topic, info.msgtype), drops=drops,
                             warnings=warnings, units=units))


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
    """Build every selected sensor of one log, decoding each topic once.

    ``preps`` covers the column-wise sensors; a pose sensor on a tf topic is composed from the
    tf chain instead (:mod:`roamcal.io.tf_poses`), from its topic and the tf_static topics.
    """
    from roamcal.io.tf_poses import read_tf_pose

    if preps is None:
        preps = [prepare(path, raws[w.topic].info, w) for w in wanted
                 if not is_tf_pose(raws[w.topic].info, w)]
    decoded = {}
    for topic in dict.fromkeys(p.want.topic for p in preps):
        plan = next(p.plan for p in preps if p.want.topic == topic)
        decoded[topic] = decode(path, raws[topic], topic_paths(preps, topic), plan)
    built = {p.want.name: build_sensor(path, raws[p.want.topic].info, p, *decoded[p.want.topic])
             for p in preps}
    for w in wanted:
        if w.name not in built and w.sensor is not None:
            built[w.name] = read_tf_pose(path, w.name, w.sensor, raws)
    return [built[w.name] for w in wanted if w.name in built]
