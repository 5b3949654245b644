"""KITTI's IMU and GPS as the gtsam wheel ships them (its IMUKittiExampleGPS data): a car, 471 s.

``KittiEquivBiasedImu.txt``: 100 Hz, body frame z up, one first sample then a 1.9 s gap;
``KittiGps_converted.txt``: 1 Hz fixes already in a local metric frame (x, y, z). The sigmas are
the example's (``KittiEquivBiasedImu_metadata.txt``; GPS 0.07 m² as the example's precision).

Usage: python bench/kitti.py   (prints iterations, cost, seconds and the estimates)
"""

from __future__ import annotations

import os
import time
from typing import Any

import numpy as np
import pandas as pd

from roamcal.stream import MeasurementStream, SensorData, SensorKind, Source


def data_dir() -> str:
    """Return the gtsam wheel's Data folder (holding the KITTI files)."""
    import gtsam

    return os.path.join(os.path.dirname(gtsam.__file__), "Data")


def kitti_stream() -> MeasurementStream:
    """Return the KITTI IMU and GPS as a stream (stamps in ns, fixes as x/y/z metres)."""
    d = data_dir()
    imu = np.loadtxt(os.path.join(d, "KittiEquivBiasedImu.txt"), skiprows=1)
    gps = np.loadtxt(os.path.join(d, "KittiGps_converted.txt"), skiprows=1, delimiter=",")
    t_imu = np.round(imu[:, 0] * 1e9).astype(np.int64)
    imu_tab = pd.DataFrame({"t_ns": t_imu,
                            **{f"gyro_{a}": imu[:, 5 + i] for i, a in enumerate("xyz")},
                            **{f"accel_{a}": imu[:, 2 + i] for i, a in enumerate("xyz")}})
    gps_tab = pd.DataFrame({"t_ns": np.round(gps[:, 0] * 1e9).astype(np.int64),
                            "x": gps[:, 1], "y": gps[:, 2], "z": gps[:, 3]})
    stream = MeasurementStream()
    stream.add(SensorData("imu", SensorKind.IMU, imu_tab, Source("KittiEquivBiasedImu.txt")))
    stream.add(SensorData("gps", SensorKind.GNSS, gps_tab, Source("KittiGps_converted.txt")))
    return stream


#: The example's IMU noise; the GPS at its 0.07 m² variance; lever arm and time offset free.
KITTI_CONFIG: dict[str, Any] = {"sensors": {
    "imu": {"kind": "imu", "file": "KittiEquivBiasedImu.txt",
            "estimate": ["gyro_bias", "accel_bias"],
            "noise": {"gyro": 0.000175, "accel": 0.01, "gyro_bias_walk": 2.91e-6,
                      "accel_bias_walk": 0.000167}},
    "gps": {"kind": "gnss", "file": "KittiGps_converted.txt",
            "estimate": ["lever_arm", "time_offset"],
            "noise": {"position": 0.265, "vertical": 0.265}}}}


def main() -> None:
    """Calibrate KITTI and print what the solve did."""
    from roamcal.config import parse_config
    from roamcal.vehicle.calibrate import LAST_STAGES, calibrate

    tic = time.perf_counter()
    sol = calibrate(kitti_stream(), parse_config(KITTI_CONFIG))
    s = sol.solver
    print(f"KITTI: {s.iterations} iterations, converged {s.converged}, cost "
          f"{s.initial_error:.4g} -> {s.final_error:.4g}, {time.perf_counter() - tic:.1f} s")
    for st in LAST_STAGES:
        print(f"  stage {st.name}: {st.iterations} iterations, {st.initial_error:.4g} -> "
              f"{st.final_error:.4g}")
    for p in sol.params:
        if p.estimated:
            print(f"  {p.key}: {np.round(p.value, 5).tolist()} ± "
                  f"{None if p.sigma is None else np.round(p.sigma, 5).tolist()}")
    for name, r in sol.residuals.items():
        print(f"  {name}: {r.downweighted} of {len(r.table)} down-weighted")


if __name__ == "__main__":
    main()
