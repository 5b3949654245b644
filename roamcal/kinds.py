"""The sensor kinds and the columns each kind's table holds (no pandas: config imports this).

:mod:`roamcal.stream` re-exports these names; its docstring describes every kind's columns.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum


class SensorKind(StrEnum):
    """The sensor kinds roamcal models; values are the config's ``kind:`` strings."""

    IMU = "imu"
    GNSS = "gnss"
    MAGNETOMETER = "magnetometer"
    ACKERMANN = "ackermann"
    DIFF_DRIVE = "diff_drive"
    ODOMETRY = "odometry"
    POSE = "pose"


@dataclass(frozen=True)
class KindColumns:
    """The columns a kind's table holds: required value sets (any one of them), optional ones."""

    required: tuple[tuple[str, ...], ...]
    optional: tuple[str, ...] = ()
    variances: tuple[str, ...] = ()

    @property
    def all_values(self) -> tuple[str, ...]:
        """Every value column this kind may hold, required ones first."""
        seen: list[str] = []
        for group in (*self.required, self.optional):
            seen.extend(c for c in group if c not in seen)
        return tuple(seen)


_XYZ = ("x", "y", "z")
_QUAT = ("qw", "qx", "qy", "qz")

KIND_COLUMNS: dict[SensorKind, KindColumns] = {
    SensorKind.IMU: KindColumns(
        required=(("gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z"),),
        optional=_QUAT,
        variances=tuple(f"var_{a}_{x}" for a in ("gyro", "accel") for x in _XYZ),
    ),
    SensorKind.GNSS: KindColumns(
        required=(("lat", "lon", "alt"), _XYZ),
        optional=("status",),
        variances=("var_e", "var_n", "var_u"),
    ),
    SensorKind.MAGNETOMETER: KindColumns(
        required=(("mag_x", "mag_y", "mag_z"),), variances=("var_mag_x", "var_mag_y", "var_mag_z")
    ),
    SensorKind.ACKERMANN: KindColumns(
        required=(("speed", "steer"),), variances=("var_speed", "var_steer")
    ),
    SensorKind.DIFF_DRIVE: KindColumns(
        required=(("wheel_left", "wheel_right"),),
        variances=("var_wheel_left", "var_wheel_right"),
    ),
    SensorKind.ODOMETRY: KindColumns(
        required=(("vx", "vy", "vz", "wx", "wy", "wz"),),
        optional=(*_XYZ, *_QUAT),
        variances=("var_vx", "var_vy", "var_vz", "var_wx", "var_wy", "var_wz"),
    ),
    SensorKind.POSE: KindColumns(
        required=((*_XYZ, *_QUAT),),
        variances=("var_x", "var_y", "var_z", "var_roll", "var_pitch", "var_yaw"),
    ),
}
