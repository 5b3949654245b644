"""ROS 1 bags (uncompressed, bz2 or lz4 chunks) into sensors, through rosbags.

ROS 1 serialization is packed little-endian, so :mod:`roamcal.io.cdr` decodes the fixed-layout
types column-wise here too; the bag's own message definitions describe every type.
"""

from __future__ import annotations

from pathlib import Path

from roamcal.config import Config
from roamcal.io.rosmsg import TopicScan, read_with_rosbags, scan_with_rosbags
from roamcal.stream import SensorData


def read(path: Path, config: Config | None) -> list[SensorData]:
    """Read the configured (or all recognised) topics of a ROS 1 bag."""
    return read_with_rosbags(str(path), config, ros1=True)


def scan(path: Path, warnings: list[str] | None = None) -> list[TopicScan]:
    """List a ROS 1 bag's topics with their log times."""
    return scan_with_rosbags(str(path), ros1=True)
