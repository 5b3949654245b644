"""Sensor models, one module per kind: its parameters, noise defaults and its sensor object.

``SPECS`` (what the config validator and the calibration writer read) loads without gtsam;
``SENSORS`` gives the class behind :class:`~roamcal.models.sensor.Sensor` of each kind that
the vehicle graph builds. Adding a kind: one module here, one line in each table.
"""

from __future__ import annotations

from roamcal.kinds import SensorKind
from roamcal.models import ackermann, diff_drive, gnss, imu, magnetometer, odometry, pose
from roamcal.models.sensor import Sensor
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

SENSORS: dict[SensorKind, type[Sensor]] = {
    SensorKind.IMU: imu.ImuSensor,
    SensorKind.GNSS: gnss.GnssSensor,
    SensorKind.MAGNETOMETER: magnetometer.MagSensor,
    SensorKind.ACKERMANN: ackermann.AckermannSensor,
    SensorKind.DIFF_DRIVE: diff_drive.DiffDriveSensor,
    SensorKind.ODOMETRY: odometry.OdometrySensor,
    SensorKind.POSE: pose.PoseSensor,
}

__all__ = ["SENSORS", "SPECS", "ModelSpec", "NoiseSpec", "ParamSpec", "Sensor"]
