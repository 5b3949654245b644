"""The config the tests calibrate the real Husky log with (one place for every test).

The same config as bench/husky.py's: the IMU placement robot_localization's launch publishes
(its roll contradicts gravity, which roamcal notices), lever arm and odometry scales estimated.
"""

from __future__ import annotations

HUSKY_CONFIG = {"datum": "auto", "sensors": {
    "imu": {"kind": "imu", "topic": "/imu/data", "position": [0, -0.3, 0.52],
            "rotation_rpy": [-1.5707963, 0, 1.5707963],
            "estimate": ["gyro_bias", "accel_bias", "rotation_rpy"],
            "noise": {"gyro": 0.005, "accel": 0.05, "gyro_bias_walk": 1e-4,
                      "accel_bias_walk": 1e-3}},
    "gps": {"kind": "gnss", "topic": "/fix", "estimate": ["lever_arm"]},
    "odom": {"kind": "odometry", "topic": "/husky_velocity_controller/odom",
             "estimate": ["speed_scale", "yaw_rate_scale"]}}}
