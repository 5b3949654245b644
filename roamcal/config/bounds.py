"""The physically possible range of every config number other than a calibration parameter:
placements, noise, rates, solver settings.

A value outside is a typo or a unit slip (a rotation of 1e308 rad, a gyro noise of 1e300),
refused by the validator with the key and the range instead of reaching the solver as an
OverflowError or a degenerate graph. The parameters' own ranges are in their ``ParamSpec``
(``bound``), beside their shape and unit.
"""

from __future__ import annotations

from roamcal.models.spec import ANGLES, PLACEMENT, Bound

#: ``position:`` and ``rotation_rpy:`` of a sensor.
POSITION = PLACEMENT
ROTATION = ANGLES

#: Every noise setting is a sigma (or density) in its key's unit; robust_k is in sigmas.
NOISE = Bound(1e-12, 1e6, "a noise sigma in its unit", positive=True)
NOISE_SPECIAL: dict[str, Bound] = {
    "robust_k": Bound(0.1, 100.0, "a robust-kernel threshold in sigmas"),
    "slip": Bound(0.0, 10.0, "a position sigma per square-root metre driven (0: none)"),
    "slip_yaw": Bound(0.0, 10.0, "a heading sigma per square-root metre driven (0: none)"),
}

KEYFRAME_RATE = Bound(0.1, 200.0, "keyframes per second")
MAX_ITERATIONS = Bound(1.0, 100_000.0, "solver iterations")
RELATIVE_TOLERANCE = Bound(0.0, 0.5, "a relative error decrease", positive=True)
ALTITUDE = Bound(-12_000.0, 100_000.0, "an altitude in metres")


def noise_bound(name: str) -> Bound:
    """Return the range of one noise key."""
    return NOISE_SPECIAL.get(name, NOISE)
