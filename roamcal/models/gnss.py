"""GNSS model: antenna position = p + R·lever_arm, in the local ENU frame at the datum.

Parameter ``lever_arm`` [m] is the antenna position in the base frame (defaults to the
sensor's ``position``). A robust kernel keeps a jumping fix from dragging the solution.
"""

from __future__ import annotations

from roamcal.models.spec import ModelSpec, NoiseSpec, ParamSpec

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
