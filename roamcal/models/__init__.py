"""Sensor models, one module per kind: its parameters, noise defaults and factor."""

from __future__ import annotations

from roamcal.kinds import SensorKind
from roamcal.models import ackermann, diff_drive, gnss, imu, magnetometer, odometry, pose
from roamcal.models.spec import ModelSpec, NoiseSpec, ParamSpec

SPECS: dict[SensorKind, ModelSpec] = {
    SensorKind.IMU: imu.SPEC,
    SensorKind.GNSS: gnss.SPEC,
    SensorKind.MAGNETOMETER: magnetometer.SPEC,
    SensorKind.ACKERMANN: ackermann.SPEC,
    SensorKind.DIFF_DRIVE: diff_drive.SPEC,
    SensorKind.ODOMETRY: odometry.SPEC,
    SensorKind.POSE: pose.SPEC,
}

__all__ = ["SPECS", "ModelSpec", "NoiseSpec", "ParamSpec"]
