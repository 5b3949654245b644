"""Twist odometry (nav_msgs/Odometry, TwistStamped): v_x = speed_scale·z_vx, ω_z = yaw_rate_scale·z_wz."""

from __future__ import annotations

from roamcal.models.spec import ModelSpec, NoiseSpec, ParamSpec

SPEC = ModelSpec(
    kind="odometry",
    params=(
        ParamSpec("speed_scale", (), "1", 1.0, 0.2, "forward speed scale"),
        ParamSpec("yaw_rate_scale", (), "1", 1.0, 0.2, "yaw rate scale"),
    ),
    noise=(
        NoiseSpec("speed", "m/s", 0.05, "forward speed sigma"),
        NoiseSpec("yaw_rate", "rad/s", 0.02, "yaw rate sigma"),
        NoiseSpec("lateral", "m/s", 0.05, "lateral velocity pseudo-measurement sigma"),
        NoiseSpec("vertical", "m/s", 0.1, "vertical velocity pseudo-measurement sigma"),
    ),
    unit_keys=("speed", "yaw_rate"),
)
