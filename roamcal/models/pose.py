"""Absolute pose (PoseStamped and the like) with its covariance."""

from __future__ import annotations

from roamcal.models.spec import ModelSpec, NoiseSpec

SPEC = ModelSpec(
    kind="pose",
    params=(),
    noise=(
        NoiseSpec("position", "m", 0.1, "position sigma when the message has none"),
        NoiseSpec("rotation", "rad", 0.05, "rotation sigma when the message has none"),
    ),
)
