"""What a log holds, before any calibration: topics, rates, gaps, the role roamcal gives each.

Also the starter config (`roamcal inspect --write-config`) and the per-sensor summary of what
the importers dropped, which the CLI prints after reading logs.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml
from rich.box import SIMPLE_HEAD
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from roamcal.console import print_table
from roamcal.errors import LogReadError, RoamcalError
from roamcal.io import FORMATS, detect_format
from roamcal.io.ros.mapping import default_kind, sensor_name
from roamcal.io.ros.types import TopicInfo, TopicScan
from roamcal.io.tf import LogFrames
from roamcal.models.pose import planar_source
from roamcal.pipeline import Readiness
from roamcal.stream import MeasurementStream, SensorKind

if TYPE_CHECKING:
    from roamcal.config import Config


@dataclass(frozen=True)
class TopicReport:
    """One topic of one log, as ``roamcal inspect`` shows it (times in seconds)."""

    file: str
    topic: str
    msgtype: str
    count: int
    rate_hz: float
    start_s: float
    end_s: float
    span_s: float
    largest_gap_s: float
    gaps: int  # periods longer than 3x the median period
    kind: str | None  # role roamcal gives it without a config (None: not read)
    sensor: str | None  # sensor name it gets without a config
    tf_pose: str | None = None  # a tf topic's candidate pose chain, "map -> odom -> base_link"


def _report(file: str, scan: TopicScan, name: str | None,
            kind: SensorKind | None = None) -> TopicReport:
    """Summarise one topic's log times (``kind``: the role, else from the message type)."""
    t = np.sort(scan.log_ns)
    n = len(t)
    span = float(t[-1] - t[0]) * 1e-9 if n > 1 else 0.0
    gaps, largest = 0, 0.0
    if n > 2:
        dt = np.diff(t).astype(np.float64) * 1e-9
        median = float(np.median(dt))
        largest = float(dt.max())
        gaps = int(np.count_nonzero(dt > 3 * median)) if median > 0 else 0
    elif n == 2:
        largest = span
    kind = kind or default_kind(scan.info.msgtype, scan.info.topic)
    return TopicReport(
        file=file, topic=scan.info.topic, msgtype=scan.info.msgtype, count=n,
        rate_hz=(n - 1) / span if span > 0 else 0.0,
        start_s=float(t[0]) * 1e-9 if n else 0.0, end_s=float(t[-1]) * 1e-9 if n else 0.0,
        span_s=span, largest_gap_s=largest, gaps=gaps,
        kind=kind.value if kind else None, sensor=name if kind else None,
    )


def scan_log(path: Path, warnings: list[str] | None = None) -> list[TopicScan]:
    """List a log's topics with their log times, whatever its format."""
    reader = FORMATS[detect_format(path)].reader()
    scan = getattr(reader, "scan", None)  # formats with topics offer scan(path, warnings)
    if scan is None:
        raise LogReadError(str(path), "a CSV file has no topics; inspect_logs reads its header")
    return scan(path, warnings)


def _csv_reports(path: Path) -> list[TopicReport]:
    """One report per sensor recognised in a CSV header (stamps read through the importer)."""
    from roamcal.config import parse_config
    from roamcal.io import load_stream
    from roamcal.io.csv import guess_sensors

    guesses = guess_sensors(path)
    if not guesses:
        return []
    doc = {"sensors": {g.plan.name: {"kind": g.plan.kind.value, "file": path.name,
                                     "columns": dict(g.plan.columns), "units": dict(g.plan.units)}
                       for g in guesses}}
    stream = load_stream([path], parse_config(doc, f"<guessed from {path.name}>"))
    out = []
    for g in guesses:
        data = stream[g.plan.name]
        scan = TopicScan(TopicInfo(g.plan.name, "csv", len(data)), np.asarray(data.t_ns))
        out.append(_report(str(path), scan, g.plan.name, g.plan.kind))
    return out


def inspect_logs(paths: Sequence[str | Path], warnings: list[str] | None = None
                 ) -> list[TopicReport]:
    """Summarise every topic of every log; damage warnings are appended to ``warnings``."""
    reports: list[TopicReport] = []
    for log in paths:
        if detect_format(Path(log)) == "csv":
            reports.extend(_csv_reports(Path(log)))
            continue
        scans = sorted(scan_log(Path(log), warnings), key=lambda s: s.info.topic)
        mine = [_report(str(log), scan, sensor_name(scan.info.topic)) for scan in scans]
        cand = _frames_and_candidate(str(log), mine)[1] if _has_tf(mine) else None
        reports.extend(replace(r, tf_pose=cand.chain) if cand and r.topic == cand.topic else r
                       for r in mine)
    return reports


