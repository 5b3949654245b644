"""IMU model: preintegrated gyro and accelerometer between keyframes, with drifting biases.

Parameters: ``gyro_bias`` [rad/s], ``accel_bias`` [m/s^2] (time-varying: random walk),
``rotation_rpy`` [rad] (mounting rotation of the IMU in the base frame).
"""

from __future__ import annotations

from roamcal.models.spec import ModelSpec, NoiseSpec, ParamSpec

SPEC = ModelSpec(
    kind="imu",
    params=(
        ParamSpec("gyro_bias", (3,), "rad/s", [0.0, 0.0, 0.0], [0.01] * 3, "gyro bias (mean)"),
        ParamSpec("accel_bias", (3,), "m/s^2", [0.0, 0.0, 0.0], [0.1] * 3, "accel bias (mean)"),
        ParamSpec("rotation_rpy", (3,), "rad", [0.0, 0.0, 0.0], [0.1] * 3, "mounting rotation"),
    ),
    noise=(
        NoiseSpec("gyro", "rad/s/sqrt(Hz)", 1.0e-3, "gyro white noise density"),
        NoiseSpec("accel", "m/s^2/sqrt(Hz)", 1.0e-2, "accelerometer white noise density"),
        NoiseSpec("gyro_bias_walk", "rad/s^2/sqrt(Hz)", 1.0e-5, "gyro bias random walk"),
        NoiseSpec("accel_bias_walk", "m/s^3/sqrt(Hz)", 1.0e-4, "accel bias random walk"),
    ),
    unit_keys=("gyro", "accel"),
)
