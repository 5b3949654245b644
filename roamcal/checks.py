"""Built-in quality checks: a solve that did not converge or is physically impossible fails.

Run after every calibrate and track solve (and so in every batch), with no ``--fail-on``:

* ``converged``: the solver stopped before converging;
* ``downweighted``: the robust kernel down-weighted more than :data:`DOWNWEIGHT_LIMIT` of a
  sensor's readings (it then decides the fit, not the data);
* ``physical_range``: an estimated parameter left the physical range its spec declares
  (:class:`roamcal.models.spec.Physical`, e.g. a lever arm beyond a vehicle's size, a gyro
  bias beyond any MEMS part's, a soft iron that reflects);
* ``position_source``: a log sent to the attitude-only graph whose accelerometer shows a
  moving vehicle (:mod:`roamcal.attitude.motion`): that graph takes every reading for gravity.
* ``calibration``: ``track`` given a calibration.yaml whose own checks failed and were not
  accepted: the trajectory rests on that calibration, so it inherits the failure.

A failed check does not stop the run: every output is written, the failures listed first
(calibration.yaml / track.json ``checks:``, the terminal, the report) and the command exits 1,
unless the user passed ``--accept-checks`` (then they are warnings). The CLI and the reporters
only display the :class:`CheckReport`; batch reads it back from the run's files.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from typing import TYPE_CHECKING, Any

import numpy as np

from roamcal.models import SPECS
from roamcal.models.spec import Physical

if TYPE_CHECKING:
    from roamcal.config import Config
    from roamcal.solution import ParamEstimate, Solution
    from roamcal.stream import MeasurementStream

#: Largest share of a sensor's readings the robust kernel may down-weight.
DOWNWEIGHT_LIMIT = 0.20
#: Fewer readings than this are not judged by their down-weighted share.
MIN_READINGS = 10


class Check(StrEnum):
    """The built-in checks (their values are the names reports and JUnit show)."""

    CONVERGED = "converged"
    DOWNWEIGHTED = "downweighted"
    PHYSICAL = "physical_range"
    POSITION_SOURCE = "position_source"
    CALIBRATION = "calibration"


def subject(check: str, sensor: str | None, parameter: str | None) -> str:
    """Return what a check failed on: ``sensor.parameter``, the sensor, or, for a check of
    the whole run, ``solver`` (``file`` for ``calibration``: the calibration file)."""
    if not sensor:
        return "file" if check == Check.CALIBRATION else "solver"
    return f"{sensor}.{parameter}" if parameter else sensor


def entry_subject(entry: dict[str, Any]) -> str:
    """Return the subject of a ``checks.failed`` entry read back from a run's file."""
    return subject(str(entry.get("check")), entry.get("sensor"), entry.get("parameter"))


@dataclass(frozen=True)
class CheckFailure:
    """One failed check: which, on what (sensor, parameter element), the value and the limit."""

    check: Check
    sensor: str | None  # None: the solve as a whole
    parameter: str | None  # e.g. "gyro_bias[1]"; None for a sensor-wide check
    value: float | None
    limit: str
    message: str  # one sentence: what is wrong and what to do

    @property
    def subject(self) -> str:
        """Return what failed, e.g. ``imu.gyro_bias[1]``, ``gnss`` or ``solver``."""
        return subject(self.check, self.sensor, self.parameter)

    @property
    def name(self) -> str:
        """Return the check's name as JUnit and summaries show it: ``downweighted gnss``."""
        return f"{self.check.value} {self.subject}"

    def as_dict(self) -> dict[str, Any]:
        """Return the ``checks.failed`` entry of calibration.yaml / track.json."""
        value = None if self.value is None or not np.isfinite(self.value) else float(self.value)
        return {"check": self.check.value, "sensor": self.sensor, "parameter": self.parameter,
                "value": value, "limit": self.limit, "message": self.message}


@dataclass(frozen=True)
class CheckReport:
    """Every built-in check of one run: the failures, what was checked, and the user's choice."""

    failed: tuple[CheckFailure, ...] = ()
    checked: Mapping[str, list[str]] = field(default_factory=dict)  # check -> subjects
    accepted: bool = False  # --accept-checks: failures are warnings

    @property
    def status(self) -> str:
        """Return ``passed``, ``failed`` or ``accepted`` (failed, turned into warnings)."""
        if not self.failed:
            return "passed"
        return "accepted" if self.accepted else "failed"

    @property
    def blocking(self) -> bool:
        """True when the run must exit 1 (a check failed and was not accepted)."""
        return self.status == "failed"

    def as_doc(self) -> dict[str, Any]:
        """Return the ``checks:`` section (status, failed entries, what was checked)."""
        return {"status": self.status, "accepted": self.accepted,
                "failed": [f.as_dict() for f in self.failed],
                "checked": {k: list(v) for k, v in self.checked.items()}}

    def headline(self) -> str:
        """Return one line naming every failure, for the exit-1 error line."""
        names = "; ".join(f"{f.name} ({f.message})" for f in self.failed)
        return f"{len(self.failed)} built-in check(s) failed: {names}"