def to_json(reports: Iterable[TopicReport]) -> str:
    """Return the reports as JSON (a list of topic objects)."""
    return json.dumps([asdict(r) for r in reports], indent=2)


def topic_tables(reports: Sequence[TopicReport]) -> list[Table]:
    """Build the rich tables ``roamcal inspect`` prints, one per log file."""
    tables = []
    for file in dict.fromkeys(r.file for r in reports):
        table = Table(title=escape(str(file)), title_justify="left", pad_edge=False,
                      box=SIMPLE_HEAD)
        for col in ("topic", "type", "count", "Hz", "span\ns", "max\ngap s", "gaps", "role"):
            right = col not in ("topic", "type", "role")
            table.add_column(col, justify="right" if right else "left", overflow="fold",
                             no_wrap=right)
        for r in (r for r in reports if r.file == file):
            role = (escape(f"{r.kind} ({r.sensor})") if r.kind
                    else escape(f"pose candidate: {r.tf_pose}") if r.tf_pose else "-")
            table.add_row(escape(r.topic), r.msgtype.rsplit("/", 1)[-1], str(r.count),
                          f"{r.rate_hz:.2f}",
                          f"{r.span_s:.1f}", f"{r.largest_gap_s:.3f}", str(r.gaps), role)
        tables.append(table)
    return tables


BASE_FRAMES = ("base_link", "base_footprint", "base")  # tried in order as the base frame


class ConfigExists(RoamcalError):
    """``--write-config`` names an existing file and ``--force`` was not given."""


@dataclass(frozen=True)
class Placement:
    """A sensor's position and rotation_rpy in the base frame, and where they came from."""

    position: tuple[float, float, float]
    rotation_rpy: tuple[float, float, float]
    comment: str
    known: bool


def _chain(frames: LogFrames, base: str, frame: str) -> tuple[np.ndarray, np.ndarray, list[str]
                                                            ] | None:
    """Compose the transforms from ``base`` down to ``frame``: (R, p, frames on the way)."""
    from roamcal.geometry import quat_to_matrix

    parent = {}
    for t in frames.transforms:  # /tf_static wins over /tf for the same child
        if t.child not in parent or t.topic.endswith("tf_static"):
            parent[t.child] = t
    path, at = [frame], frame
    rot, pos = np.eye(3), np.zeros(3)
    while at != base:
        t = parent.get(at)
        if t is None or len(path) > 32:
            return None
        r = quat_to_matrix(np.asarray(t.rotation, float))
        rot, pos = r @ rot, r @ pos + np.asarray(t.translation, float)
        at = t.parent
        path.append(at)
    return rot, pos, path[::-1]


