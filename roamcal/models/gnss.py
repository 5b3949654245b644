"""GNSS model: antenna position = p + R·lever_arm, in the local ENU frame at the datum.

Parameter ``lever_arm`` [m] is the antenna position in the base frame (defaults to the
sensor's ``position``). A robust kernel keeps a jumping fix from dragging the solution.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from roamcal.models.spec import ModelSpec, NoiseSpec, ParamSpec

if TYPE_CHECKING:
    import gtsam

SPEC = ModelSpec(
    kind="gnss",
    params=(ParamSpec("lever_arm", (3,), "m", [0.0, 0.0, 0.0], [0.5] * 3, "antenna position"),),
    noise=(
        NoiseSpec("position", "m", 1.0, "fix sigma when the message has no covariance"),
        NoiseSpec("vertical", "m", 2.0, "vertical sigma when the message has no covariance"),
        NoiseSpec("robust_k", "sigma", 3.0, "robust kernel threshold, in sigmas"),
    ),
    unit_keys=("position",),
)


def noise_model(sigma: np.ndarray, robust: str, k: float) -> gtsam.noiseModel.Base:
    """Return the fix's Gaussian model, wrapped in a Huber or Cauchy kernel when asked."""
    import gtsam

    base = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigma, dtype=float))
    if robust == "huber":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(k), base)
    if robust == "cauchy":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(k), base)
    return base


def add_factors(graph: gtsam.NonlinearFactorGraph, pose_keys: list[int], enu: np.ndarray,
                sigma: np.ndarray, robust: str, k: float, lever_key: int | None,
                lever_arm: np.ndarray) -> None:
    """Add one GPS factor per fix at its own keyframe: antenna = p + R·lever_arm."""
    import gtsam

    for key, z, s in zip(pose_keys, enu, sigma, strict=True):
        model = noise_model(s, robust, k)
        if lever_key is None:
            graph.add(gtsam.GPSFactorArm(key, z, lever_arm, model))
        else:
            graph.add(gtsam.GPSFactorArmCalib(key, lever_key, z, model))