def failures_from_doc(doc: Any) -> list[dict[str, Any]]:
    """Return the ``failed`` entries of a run file's ``checks:`` section (none if absent)."""
    if not isinstance(doc, dict):
        return []
    return [f for f in doc.get("failed") or [] if isinstance(f, dict)]


# ----------------------------------------------------------------------------- the checks


def converged(solution: Solution) -> list[CheckFailure]:
    """Fail when the solver stopped before converging."""
    s = solution.solver
    if s.converged:
        return []
    return [CheckFailure(
        Check.CONVERGED, None, None, float(s.iterations), "converged",
        f"{s.method} stopped after {s.iterations} iterations without converging (error "
        f"{s.initial_error:.4g} -> {s.final_error:.4g}): the estimates are not a minimum; "
        f"raise solver.max_iterations in the config or start from better initial values")]


def downweighted(solution: Solution) -> tuple[list[CheckFailure], list[str]]:
    """Fail each sensor whose readings the robust kernel down-weighted beyond the limit."""
    out, seen = [], []
    for name, r in solution.residuals.items():
        table = r.table
        outlier = (table["outlier"].to_numpy(bool) if "outlier" in table.columns
                   else np.zeros(len(table), bool))
        count = int(np.count_nonzero(~outlier))
        down = int(r.downweighted)
        if "downweighted" in table.columns and not down:
            down = int(table["downweighted"].to_numpy(bool)[~outlier].sum())
        if count < MIN_READINGS:
            continue
        seen.append(name)
        share = down / count
        if share > DOWNWEIGHT_LIMIT:
            out.append(CheckFailure(
                Check.DOWNWEIGHTED, name, None, share, f"<= {DOWNWEIGHT_LIMIT:g}",
                f"{down} of {count} {r.kind} readings ({share:.0%}) down-weighted by the robust "
                f"kernel, more than {DOWNWEIGHT_LIMIT:.0%}: the kernel, not the data, decides "
                f"the fit; check their residuals, their noise setting and the start"))
    return out, seen


def _labels(shape: tuple[int, ...]) -> list[str]:
    """Return element suffixes in C order: ``''``, ``[i]`` or ``[i][j]``."""
    if not shape:
        return [""]
    return ["".join(f"[{i}]" for i in idx) for idx in np.ndindex(shape)]


def _field_norm(params: Iterable[ParamEstimate], sensor: str) -> float | None:
    """Return the norm of a magnetometer's field parameter (None when unknown or zero)."""
    for p in params:
        if p.sensor == sensor and p.name == "field":
            norm = float(np.linalg.norm(np.asarray(p.value, float)))
            return norm if norm > 0 else None
    return None


def _range_failures(p: ParamEstimate, phys: Physical, initial: Any,
                    params: list[ParamEstimate]) -> list[CheckFailure]:
    """Return the failures of one parameter against its physical range."""
    value = np.asarray(p.value, float)
    if phys.max_condition is not None:
        det = float(np.linalg.det(value))
        cond = float(np.linalg.cond(value)) if det > 0 else float("inf")
        if det > 0 and cond <= phys.max_condition:
            return []
        what = f"determinant {det:.3g}" if det <= 0 else f"condition number {cond:.3g}"
        return [CheckFailure(Check.PHYSICAL, p.sensor, p.name, det if det <= 0 else cond,
                             phys.limit, f"{p.key} has {what} ({phys.why}): not physical; the "
                                         f"motion does not excite it, estimate fewer terms")]
    if phys.below_field:
        field_norm = _field_norm(params, p.sensor)
        norm = float(np.linalg.norm(value))
        if field_norm is None or norm < field_norm:
            return []
        return [CheckFailure(Check.PHYSICAL, p.sensor, p.name, norm,
                             f"< {field_norm:.4g} (|field|)",
                             f"|{p.key}| = {norm:.4g} {p.unit} is larger than the field norm "
                             f"{field_norm:.4g} ({phys.why}): not physical; check the motion "
                             f"and the magnetometer's units")]
    ref = value
    if phys.relative:
        init = np.broadcast_to(np.asarray(initial, float), value.shape)
        with np.errstate(divide="ignore", invalid="ignore"):
            ref = np.where(init != 0, value / init, 1.0)
    bad = ~((ref >= phys.lo) & (ref <= phys.hi))
    out = []
    for label, x, r, b in zip(_labels(value.shape), value.reshape(-1), ref.reshape(-1),
                              bad.reshape(-1), strict=True):
        if not b:
            continue
        shown = (f"{x:.4g} {p.unit}, {r:.3g}x its initial value" if phys.relative
                 else f"{x:.4g} {p.unit}")
        out.append(CheckFailure(
            Check.PHYSICAL, p.sensor, f"{p.name}{label}", float(x),
            phys.limit + ("" if phys.relative else f" {p.unit}"),
            f"{p.key}{label} = {shown}, outside {phys.limit} ({phys.why}): "
            + (phys.advice or "the solve put something else into it; check the config's "
                              "initial values and units")))
    return out


