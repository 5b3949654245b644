"""ROS 2 bag folders (metadata.yaml with sqlite3 .db3 or .mcap storage) into sensors.

rosbags reads both storage back ends and the definitions the bag carries; bags recorded without
definitions fall back to the standard ROS 2 types.
"""

from __future__ import annotations

from pathlib import Path

from roamcal.config import Config
from roamcal.io.rosmsg import TopicScan, read_with_rosbags, scan_with_rosbags
from roamcal.stream import SensorData


def _folder(path: Path) -> Path:
    """Return the bag folder for a folder, its metadata.yaml or one of its storage files."""
    return path if path.is_dir() else path.parent


def read(path: Path, config: Config | None) -> list[SensorData]:
    """Read the configured (or all recognised) topics of a ROS 2 bag folder."""
    return read_with_rosbags(str(_folder(path)), config, ros1=False)


def scan(path: Path, warnings: list[str] | None = None) -> list[TopicScan]:
    """List a ROS 2 bag's topics with their log times."""
    return scan_with_rosbags(str(_folder(path)), ros1=False)
