"""The attitude-only graph: calibrate an IMU and magnetometer from a log with no position source.

For a hand-held IMU turned through many orientations: keyframe rotations (the IMU frame in a
gravity-aligned world) are linked by preintegrated gyro with piecewise-constant gyro-bias nodes
on a random walk; the accelerometer gives the gravity direction at every keyframe
(AttitudeFactorRot3, its sigma growing as |a| departs from g, Huber kernel); the magnetometer
model z = M·R_Sᵀ·h + s ties in hard iron, soft iron and the field.

Gauges: world yaw is unobservable without a position source, so the field's east component is
fixed to 0 (the world y axis points to magnetic north); with M and h both estimated only M·|h|
is observable, so |h| is fixed to the median norm of the readings after hard-iron removal
(the ellipsoid fit's). With no magnetometer the first keyframe's yaw gets a prior instead.

Stages, each a function of the previous one's immutable result:
:func:`~roamcal.attitude.prepare.prepare` (inputs) →
:func:`~roamcal.attitude.solve.solve` (gyro + gravity, then full passes that re-gate readings
and refresh ΔR; initial guesses from :mod:`~roamcal.attitude.initial`, factors from
:mod:`~roamcal.attitude.graph` and :mod:`~roamcal.attitude.gyro`) →
:func:`~roamcal.attitude.extract.extract` (the Solution).
"""

from __future__ import annotations

from roamcal.attitude import extract, prepare, solve
from roamcal.attitude.base import AttitudeError, AttitudeOptions, Progress
from roamcal.attitude.gyro import GyroPreint, add_gyro_factors, preintegrate
from roamcal.config import Config
from roamcal.solution import Solution
from roamcal.stream import MeasurementStream

__all__ = ["AttitudeError", "AttitudeOptions", "GyroPreint", "Progress", "add_gyro_factors",
           "calibrate_attitude", "check_inputs", "preintegrate"]


def calibrate_attitude(stream: MeasurementStream, config: Config | None = None,
                       progress: Progress | None = None,
                       options: AttitudeOptions | None = None) -> Solution:
    """Calibrate gyro bias and magnetometer hard/soft iron from IMU + magnetometer alone."""
    inputs = prepare.prepare(stream, config, options or AttitudeOptions())
    try:
        solved = solve.solve(inputs, progress)
        if progress is not None:
            progress("covariances", None)
        return extract.extract(inputs, solved)
    except RuntimeError as err:  # GTSAM's IndeterminateSystemException and kin
        sensors = ", ".join(repr(s) for s in (inputs.imu.name, *(m.name for m in inputs.mags)))
        why = (str(err).strip().splitlines() or [type(err).__name__])[0][:200]
        raise AttitudeError(f"attitude-only graph of {sensors}: GTSAM cannot solve it ({why}); "
                            f"the readings do not determine every estimated parameter: record "
                            f"longer while turning the sensor through many orientations, or "
                            f"estimate fewer magnetometer parameters (estimate:)") from None


def check_inputs(stream: MeasurementStream, config: Config | None = None) -> list[str]:
    """Run the attitude-only graph's input checks without solving; return its notes so far.

    Raises AttitudeError (a SolveError) as :func:`calibrate_attitude` would (IMU count,
    samples, magnetometers).
    """
    return list(prepare.prepare(stream, config, AttitudeOptions()).notes)
