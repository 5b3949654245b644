"""The real Husky log and the config the benchmarks calibrate it with (one place for both)."""

from __future__ import annotations

from pathlib import Path

REAL = Path(__file__).resolve().parents[2] / "shared/data/real/husky_gps_imu_odom.bag"

#: IMU placement as robot_localization's launch publishes it (roll/yaw ±π/2: roamcal's gravity
#: check notices the roll is wrong), lever arm and odometry scales estimated.
HUSKY_CONFIG = {"datum": "auto", "sensors": {
    "imu": {"kind": "imu", "topic": "/imu/data", "position": [0, -0.3, 0.52],
            "rotation_rpy": [-1.5707963, 0, 1.5707963],
            "estimate": ["gyro_bias", "accel_bias", "rotation_rpy"],
            "noise": {"gyro": 0.005, "accel": 0.05, "gyro_bias_walk": 1e-4,
                      "accel_bias_walk": 1e-3}},
    "gps": {"kind": "gnss", "topic": "/fix", "estimate": ["lever_arm"]},
    "odom": {"kind": "odometry", "topic": "/husky_velocity_controller/odom",
             "estimate": ["speed_scale", "yaw_rate_scale"]}}}
