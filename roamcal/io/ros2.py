"""ROS 2 bag folders (metadata.yaml with sqlite3 .db3 or .mcap storage) into sensors.

Uncompressed MCAP storage files are plain MCAP, so they go through the fast chunk reader of
:mod:`roamcal.io.mcap`; sqlite3 storage (and compressed bags) go through rosbags, which reads the
definitions the bag carries and falls back to the standard ROS 2 types for bags without them.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import yaml

from roamcal.config import Config
from roamcal.io import mcap
from roamcal.io.errors import Ros2ReadError
from roamcal.io.ros.reader import read_bag, scan_bag
from roamcal.io.ros.types import TopicScan
from roamcal.stream import SensorData


def bag_folder(path: Path) -> Path:
    """Return the bag folder for a folder, its metadata.yaml or one of its storage files."""
    return path if path.is_dir() else path.parent


def check_folder(folder: Path) -> None:
    """Refuse a bag folder whose metadata.yaml is unreadable or not UTF-8 text."""
    meta = folder / "metadata.yaml"
    try:
        raw = meta.read_bytes()
    except OSError as err:
        raise Ros2ReadError(str(folder), f"cannot read metadata.yaml ({err.strerror})") from None
    try:
        raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise Ros2ReadError(str(folder), f"metadata.yaml is not UTF-8 text (byte {err.start} of "
                                         f"{len(raw)}); the bag folder is damaged: restore "
                                         f"metadata.yaml (`ros2 bag reindex` rebuilds it)"
                            ) from None


def mcap_files(folder: Path) -> list[Path] | None:
    """Return the storage files of an uncompressed MCAP-storage bag (None: use rosbags)."""
    try:
        meta = yaml.safe_load((folder / "metadata.yaml").read_text())
        info = meta["rosbag2_bagfile_information"]
        if info.get("storage_identifier") != "mcap" or info.get("compression_mode") not in (
                None, "", "none", "NONE"):
            return None
        files = [folder / name for name in info["relative_file_paths"]]
    except (OSError, ValueError, yaml.YAMLError, KeyError, TypeError, AttributeError):
        return None
    return files if files and all(f.is_file() for f in files) else None


def read(path: Path, config: Config | None) -> list[SensorData]:
    """Read the configured (or all recognised) topics of a ROS 2 bag folder."""
    folder = bag_folder(path)
    check_folder(folder)
    files = mcap_files(folder)
    tf_poses = config is not None and any(s.parent_frame for s in config.sensors.values())
    if files is None or (tf_poses and len(files) > 1):
        # a tf chain needs the whole bag at once: /tf_static is recorded in the first file only
        return read_bag(str(folder), config, ros1=False)
    out: list[SensorData] = []
    for file in files:
        for data in mcap.read(file, config):
            data.source = replace(data.source, file=str(folder))
            out.append(data)
    return out


def scan(path: Path, warnings: list[str] | None = None) -> list[TopicScan]:
    """List a ROS 2 bag's topics with their log times."""
    folder = bag_folder(path)
    check_folder(folder)
    files = mcap_files(folder)
    if files is None:
        return scan_bag(str(folder), ros1=False)
    merged: dict[str, TopicScan] = {}
    for file in files:
        for s in mcap.scan(file, warnings):
            old = merged.get(s.info.topic)
            if old is None:
                merged[s.info.topic] = s
            else:
                t = np.sort(np.concatenate([old.log_ns, s.log_ns]))
                merged[s.info.topic] = TopicScan(replace(old.info, count=len(t)), t)
    return list(merged.values())
