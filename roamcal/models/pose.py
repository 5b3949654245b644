"""Absolute pose (PoseStamped and the like) with its covariance."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from roamcal.models.spec import ModelSpec, NoiseSpec

if TYPE_CHECKING:
    import gtsam

SPEC = ModelSpec(
    kind="pose",
    params=(),
    noise=(
        NoiseSpec("position", "m", 0.1, "position sigma when the message has none"),
        NoiseSpec("rotation", "rad", 0.05, "rotation sigma when the message has none"),
    ),
)


def add_factors(graph: gtsam.NonlinearFactorGraph, pose_keys: list[int], poses: np.ndarray,
                sigma: np.ndarray, t_bs: gtsam.Pose3) -> None:
    """Add a pose prior per reading; ``poses`` (n, 7) = x y z qw qx qy qz of the sensor frame.

    ``sigma`` (n, 6) is [roll, pitch, yaw, x, y, z] (GTSAM's Pose3 tangent order).
    """
    import gtsam

    inv = t_bs.inverse()
    for key, row, s in zip(pose_keys, poses, sigma, strict=True):
        meas = gtsam.Pose3(gtsam.Rot3.Quaternion(*row[3:7]), row[:3]).compose(inv)
        graph.add(gtsam.PriorFactorPose3(key, meas, gtsam.noiseModel.Diagonal.Sigmas(s)))
