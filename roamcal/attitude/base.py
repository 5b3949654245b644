"""What the attitude graph's stages share: tuning, progress hook, error type, nominal gyro."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from roamcal.errors import SolveError

Progress = Callable[[str, float | None], None]

MAG_ROBUST_K = 3.0  # Huber threshold on a magnetometer reading's whitened norm (robust: huber)


class AttitudeError(SolveError):
    """The log cannot be calibrated attitude-only (too short, no IMU, too few usable readings)."""


@dataclass(frozen=True)
class AttitudeOptions:
    """Tuning of the attitude-only graph (defaults suit a hand-held IMU at ~100 Hz)."""

    bias_interval_s: float = 20.0  # spacing of gyro-bias nodes
    tilt_floor_rad: float = 0.01  # gravity-direction sigma at rest (hand tremor, misfit)
    tilt_gain_rad: float = 1.0  # added sigma per unit of | |a|/g − 1 | (linear acceleration)
    tilt_huber_k: float = 2.0  # Huber threshold of the gravity factors, in sigmas
    mag_chunk: int = 256  # magnetometer readings per factor
    estimate_gyro_scale: bool = True  # per-axis gyro scale, from gyro + gravity (stage one)
    joint_gyro_scale: bool = True  # also free in the magnetometer stage (can trade with M)
    gyro_scale_prior_sigma: float = 0.05
    gyro_scale_min_turn_rad: float = 2 * np.pi  # an axis turned less keeps scale 1
    max_soft_iron_condition: float = 1.5  # flatter initial ellipsoids are fit artefacts
    min_mag_readings: int = 50
    held_fraction: float = 0.5  # more repeated readings than this: sample and hold
    mag_gate_sigmas: float = 4.0  # residual norms beyond this many sigmas: a disturbance
    stale_rotation_rad: float = 2e-4  # refresh reading rotations beyond this error
    max_passes: int = 6  # full solves, re-gating readings and refreshing ΔR between them
    min_duration_s: float = 5.0
    min_samples: int = 100


@dataclass(frozen=True)
class Nominal:
    """The gyro bias nodes and scale that preintegration and reading rotations are taken at.

    Each full pass adopts the solved values as the next nominal (its ΔR are then refreshed).
    """

    biases: np.ndarray  # (n_bias, 3) rad/s
    scale: np.ndarray  # (3,)


def readonly(array: np.ndarray) -> np.ndarray:
    """Return a read-only copy, so that a stage's result cannot be changed by a later stage."""
    out = np.array(array)
    out.flags.writeable = False
    return out
