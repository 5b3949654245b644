"""Importers: turn MCAP, ROS 1 bags, ROS 2 bag folders and CSV files into one MeasurementStream.

This package is the only place that imports rosbags and mcap. Each format has its own module
with a ``read(path, config) -> list[SensorData]`` function; :func:`load_stream` picks the reader
by the file's form and merges several logs into one stream.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

from roamcal.config import Config
from roamcal.errors import LogReadError
from roamcal.stream import MeasurementStream, SensorData

Reader = Callable[[Path, Config | None], list[SensorData]]


def detect_format(path: Path) -> str:
    """Return 'mcap', 'ros1', 'ros2' or 'csv' for a log path (LogReadError if none fits)."""
    if not path.exists():
        raise LogReadError(str(path), "no such file or folder")
    if path.is_dir():
        if (path / "metadata.yaml").exists():
            return "ros2"
        raise LogReadError(str(path), "a folder, but not a ROS 2 bag (it has no metadata.yaml)")
    suffix = path.suffix.lower()
    if suffix == ".mcap":
        return "mcap"
    if suffix == ".bag":
        return "ros1"
    if suffix in (".db3", ".yaml") and (path.parent / "metadata.yaml").exists():
        return "ros2"
    if suffix in (".csv", ".txt", ".tsv", ".dat"):
        return "csv"
    with path.open("rb") as fh:
        head = fh.read(16)
    if head.startswith(b"\x89MCAP"):
        return "mcap"
    if head.startswith(b"#ROSBAG V2.0"):
        return "ros1"
    raise LogReadError(
        str(path), "not a log roamcal reads: expected .mcap, a ROS 1 .bag, a ROS 2 bag folder, "
                   "or a .csv/.txt file")


def _reader(fmt: str) -> Reader:
    """Return the reader function of a format (imported lazily: rosbags is slow to import)."""
    if fmt == "csv":
        from roamcal.io import csv as mod
    elif fmt == "mcap":
        from roamcal.io import mcap as mod  # type: ignore[no-redef]
    elif fmt == "ros1":
        from roamcal.io import ros1 as mod  # type: ignore[no-redef]
    else:
        from roamcal.io import ros2 as mod  # type: ignore[no-redef]
    return mod.read


def check_distinct(logs: Sequence[str | Path]) -> None:
    """Refuse a log given twice: two arguments with the same content (by size, then SHA-256)."""
    from roamcal.fsutil import content_digest, content_size

    paths = [Path(x) for x in logs]
    for p in paths:
        detect_format(p)  # a missing file is named as such, before any hashing
    by_size: dict[int, list[Path]] = {}
    for p in paths:
        by_size.setdefault(content_size(p), []).append(p)
    for group in by_size.values():
        if len(group) < 2:
            continue
        seen: dict[str, Path] = {}
        for p in group:
            sha = content_digest(p)[1]
            if sha in seen:
                same = ("the same file" if seen[sha].resolve() == p.resolve()
                        else f"the same content as {seen[sha]}")
                raise LogReadError(str(p), f"given twice ({same}, SHA-256 {sha[:12]}); "
                                           f"name each log once")
            seen[sha] = p


def load_stream(logs: Sequence[str | Path], config: Config | None = None) -> MeasurementStream:
    """Read every log and merge them into one stream (same sensor names append in time)."""
    check_distinct(logs)
    stream = MeasurementStream()
    for log in logs:
        path = Path(log)
        for data in _reader(detect_format(path))(path, config):
            try:
                stream.add(data)
            except ValueError as err:
                raise LogReadError(str(path), str(err)) from None
    if config is not None:
        missing = [n for n in config.sensors if n not in stream]
        if missing:
            names = ", ".join(f"{n} ({config.sensors[n].source_label})" for n in missing)
            raise LogReadError(", ".join(str(x) for x in logs),
                               f"no data for configured sensor(s) {names}; check topic:/file: "
                               f"names against `roamcal inspect`")
    return stream