def placement(frames: LogFrames, topic: str) -> Placement:
    """Place a topic's sensor from the log's transforms (base frame to its header.frame_id)."""
    from roamcal.geometry import matrix_to_rpy

    frame = frames.frame_ids.get(topic)
    unset = Placement((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), "", False)
    if not frame:
        return replace(unset, comment="set me: position/rotation_rpy in the base frame (FLU, m, "
                                      "rad); the log has no frame id for this topic")
    for base in BASE_FRAMES:
        if frame == base:
            return Placement((0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                             f"placement: header.frame_id {frame} is the base frame", True)
        got = _chain(frames, base, frame)
        if got is not None:
            rot, pos, path = got
            topics = sorted({t.topic for t in frames.transforms
                             if t.child in path[1:]})
            return Placement(tuple(_round(pos)), tuple(_round(matrix_to_rpy(rot))),
                             f"placement from {' + '.join(topics)}: "
                             f"{' -> '.join(path)} (header.frame_id of {topic})", True)
    return replace(unset, comment=f"set me: position/rotation_rpy of frame {frame} in the base "
                                  f"frame (FLU, m, rad); the log's tf does not link it to "
                                  f"{' or '.join(BASE_FRAMES)}")


def _round(v: np.ndarray) -> list[float]:
    """Plain floats with 9 decimals (tf holds float64; no -0.0)."""
    return [float(round(float(x), 9)) + 0.0 for x in v]


#: World-like frames a tf pose candidate starts from, in order; ``odom`` only when none has one.
WORLD_FRAMES = ("map", "world", "earth")
#: /tf messages read to find the links of a candidate (a slow map -> odom among fast joints).
TF_SCAN_MESSAGES = 500


@dataclass(frozen=True)
class TfCandidate:
    """A tf chain from a world-like frame to the base with a dynamic link: a pose source."""

    file: str
    topic: str  # the dynamic tf topic (/tf)
    parent_frame: str
    child_frame: str
    chain: str  # "map -> odom -> base_link"
    covered_by: str | None  # a pose topic given in the same world frame (amcl_pose in map)


def _has_tf(reports: Sequence[TopicReport]) -> bool:
    """True when a log's topics include a dynamic tf topic with messages."""
    from roamcal.io.tf_poses import TF_MESSAGE, is_static_topic

    return any(r.msgtype == TF_MESSAGE and not is_static_topic(r.topic) and r.count
               for r in reports)


def tf_candidate(frames: LogFrames, reports: Sequence[TopicReport]) -> TfCandidate | None:
    """Find a pose source in a log's tf: a dynamic chain from map/world/earth (else odom) to
    the base frame.

    ``odom`` is skipped when an odometry topic is given in it: its ``odom -> base_link`` is
    that topic's own dead reckoning, nothing a calibration of it can learn from.
    """
    from roamcal.errors import LogReadError as ChainError
    from roamcal.io.tf_poses import Link, chain_text, find_chain, is_static_topic

    dynamic = sorted({t.topic for t in frames.transforms if not is_static_topic(t.topic)})
    if not dynamic:
        return None
    topic = "/tf" if "/tf" in dynamic else dynamic[0]
    links: dict[tuple[str, str], Link] = {}
    for t in frames.transforms:
        static = is_static_topic(t.topic)
        if (t.topic != topic and not static) or ((t.parent, t.child) in links and static):
            continue
        links[(t.parent, t.child)] = Link(t.parent, t.child, static, np.zeros(1, np.int64),
                                          np.zeros((1, 3)), np.eye(3)[None])
    known = {f for key in links for f in key}
    base = next((b for b in BASE_FRAMES if b in known), None)
    odom_topics = [r.topic for r in reports if r.kind == "odometry"
                   and frames.frame_ids.get(r.topic) == "odom"]
    worlds = [*WORLD_FRAMES, *(() if odom_topics else ("odom",))]
    for world in (w for w in worlds if base is not None and w in known):
        try:
            chain = find_chain(links, world, base, "", "", topic)
        except ChainError:
            continue
        if all(link.static for link, _ in chain):
            continue
        covered = [r.topic for r in reports if r.kind == "pose"
                   and frames.frame_ids.get(r.topic) == world]
        return TfCandidate(reports[0].file if reports else "", topic, world, str(base),
                           chain_text(chain, world), covered[0] if covered else None)
    return None


def _planar_sources(file: str, topics: dict[str, str], cand: TfCandidate | None
                    ) -> dict[str, str]:
    """Read a log's pose sources (topic -> sensor name, and the tf candidate); the planar ones.

    Returns sensor name -> the reason; a source that cannot be read is just not planar.
    """
    from roamcal.config import parse_config
    from roamcal.io import load_stream

    sensors: dict[str, dict[str, Any]] = {n: {"kind": "pose", "topic": t}
                                          for t, n in topics.items()}
    if cand is not None:
        sensors[TF_SENSOR] = {"kind": "pose", "topic": cand.topic,
                              "parent_frame": cand.parent_frame, "child_frame": cand.child_frame}
    if not sensors:
        return {}
    out = {}
    try:
        stream = load_stream([file], parse_config({"sensors": sensors}, "<pose sources>"))
    except RoamcalError:
        return {}
    for name, data in stream.items():
        if why := planar_source(data):
            out[name] = why
    return out


TF_SENSOR = "tf_pose"  # the starter config's name for a tf pose candidate


@dataclass
class _Entry:
    """One sensor of the starter config, with the comments written above its keys."""

    name: str
    doc: dict[str, Any]
    comments: dict[str, str] = field(default_factory=dict)  # key -> comment line above it
    header: list[str] = field(default_factory=list)  # comment lines above the sensor


def _pipeline_kinds(reports: Iterable[TopicReport]) -> set[SensorKind]:
    return {SensorKind(r.kind) for r in reports if r.kind}


def readiness_warnings(kinds: set[SensorKind], custom: Sequence[str]) -> list[str]:
    """Say why a log with these sensor kinds cannot be calibrated as it is, and what to add."""
    out = []
    position = kinds & {SensorKind.GNSS, SensorKind.POSE}
    wheels = kinds & {SensorKind.ACKERMANN, SensorKind.DIFF_DRIVE, SensorKind.ODOMETRY}
    if SensorKind.IMU not in kinds and not (wheels and position):
        out.append("no IMU: roamcal's motion model is the IMU, or without one the wheel "
                   "odometry with a position source; add a sensor_msgs/Imu topic (or a CSV with "
                   "gyro_x..accel_z) as kind: imu, or nothing can be calibrated")
    if not position and wheels and SensorKind.IMU in kinds:
        out.append("no position source (GNSS or pose): the IMU and the wheel odometry are "
                   "dead-reckoned from the first keyframe, whose position and heading are fixed "
                   "(the gauge); the gyro shows the yaw-rate scale and the track width, the speed "
                   "scale rests on the accelerometer and the stops alone (held at its config "
                   "value when the solve finds it unobservable); add a NavSatFix or pose topic "
                   "for the speed scale and an absolute track")
    elif not position and (wheels or custom):
        out.append("no position source (GNSS or pose): the vehicle graph cannot run, so wheel "
                   "odometry is not calibrated, and a moving vehicle's IMU cannot be either (the "
                   "attitude-only graph holds only for a hand-held sensor: it takes every "
                   "accelerometer reading for gravity); add a NavSatFix or pose topic")
    return out


def motion_lines(kinds: set[SensorKind]) -> list[str]:
    """Say which motion model calibrate will use for these sensor kinds, and what it observes."""
    position = kinds & {SensorKind.GNSS, SensorKind.POSE}
    wheels = kinds & {SensorKind.ACKERMANN, SensorKind.DIFF_DRIVE, SensorKind.ODOMETRY}
    if SensorKind.IMU in kinds:
        if position:
            return ["motion model: the IMU (preintegrated between keyframes); the position "
                    "source makes its biases, the GNSS lever arm and the odometry observable"]
        if wheels:
            return ["motion model: the IMU, with the wheel odometry, no position source: a "
                    "dead-reckoned track from a fixed start and heading; the gyro observes the "
                    "yaw-rate scale and track width, standstill (ZUPT/ZARU) the gyro bias"]
        return []
    if wheels and position:
        src = "GNSS fixes" if SensorKind.GNSS in kinds else "poses"
        return ["motion model: the wheel odometry (no IMU): its preintegrated twist links the "
                "keyframes, roll and pitch held level; the " + src + " make its scales "
                "(speed/yaw-rate scales, wheel radii and track, or k_speed/k_steer/"
                "steer_offset) and time_offset observable, and the pose source's lever_arm/"
                "yaw_offset if estimated (its heading offset needs turns, its lever arm needs "
                "turns at speed); nothing observes roll, pitch or an IMU"]
    return []


def _sensor_entries(reports: Sequence[TopicReport], frames: dict[str, LogFrames],
                    fields: dict[str, dict[str, list[str]]], planar: dict[str, str]
                    ) -> tuple[list[_Entry], list[str]]:
    """Build the starter entries of every readable topic, and stub lines for the others.

    ``planar`` gives the pose sensors that look planar, with the reason (their comment).
    """
    from roamcal.config import default_estimate
    from roamcal.models import SPECS

    kinds = _pipeline_kinds(reports)
    attitude_only = not kinds & {SensorKind.GNSS, SensorKind.POSE} and not (
        SensorKind.IMU in kinds and kinds & {SensorKind.ACKERMANN, SensorKind.DIFF_DRIVE,
                                             SensorKind.ODOMETRY})  # IMU + wheels: vehicle
    entries: list[_Entry] = []
    stubs: list[str] = []
    seen: set[str] = set()
    for r in reports:
        if r.kind is None or r.sensor is None:
            if r.msgtype != "csv" and not r.topic.lstrip("/").startswith("tf"):
                stubs.extend(_stub(r, fields.get(r.file, {}).get(r.topic)))
            continue
        if r.sensor in seen:
            continue
        seen.add(r.sensor)
        kind = SensorKind(r.kind)
        names = SPECS[kind].param_names
        entry = _Entry(r.sensor, {"kind": kind.value})
        if r.msgtype == "csv":
            guess = _csv_guess(r)
            entry.doc["file"] = Path(r.file).name
            entry.doc["columns"] = dict(guess.plan.columns)
            entry.doc["units"] = dict(guess.plan.units)
            entry.comments["columns"] = (f"recognised by {guess.how}: "
                                         + ", ".join(f"{k} <- {v!r}"
                                                     for k, v in guess.plan.columns.items()))
            guessed = [k for k, v in guess.unit_sources.items() if v == "default"]
            from_head = [k for k, v in guess.unit_sources.items() if v == "header"]
            entry.comments["units"] = "; ".join(
                [*([f"from the header: {', '.join(from_head)}"] if from_head else []),
                 *([f"GUESSED (not in the header, check): {', '.join(guessed)}"]
                   if guessed else [])])
            place = Placement((0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                              "set me: position/rotation_rpy in the base frame (FLU, m, rad); "
                              "a CSV log carries no tf", False)
        else:
            entry.doc["topic"] = r.topic
            entry.doc["msgtype"] = r.msgtype
            place = placement(frames.get(r.file, LogFrames()), r.topic)
            frame = frames.get(r.file, LogFrames()).frame_ids.get(r.topic)
            if kind in (SensorKind.POSE, SensorKind.ODOMETRY) and frame and not place.known:
                what = "poses are given in" if kind == SensorKind.POSE else "pose is given in"
                place = replace(place, comment=(
                    f"header.frame_id {frame} is the world frame its {what}, not the sensor's: "
                    f"position/rotation_rpy place the tracked frame in the base frame (amcl, "
                    f"SLAM, wheel odometry: the base itself, 0)"))
        if kind != SensorKind.MAGNETOMETER or place.known:
            entry.doc["position"] = list(place.position)
        entry.doc["rotation_rpy"] = list(place.rotation_rpy)
        entry.comments["position" if "position" in entry.doc else "rotation_rpy"] = place.comment
        estimate = [p for p in default_estimate(kind, attitude_only=attitude_only) if p in names]
        entry.doc["estimate"] = estimate
        if kind == SensorKind.MAGNETOMETER:
            entry.comments["estimate"] = ("field (world ENU, the reading's unit) is estimated; "
                                          "to hold it fixed, drop it and set params.field")
        if kind == SensorKind.GNSS:
            entry.comments["estimate"] = ("lever_arm starts at position: (the antenna in the "
                                          "base frame)")
        if kind == SensorKind.POSE:
            entry.comments["estimate"] = POSE_ESTIMATE_NOTE
            if r.sensor in planar:
                entry.doc["planar"] = True
                entry.comments["planar"] = planar[r.sensor]
        entries.append(entry)
    return entries, stubs


def _stub(r: TopicReport, leaves: list[str] | None) -> list[str]:
    """Commented-out sensor entry for a topic roamcal cannot map by itself."""
    name = sensor_name(r.topic)
    lines = [f"  # {name}:   # {r.topic} ({r.msgtype}) is not a type roamcal maps by itself;",
             "  #   uncomment, pick kind: and map the fields: (see docs/config.md)",
             "  #   kind: ackermann   # imu | gnss | magnetometer | ackermann | diff_drive | "
             "odometry | pose",
             f"  #   topic: {r.topic}",
             f"  #   msgtype: {r.msgtype}"]
    if leaves:
        lines.append("  #   fields: {speed: ..., steer: ...}   # column: field path; this "
                     "message has:")
        lines.extend(f"  #     {leaf}" for leaf in leaves)
    else:
        lines.append("  #   fields: {...}   # the log holds no definition of this type")
    lines.append("  #   position: [0.0, 0.0, 0.0]   # set me")
    return lines


def _csv_guess(r: TopicReport) -> Any:
    from roamcal.io.csv import guess_sensors

    return next(g for g in guess_sensors(Path(r.file)) if g.plan.name == r.sensor)


def _flow(value: Any) -> str:
    """One YAML value in flow style (lists and mappings on one line)."""
    return yaml.safe_dump(value, default_flow_style=True, width=10_000, sort_keys=False).strip() \
        .removesuffix("...").strip()


POSE_ESTIMATE_NOTE = ("a pose of the tracked frame in the world (amcl/SLAM: the base itself, "
                      "leave position at 0); add lever_arm, yaw_offset to estimate its offset to "
                      "the base")


def _tf_entry(cand: TfCandidate, planar: str | None) -> _Entry:
    """The starter entry of a tf pose candidate (parent_frame/child_frame filled in)."""
    from roamcal.io.tf_poses import TF_MESSAGE

    e = _Entry(TF_SENSOR, {"kind": "pose", "topic": cand.topic, "msgtype": TF_MESSAGE,
                           "parent_frame": cand.parent_frame, "child_frame": cand.child_frame,
                           "position": [0.0, 0.0, 0.0], "rotation_rpy": [0.0, 0.0, 0.0],
                           "estimate": []})
    e.comments["parent_frame"] = (f"poses of {cand.chain} composed from tf, at the stamps where "
                                  f"the chain's first {cand.topic} link changes, the others "
                                  f"interpolated")
    e.comments["position"] = (f"the tracked frame is child_frame ({cand.child_frame}), the base "
                              f"itself")
    e.comments["estimate"] = POSE_ESTIMATE_NOTE
    if planar:
        e.doc["planar"] = True
        e.comments["planar"] = planar
    return e


def _entry_lines(e: _Entry, prefix: str = "  ") -> list[str]:
    """The YAML lines of one starter entry, its comments above their keys."""
    lines = [f"{prefix}# {h}" for h in e.header]
    lines.append(f"{prefix}{e.name}:")
    for key, value in e.doc.items():
        if e.comments.get(key):
            lines.append(f"{prefix}  # {e.comments[key]}")
        lines.append(f"{prefix}  {key}: {_flow(value)}")
    return lines


def _tf_entries(candidates: Sequence[TfCandidate], entries: list[_Entry],
                planar: dict[str, str]) -> list[str]:
    """Add the tf pose candidates: active when the log has no other position source.

    Otherwise they are commented out: the same localisation read twice (amcl_pose and amcl's
    map -> odom) would count one estimate as two independent measurements.
    """
    others = [e.name for e in entries if e.doc["kind"] in ("gnss", "pose")]
    lines: list[str] = []
    for cand in {(c.topic, c.parent_frame, c.child_frame): c for c in candidates}.values():
        e = _tf_entry(cand, planar.get(TF_SENSOR))
        if not others:
            e.header = [f"pose source from {cand.topic}: {cand.chain} (the log has no other "
                        f"position source)"]
            entries.append(e)
            others.append(e.name)
            continue
        same = (f"{cand.covered_by} gives the same estimate (frame {cand.parent_frame})"
                if cand.covered_by else f"the log has another position source "
                                        f"({', '.join(others)})")
        e.header = [f"a pose source from {cand.topic}: {cand.chain}; {same}: use one, not both "
                    f"(uncomment this and remove the other)"]
        lines.extend(f"  # {h}" for h in e.header)
        lines.extend(_entry_lines(replace(e, header=[]), prefix="  # "))
    return lines


def starter_text(reports: Sequence[TopicReport], frames: dict[str, LogFrames] | None = None,
                 fields: dict[str, dict[str, list[str]]] | None = None,
                 candidates: Sequence[TfCandidate] = (), planar: dict[str, str] | None = None
                 ) -> tuple[str, dict[str, Any], list[str]]:
    """Return the starter config's text, its document and the warnings it carries."""
    entries, stubs = _sensor_entries(reports, frames or {}, fields or {}, planar or {})
    commented = _tf_entries(candidates, entries, planar or {})
    custom = [line for line in stubs if line.startswith("  # ") and line.endswith(";")]
    warnings = readiness_warnings({SensorKind(e.doc["kind"]) for e in entries}, custom)
    files = ", ".join(dict.fromkeys(Path(r.file).name for r in reports))
    lines = [f"# roamcal starter config for {files}",
             "# Check each sensor's position/rotation_rpy (base frame: FLU, metres, rad), add",
             "# noise: and params:, and what to estimate:. Comments say where values came from.",
             *(f"# {m}" for m in motion_lines({SensorKind(e.doc["kind"]) for e in entries})),
             *(f"# WARNING: {w}" for w in warnings),
             "datum: auto", "keyframe_rate: 10", "sensors:"]
    doc: dict[str, Any] = {"datum": "auto", "keyframe_rate": 10, "sensors": {}}
    for e in entries:
        doc["sensors"][e.name] = e.doc
        lines.extend(_entry_lines(e))
    if not entries:
        lines[-1] = "sensors: {}"
    lines.extend(commented)
    lines.extend(stubs)
    return "\n".join(lines) + "\n", doc, warnings


def write_starter_config(reports: Sequence[TopicReport], path: str | Path, *,
                         force: bool = False) -> list[str]:
    """Validate and write the starter config atomically; return its warnings.

    Sensor placements come from each log's /tf_static and /tf; custom topics become commented
    stubs listing their fields; a pose chain in /tf becomes a pose sensor (commented out beside
    another position source); pose sources that look planar get ``planar: true``. LogReadError
    if nothing is readable, ConfigExists if ``path`` exists and not ``force``.
    """
    from roamcal.config import parse_config
    from roamcal.fsutil import atomic_write_text
    from roamcal.io.tf import message_fields

    target = Path(path)
    if target.exists() and not force:
        raise ConfigExists(f"{target}: exists; pass --force to replace it, or --write-config "
                           f"another file")
    if not any(r.kind for r in reports):
        files = ", ".join(dict.fromkeys(r.file for r in reports)) or str(path)
        raise LogReadError(files, "no topic of a type roamcal reads by itself (Imu, NavSatFix, "
                                  "MagneticField, Odometry, Twist*, Pose*, AckermannDrive); "
                                  "write the config by hand with fields:")
    frames, fields = {}, {}
    candidates: list[TfCandidate] = []
    planar: dict[str, str] = {}
    for file in dict.fromkeys(r.file for r in reports if r.msgtype != "csv"):
        mine = [r for r in reports if r.file == file]
        frames[file], cand = _frames_and_candidate(file, mine)
        fields[file] = message_fields(file, [r.topic for r in mine if not r.kind])
        candidates.extend([cand] if cand else [])
        poses = {r.topic: str(r.sensor) for r in mine if r.kind == "pose"}
        planar.update(_planar_sources(file, poses, cand))
    text, doc, warnings = starter_text(reports, frames, fields, candidates, planar)
    parse_config(doc, str(path))
    if yaml.safe_load(text) != doc:  # the comments must not change what the file says
        raise AssertionError("starter config text and document differ")
    atomic_write_text(target, text)
    return warnings


def _frames_and_candidate(file: str, reports: Sequence[TopicReport]
                          ) -> tuple[LogFrames, TfCandidate | None]:
    """Read a log's frames (for placements) and find its tf pose candidate."""
    from roamcal.io.tf import read_frames

    frames = read_frames(file, [r.topic for r in reports if r.kind], TF_SCAN_MESSAGES)
    return frames, tf_candidate(frames, reports) if _has_tf(reports) else None


def check_config(stream: MeasurementStream, config: Config) -> Readiness:
    """Run calibrate's up-front checks (:func:`roamcal.pipeline.check`) without solving."""
    from roamcal.pipeline import check

    return check(stream, config)


def drop_table(stream: MeasurementStream) -> Table:
    """Build the per-sensor table of what the importers read, dropped and fixed."""
    table = Table(title="import summary", title_justify="left", pad_edge=False, box=SIMPLE_HEAD,
                  caption="back/dup: stamps going back in time / repeated; no cov: messages "
                          "without usable covariance (default noise used); log time: stamps "
                          "taken from the log", caption_justify="left")
    heads = ("sensor", "kind", "source", "read", "kept", "NaN\ninf", "no\nfix", "back/\ndup",
             "no\ncov", "log\ntime")
    for col in heads:
        numeric = col not in heads[:3]
        table.add_column(col, justify="right" if numeric else "left", overflow="fold",
                         no_wrap=numeric)
    for name, data in stream.items():
        d = data.drops
        source = data.source.topic or Path(data.source.file).name
        table.add_row(escape(name), data.kind.value, escape(source), str(d.read), str(len(data)),
                      str(d.nonfinite), str(d.no_fix), f"{d.out_of_order}/{d.duplicate_stamps}",
                      str(d.default_covariance), str(d.log_time_used))
    return table


def print_drop_summary(stream: MeasurementStream, console: Console, warnings: bool = True
                       ) -> None:
    """Print the import summary table, then each sensor's warnings (once each)."""
    print_table(console, drop_table(stream))
    if warnings:
        for data in stream.values():
            for text in dict.fromkeys(data.warnings):
                console.print(f"[yellow]warning:[/] {escape(text)}", soft_wrap=True)
