"""The importers' errors: one LogReadError subclass per reader, so callers can tell them apart.

Messages are those of :class:`roamcal.errors.LogReadError` (file, topic, what is wrong and what
to do); the subclass only says which reader raised it. Errors about a ROS message itself (its
definition, its mapping to a sensor, its decoding) are :class:`RosReadError`, whichever container
(MCAP, ROS 1 bag, ROS 2 bag) carried it.
"""

from __future__ import annotations

from roamcal.errors import LogReadError


class CsvReadError(LogReadError):
    """A CSV/text log cannot be read as asked."""


class RosReadError(LogReadError):
    """A ROS message cannot be read as asked: its definition, fields or bytes."""


class McapReadError(RosReadError):
    """An MCAP file cannot be read: not MCAP, empty, or a chunk is corrupt."""


class Ros1ReadError(RosReadError):
    """A ROS 1 bag cannot be read."""


class BagIndexDamaged(Ros1ReadError):
    """rosbags cannot use a ROS 1 bag's index; the bag's chunks can still be read one by one."""


class Ros2ReadError(RosReadError):
    """A ROS 2 bag folder cannot be read."""
