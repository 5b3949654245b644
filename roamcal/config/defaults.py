"""What a config made for the user estimates, per sensor kind: the one table.

A run without a config (:func:`roamcal.pipeline.config_from_stream`), a starter config
(``roamcal inspect --write-config``) and the simulator's config all take their ``estimate:``
lists from :func:`default_estimate`.
"""

from __future__ import annotations

from collections.abc import Collection

from roamcal.kinds import SensorKind

#: The usual parameters of each kind (wheelbase stays fixed: it trades with k_steer). In real logs
#: GNSS and wheel stamps are routinely late against the IMU clock (the Husky's GNSS by 0.6-1 s),
#: and an unmodelled lag shows up as a lever arm along the travel, so time_offset is estimated.
DEFAULT_ESTIMATE: dict[SensorKind, tuple[str, ...]] = {
    SensorKind.IMU: ("gyro_bias", "accel_bias"),
    SensorKind.GNSS: ("lever_arm", "time_offset"),
    SensorKind.MAGNETOMETER: ("hard_iron", "soft_iron", "field"),
    SensorKind.ACKERMANN: ("k_speed", "k_steer", "steer_offset", "time_offset"),
    SensorKind.DIFF_DRIVE: ("wheel_radius_left", "wheel_radius_right", "track_width",
                            "time_offset"),
    SensorKind.ODOMETRY: ("speed_scale", "yaw_rate_scale", "time_offset"),
    SensorKind.POSE: (),
}


def default_estimate(kind: SensorKind, *, attitude_only: bool = False,
                     known: Collection[str] = ()) -> tuple[str, ...]:
    """Return what a config made for the user estimates for a kind.

    An attitude-only log (IMU, no position source) also estimates the IMU's gyro_scale: turning
    the sensor shows it. Parameters in ``known`` have a true value the caller gives (the
    simulator's magnetic field), so they are held fixed, not estimated.
    """
    usual = DEFAULT_ESTIMATE[kind]
    if attitude_only and kind == SensorKind.IMU:
        usual = (*usual, "gyro_scale")
    return tuple(p for p in usual if p not in known)
