"""Differential drive: v = (r_l·ω_l + r_r·ω_r)/2, ω = (r_r·ω_r − r_l·ω_l)/track_width."""

from __future__ import annotations

from roamcal.models.spec import ModelSpec, NoiseSpec, ParamSpec

SPEC = ModelSpec(
    kind="diff_drive",
    params=(
        ParamSpec("wheel_radius_left", (), "m", 0.1, 0.05, "left wheel radius"),
        ParamSpec("wheel_radius_right", (), "m", 0.1, 0.05, "right wheel radius"),
        ParamSpec("track_width", (), "m", 0.5, 0.2, "distance between the wheels"),
    ),
    noise=(
        NoiseSpec("speed", "m/s", 0.05, "forward speed sigma"),
        NoiseSpec("yaw_rate", "rad/s", 0.02, "yaw rate sigma"),
        NoiseSpec("lateral", "m/s", 0.05, "lateral velocity pseudo-measurement sigma"),
        NoiseSpec("vertical", "m/s", 0.1, "vertical velocity pseudo-measurement sigma"),
    ),
    unit_keys=("wheel",),
)
