"""A simulated hand-held IMU + magnetometer log, and the real hand-held log's config.

Shared by the attitude-only tests (the graph, the field-norm spread, the CLI on a CSV).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from roamcal import geometry as geo
from roamcal.config import Config, parse_config
from roamcal.stream import MeasurementStream, SensorData, SensorKind, Source

REAL = Path(__file__).resolve().parents[2] / "shared/data/real"
HANDHELD = REAL / "imu_mag_handheld.csv"
T0_NS = 1_700_000_000_000_000_000

_AXES = {"gyro": "Gyroscope {} (deg/s)", "accel": "Accelerometer {} (g)",
         "mag": "Magnetometer {} (uT)"}
IMU = {"kind": "imu", "estimate": ["gyro_bias", "gyro_scale"]}
HANDHELD_CONFIG = {"sensors": {
    "imu": {"kind": "imu", "file": "imu_mag_handheld.csv",
            "columns": {"t": "Time (s)", **{f"{k}_{a.lower()}": v.format(a)
                                            for k, v in _AXES.items() if k != "mag"
                                            for a in "XYZ"}},
            "units": {"gyro": "deg/s", "accel": "g"}, "estimate": ["gyro_bias", "gyro_scale"]},
    "mag": {"kind": "magnetometer", "file": "imu_mag_handheld.csv",
            "columns": {"t": "Time (s)", **{f"mag_{a.lower()}": _AXES["mag"].format(a)
                                            for a in "XYZ"}},
            "units": {"mag": "uT"}, "estimate": ["hard_iron", "soft_iron", "field"]},
}}


def true_calibration() -> dict[str, np.ndarray]:
    """Return the simulated sensor's true calibration (uT, rad/s)."""
    return {
        "M": np.array([[1.05, 0.03, -0.02], [0.01, 0.96, 0.04], [-0.03, 0.02, 1.01]]),
        "s": np.array([12.0, -5.0, 8.0]),  # uT
        "h": np.array([0.0, 20.0, -40.0]),  # uT, world ENU
        "bias": np.array([0.004, -0.003, 0.006]),  # rad/s
        "scale": np.array([1.01, 0.99, 1.005]),  # true rate = scale ∘ (reading − bias)
    }


def handheld_stream(duration: float = 60.0, seed: int = 1, mag_every: int = 4,
                    disturbance: tuple[float, float] | None = (40.0, 45.0),
                    with_mag: bool = True) -> tuple[MeasurementStream, dict[str, np.ndarray]]:
    """Simulate a hand-held IMU + magnetometer turned through many orientations.

    The magnetometer updates every ``mag_every`` IMU samples and holds its value in between
    (as many IMUs do); a magnet near the sensor adds 15 uT during ``disturbance``.
    """
    rng = np.random.default_rng(seed)
    true = true_calibration()
    rate = 100.0
    t = np.arange(0, duration, 1 / rate)
    w = np.zeros((len(t), 3))
    for ax in range(3):
        for _ in range(4):
            f, ph, a = rng.uniform(0.05, 0.5), rng.uniform(0, 2 * np.pi), rng.uniform(0.3, 1.0)
            w[:, ax] += a * np.sin(2 * np.pi * f * t + ph)
    w[t < 3] = 0.0
    rot = geo.quat_to_matrix(geo.integrate_gyro(t, w, np.zeros(3), t))
    gyro = w / true["scale"] + true["bias"] + rng.normal(scale=2e-4 * np.sqrt(rate),
                                                          size=w.shape)
    lin = np.zeros_like(w)
    for ax in range(3):
        lin[:, ax] = 0.3 * np.sin(2 * np.pi * rng.uniform(0.2, 1.0) * t + rng.uniform(0, 6))
    lin[t < 3] = 0.0
    accel = (np.einsum("nba,nb->na", rot, np.array([0, 0, 9.80665]) + lin)
             + rng.normal(scale=2e-3 * np.sqrt(rate), size=w.shape))
    z = (np.einsum("ab,nb->na", true["M"], np.einsum("nba,b->na", rot, true["h"]))
         + true["s"] + rng.normal(scale=0.3, size=w.shape))
    if disturbance is not None:
        z[(t >= disturbance[0]) & (t < disturbance[1])] += np.array([15.0, -8.0, 4.0])
    z = z[(np.arange(len(t)) // mag_every) * mag_every]  # sample and hold
    t_ns = T0_NS + np.round(t * 1e9).astype(np.int64)
    imu = pd.DataFrame({"t_ns": t_ns, **{f"gyro_{a}": gyro[:, i] for i, a in enumerate("xyz")},
                        **{f"accel_{a}": accel[:, i] for i, a in enumerate("xyz")}})
    stream = MeasurementStream()
    stream.add(SensorData("imu", SensorKind.IMU, imu, Source("handheld.csv")))
    if with_mag:
        table = pd.DataFrame({"t_ns": t_ns, **{f"mag_{a}": z[:, i] for i, a in enumerate("xyz")}})
        stream.add(SensorData("mag", SensorKind.MAGNETOMETER, table, Source("handheld.csv"),
                              units={"mag": "uT"}))
    return stream, true


def attitude_config(**mag_extra: object) -> Config:
    """Return the config of the simulated log: IMU and magnetometer, calibration estimated."""
    mag_cfg = {"kind": "magnetometer", "units": {"mag": "uT"},
               "estimate": ["hard_iron", "soft_iron", "field"], **mag_extra}
    return parse_config({"sensors": {"imu": IMU, "mag": mag_cfg}})
