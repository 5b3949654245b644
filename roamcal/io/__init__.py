"""Importers: turn MCAP, ROS 1 bags, ROS 2 bag folders and CSV files into one MeasurementStream.

This package is the only place that imports rosbags and mcap. :data:`FORMATS` is the format
registry: how each format is recognised and which module reads it, each module offering
``read(path, config) -> list[SensorData]`` (:class:`LogReader`) and raising its own
:mod:`roamcal.io.errors` class. :func:`load_stream` picks the reader by the file's form and
merges several logs into one stream. Adding a format means one module and one line here.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, cast

from roamcal.config import Config
from roamcal.errors import LogReadError
from roamcal.stream import MeasurementStream, SensorData


class LogReader(Protocol):
    """What a format module offers: one log read into sensor tables."""

    def read(self, path: Path, config: Config | None) -> list[SensorData]:
        """Read the configured (or, without a config, all recognised) sensors of one log."""
        ...


@dataclass(frozen=True)
class Format:
    """One log format: how a path is recognised as it, and the module that reads it."""

    module: str  # imported on first use: rosbags and mcap are slow to import
    suffixes: tuple[str, ...] = ()
    magic: bytes = b""  # the file's first bytes, for files whose suffix says nothing
    folder: bool = False  # a bag folder (metadata.yaml); its suffixes name files inside one

    def named(self, path: Path) -> bool:
        """Tell whether the path's form (folder, suffix) says it is this format."""
        if not self.folder:
            return path.suffix.lower() in self.suffixes
        if path.is_dir():
            return (path / "metadata.yaml").exists()
        return path.suffix.lower() in self.suffixes and (path.parent / "metadata.yaml").exists()

    def reader(self) -> LogReader:
        """Import and return the format's module."""
        return cast(LogReader, importlib.import_module(self.module))


#: The formats roamcal reads, by the name :func:`detect_format` returns.
FORMATS: dict[str, Format] = {
    "mcap": Format("roamcal.io.mcap", (".mcap",), magic=b"\x89MCAP"),
    "ros1": Format("roamcal.io.ros1", (".bag",), magic=b"#ROSBAG V2.0"),
    "ros2": Format("roamcal.io.ros2", (".db3", ".yaml"), folder=True),
    "csv": Format("roamcal.io.csv", (".csv", ".txt", ".tsv", ".dat")),
}


def detect_format(path: Path) -> str:
    """Return the :data:`FORMATS` name of a log path (LogReadError if none fits)."""
    if not path.exists():
        raise LogReadError(str(path), "no such file or folder")
    if path.is_dir():
        for name, fmt in FORMATS.items():
            if fmt.folder and fmt.named(path):
                return name
        raise LogReadError(str(path), "a folder, but not a ROS 2 bag (it has no metadata.yaml)")
    for name, fmt in FORMATS.items():
        if fmt.named(path):
            return name
    with path.open("rb") as fh:
        head = fh.read(16)
    for name, fmt in FORMATS.items():
        if fmt.magic and head.startswith(fmt.magic):
            return name
    raise LogReadError(
        str(path), "not a log roamcal reads: expected .mcap, a ROS 1 .bag, a ROS 2 bag folder, "
                   "or a .csv/.txt file")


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


#: Longest time one stream may span: its sensors share one drive's clock.
MAX_SPAN_NS = 2 * 86_400 * 10**9


def _check_span(stream: MeasurementStream, logs: Sequence[str | Path]) -> None:
    """Refuse sensors whose stamps lie days apart (two clocks, or logs of different days)."""
    starts = {n: int(d.t_ns[0]) for n, d in stream.items() if len(d)}
    ends = {n: int(d.t_ns[-1]) for n, d in stream.items() if len(d)}
    if not starts or max(ends.values()) - min(starts.values()) <= MAX_SPAN_NS:
        return
    early, late = min(starts, key=starts.__getitem__), max(ends, key=ends.__getitem__)
    days = (ends[late] - starts[early]) * 1e-9 / 86_400
    raise LogReadError(", ".join(str(x) for x in logs),
                       f"the sensors' stamps span {days:.3g} days ({early} starts at "
                       f"{starts[early] * 1e-9:.6g} s, {late} ends at {ends[late] * 1e-9:.6g} s "
                       f"since its epoch): one calibration reads one drive on one clock; check "
                       f"the time columns and units, or calibrate each drive on its own")


def load_stream(logs: Sequence[str | Path], config: Config | None = None) -> MeasurementStream:
    """Read every log and merge them into one stream (same sensor names append in time)."""
    check_distinct(logs)
    stream = MeasurementStream()
    for log in logs:
        path = Path(log)
        for data in FORMATS[detect_format(path)].reader().read(path, config):
            try:
                stream.add(data)
            except ValueError as err:
                raise LogReadError(str(path), str(err)) from None
    _check_span(stream, logs)
    if config is not None:
        missing = [n for n in config.sensors if n not in stream]
        if missing:
            names = ", ".join(f"{n} ({config.sensors[n].source_label})" for n in missing)
            raise LogReadError(", ".join(str(x) for x in logs),
                               f"no data for configured sensor(s) {names}; check topic:/file: "
                               f"names against `roamcal inspect`")
    return stream
