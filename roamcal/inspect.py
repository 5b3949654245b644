"""What a log holds, before any calibration: topics, rates, gaps, the role roamcal gives each.

Also the starter config (`roamcal inspect --write-config`) and the per-sensor summary of what
the importers dropped, which the CLI prints after reading logs.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from rich.box import SIMPLE_HEAD
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from roamcal.errors import LogReadError
from roamcal.io import detect_format
from roamcal.io.rosmsg import TopicScan, default_kind, sensor_name
from roamcal.stream import MeasurementStream, SensorKind

#: Parameters a starter config proposes to estimate, per kind.
STARTER_ESTIMATE: dict[SensorKind, tuple[str, ...]] = {
    SensorKind.IMU: ("gyro_bias", "accel_bias"),
    SensorKind.GNSS: ("lever_arm",),
    SensorKind.MAGNETOMETER: ("hard_iron", "soft_iron"),
    SensorKind.ACKERMANN: ("k_speed", "k_steer", "steer_offset"),
    SensorKind.DIFF_DRIVE: ("wheel_radius_left", "wheel_radius_right", "track_width"),
    SensorKind.ODOMETRY: ("speed_scale", "yaw_rate_scale"),
    SensorKind.POSE: (),
}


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


def _report(file: str, scan: TopicScan, name: str | None) -> TopicReport:
    """Summarise one topic's log times."""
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
    kind = default_kind(scan.info.msgtype, scan.info.topic)
    return TopicReport(
        file=file, topic=scan.info.topic, msgtype=scan.info.msgtype, count=n,
        rate_hz=(n - 1) / span if span > 0 else 0.0,
        start_s=float(t[0]) * 1e-9 if n else 0.0, end_s=float(t[-1]) * 1e-9 if n else 0.0,
        span_s=span, largest_gap_s=largest, gaps=gaps,
        kind=kind.value if kind else None, sensor=name if kind else None,
    )


def scan_log(path: Path, warnings: list[str] | None = None) -> list[TopicScan]:
    """List a log's topics with their log times, whatever its format."""
    fmt = detect_format(path)
    if fmt == "mcap":
        from roamcal.io import mcap as mod
    elif fmt == "ros1":
        from roamcal.io import ros1 as mod  # type: ignore[no-redef]
    elif fmt == "ros2":
        from roamcal.io import ros2 as mod  # type: ignore[no-redef]
    else:
        raise LogReadError(str(path), "inspect reads MCAP files and ROS bags; a CSV file has no "
                                      "topics (map its columns in the config instead)")
    return mod.scan(path, warnings)


def inspect_logs(paths: Sequence[str | Path], warnings: list[str] | None = None
                 ) -> list[TopicReport]:
    """Summarise every topic of every log; damage warnings are appended to ``warnings``."""
    reports: list[TopicReport] = []
    for log in paths:
        scans = sorted(scan_log(Path(log), warnings), key=lambda s: s.info.topic)
        for scan in scans:
            reports.append(_report(str(log), scan, sensor_name(scan.info.topic)))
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
            role = escape(f"{r.kind} ({r.sensor})") if r.kind else "-"
            table.add_row(escape(r.topic), r.msgtype.rsplit("/", 1)[-1], str(r.count),
                          f"{r.rate_hz:.2f}",
                          f"{r.span_s:.1f}", f"{r.largest_gap_s:.3f}", str(r.gaps), role)
        tables.append(table)
    return tables


def starter_config(reports: Iterable[TopicReport]) -> dict[str, Any]:
    """Return a config (contract schema) naming every topic roamcal can read, to edit."""
    from roamcal.models import SPECS

    sensors: dict[str, Any] = {}
    for r in reports:
        if r.kind is None or r.sensor is None or r.sensor in sensors:
            continue
        kind = SensorKind(r.kind)
        names = SPECS[kind].param_names
        sensors[r.sensor] = {
            "kind": kind.value,
            "topic": r.topic,
            "msgtype": r.msgtype,
            "position": [0.0, 0.0, 0.0],
            "rotation_rpy": [0.0, 0.0, 0.0],
            "estimate": [p for p in STARTER_ESTIMATE[kind] if p in names],
        }
    return {"datum": "auto", "keyframe_rate": 10, "sensors": sensors}


def write_starter_config(reports: Sequence[TopicReport], path: str | Path) -> None:
    """Validate and write the starter config atomically (LogReadError if nothing is readable)."""
    from roamcal.config import parse_config
    from roamcal.fsutil import atomic_write_text

    doc = starter_config(reports)
    if not doc["sensors"]:
        files = ", ".join(dict.fromkeys(r.file for r in reports)) or str(path)
        raise LogReadError(files, "no topic of a type roamcal reads by itself (Imu, NavSatFix, "
                                  "MagneticField, Odometry, Twist*, Pose*, AckermannDrive); "
                                  "write the config by hand with fields:")
    parse_config(doc, str(path))
    files = ", ".join(dict.fromkeys(Path(r.file).name for r in reports))
    header = (f"# roamcal starter config for {files}\n"
              "# Set each sensor's position/rotation_rpy in the base frame (FLU, metres, rad),\n"
              "# its noise: and params:, and what to estimate:. Custom message types need\n"
              "# a sensor entry with kind:, topic: and fields: {column: field.path}.\n")
    atomic_write_text(path, header + yaml.safe_dump(doc, sort_keys=False,
                                                      default_flow_style=None))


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
    console.print(drop_table(stream))
    if warnings:
        for data in stream.values():
            for text in dict.fromkeys(data.warnings):
                console.print(f"[yellow]warning:[/] {escape(text)}", soft_wrap=True)
