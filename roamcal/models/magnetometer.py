"""Magnetometer model (ROAMFREE's vector field): z = M·R_Sᵀ·h + s.

M is the soft-iron matrix, s the hard-iron offset, h the local field in world ENU. Values keep
the reading's unit (tesla for sensor_msgs/MagneticField) unless ``units.mag`` says otherwise.
"""

from __future__ import annotations

from roamcal.models.spec import ModelSpec, NoiseSpec, ParamSpec

_EYE = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]

SPEC = ModelSpec(
    kind="magnetometer",
    params=(
        ParamSpec("hard_iron", (3,), "field unit", [0.0, 0.0, 0.0], [1.0] * 3, "offset s"),
        ParamSpec("soft_iron", (3, 3), "1", _EYE, [[0.2] * 3] * 3, "matrix M"),
        ParamSpec("field", (3,), "field unit", [0.0, 0.0, 0.0], [1.0] * 3, "h in world ENU"),
    ),
    noise=(NoiseSpec("mag", "field unit", 1.0e-7, "reading sigma, in the reading's unit"),),
    unit_keys=("mag",),
)
