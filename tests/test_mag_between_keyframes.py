"""The vehicle graph's magnetometer sees the attitude between keyframes as the gyro does.

Bumps rock the vehicle at 0.3-1 Hz, faster than a chord between 10 Hz keyframes follows: the
chord's attitude error, seen through the 45 µT field, biased hard iron z by about 50 nT and soft
iron [2, 2] by 1e-3 on a noiseless drive.
"""

from __future__ import annotations

import numpy as np

from roamcal.config import parse_config
from roamcal.sim import SimOptions, simulate
from roamcal.vehicle.calibrate import calibrate


def test_noiseless_bumpy_drive_gives_the_true_iron_terms() -> None:
    sim = simulate(SimOptions(duration_s=90.0, seed=3, noiseless=True))
    sol = calibrate(sim.stream, parse_config(sim.config))
    truth = sim.calibration["sensors"]["mag"]
    hard = sol.param("mag", "hard_iron").value - np.asarray(truth["hard_iron"]["value"])
    soft = sol.param("mag", "soft_iron").value - np.asarray(truth["soft_iron"]["value"])
    assert np.all(np.abs(hard) < 15e-9), hard  # tesla; the chord gave -53 nT on z
    assert np.all(np.abs(soft) < 5e-4), soft  # the chord gave 1.3e-3 on [2, 2]