def physical_ranges(solution: Solution, config: Config | None
                    ) -> tuple[list[CheckFailure], list[str]]:
    """Fail each estimated parameter element outside its spec's physical range."""
    out, seen = [], []
    for p in solution.params:
        if not p.estimated or config is None or p.sensor not in config.sensors:
            continue
        sc = config.sensors[p.sensor]
        try:
            spec = SPECS[sc.kind].param(p.name)
        except KeyError:
            continue
        if spec.physical is None:
            continue
        if spec.physical.relative and p.name not in sc.params:
            # a gain in the log's own unit with no configured value: its default (1) is a
            # placeholder, not a prior, so a ratio to it says nothing (a config-less CSV drive
            # with k_speed 0.058 m/s per raw unit failed here)
            continue
        seen.append(p.key)
        initial = sc.param(p.name) if spec.physical.relative else None
        out.extend(_range_failures(p, spec.physical, initial, solution.params))
    return out, seen


def calibration_failures(doc: Any, where: str) -> list[CheckFailure]:
    """Fail a track whose calibration file (``doc``, read from ``where``) failed its checks.

    A calibration whose failures were accepted (``--accept-checks`` at calibrate) passes: the
    user took it as it is once already.
    """
    checks = doc.get("checks") if isinstance(doc, dict) else None
    if not isinstance(checks, dict) or checks.get("status") != "failed":
        return []
    names = [f"{f.get('check')} {entry_subject(f)}" for f in failures_from_doc(checks)]
    listed = "; ".join(names[:5]) + ("; ..." if len(names) > 5 else "")
    return [CheckFailure(Check.CALIBRATION, None, None, None, "its checks passed",
                         f"the calibration {where} failed its own built-in checks ({listed}), "
                         f"and this trajectory rests on it: fix the calibration and re-run "
                         f"calibrate, or pass --accept-checks to track with it as it is")]


def position_source(stream: MeasurementStream) -> tuple[list[CheckFailure], list[str]]:
    """Fail an attitude-only log whose IMU accelerates horizontally like a vehicle."""
    from roamcal.attitude.motion import ACCEL_LIMIT, SUSTAINED_S, horizontal_motion
    from roamcal.stream import SensorKind

    out, seen = [], []
    for imu in stream.of_kind(SensorKind.IMU):
        m = horizontal_motion(imu)
        seen.append(imu.name)
        if m.vehicle_like:
            out.append(CheckFailure(
                Check.POSITION_SOURCE, imu.name, None, m.seconds,
                f"<= {SUSTAINED_S:g} s above {ACCEL_LIMIT:g} m/s^2",
                f"the accelerometer shows sustained horizontal acceleration ({m.seconds:.0f} s "
                f"of {m.span_s:.0f} s above {ACCEL_LIMIT:g} m/s^2, up to {m.peak:.1f} m/s^2): "
                f"this IMU moves like a vehicle, and the attitude-only graph takes every reading "
                f"for gravity, so its gyro bias and magnetometer absorb the motion; a position "
                f"source is needed: add the log's GNSS (kind: gnss) or pose (kind: pose) topic"))
    return out, seen


def run_checks(solution: Solution, config: Config | None, *,
               stream: MeasurementStream | None = None, pipeline: str = "vehicle",
               accepted: bool = False) -> CheckReport:
    """Run every built-in check on a solution; return the report (nothing raised)."""
    failed = converged(solution)
    checked: dict[str, list[str]] = {Check.CONVERGED.value: ["solver"]}
    if pipeline == "attitude-only" and stream is not None:
        found, seen = position_source(stream)
        failed += found
        checked[Check.POSITION_SOURCE.value] = seen
    found, seen = downweighted(solution)
    failed += found
    checked[Check.DOWNWEIGHTED.value] = seen
    found, seen = physical_ranges(solution, config)
    failed += found
    checked[Check.PHYSICAL.value] = seen
    return CheckReport(tuple(failed), checked, accepted)
