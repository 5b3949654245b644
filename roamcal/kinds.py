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
    variance_groups: tuple[tuple[str, ...], ...] | None = None  # None: all variances one group

    @property
    def groups(self) -> tuple[tuple[str, ...], ...]:
        """The variance columns that are usable or unknown together (one covariance diagonal)."""
        return self.variance_groups if self.variance_groups is not None else (
            (self.variances,) if self.variances else ())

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
        variance_groups=tuple(tuple(f"var_{a}_{x}" for x in _XYZ) for a in ("gyro", "accel")),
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
        required=(("speed", "steer"),), variances=("var_speed", "var_steer"),
        variance_groups=(("var_speed",), ("var_steer",)),
    ),
    SensorKind.DIFF_DRIVE: KindColumns(
        required=(("wheel_left", "wheel_right"),),
        variances=("var_wheel_left", "var_wheel_right"),
        variance_groups=(("var_wheel_left",), ("var_wheel_right",)),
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


@dataclass(frozen=True)
class Plausible:
    """The values a stream column can physically hold (SI units, as the importers convert).

    ``refuse``: a value outside means a wrong column or unit for the whole file (a latitude of
    91°), so the import stops with an error; otherwise the reading is absurd on its own (a bit
    flip, 1e308 in one cell) and its row is dropped and counted, as a NaN row is.
    """

    lo: float
    hi: float
    unit: str
    refuse: bool = False


_MAG_ANY = 1e9  # magnetometer values keep their source's unit (T, uT, nT, gauss or counts)
_RAW_ANY = 1e9  # ackermann speed and steer are in the vehicle's raw units

#: Plausible range of every value column, by column name (a name means one thing in every
#: kind); columns not listed (quaternions, status) are checked elsewhere or not at all.
PLAUSIBLE: dict[str, Plausible] = {
    **{f"gyro_{x}": Plausible(-100.0, 100.0, "rad/s") for x in _XYZ},
    **{f"accel_{x}": Plausible(-1000.0, 1000.0, "m/s^2") for x in _XYZ},
    "lat": Plausible(-90.0, 90.0, "deg", refuse=True),
    "lon": Plausible(-180.0, 360.0, "deg", refuse=True),
    "alt": Plausible(-12_000.0, 100_000.0, "m"),
    **{c: Plausible(-1e7, 1e7, "m") for c in _XYZ},
    **{f"mag_{x}": Plausible(-_MAG_ANY, _MAG_ANY, "field unit") for x in _XYZ},
    "speed": Plausible(-_RAW_ANY, _RAW_ANY, "raw unit"),
    "steer": Plausible(-_RAW_ANY, _RAW_ANY, "raw unit"),
    "wheel_left": Plausible(-1e4, 1e4, "rad/s"),
    "wheel_right": Plausible(-1e4, 1e4, "rad/s"),
    **{f"v{x}": Plausible(-1000.0, 1000.0, "m/s") for x in _XYZ},
    **{f"w{x}": Plausible(-100.0, 100.0, "rad/s") for x in _XYZ},
}

#: How far a pose source's quaternion norm may be from 1 (float32 messages are within 1e-6).
QUATERNION_NORM_TOLERANCE = 1e-3
