"""What a solve tells the user beyond its numbers: observability, correlations, lag, kernels.

Shared by the vehicle and the attitude-only graphs: each note names the parameter and says
what driving would make it observable, or what else could explain the estimate.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from roamcal.solution import ParamEstimate, SensorResiduals

HINTS = {
    "steer_offset": "it needs turns both ways",
    "k_steer": "it needs turning at speed",
    "wheelbase": "it trades off against k_steer: hold one of them fixed",
    "k_speed": "it needs driving at speed with good GNSS",
    "lever_arm": "it needs turns (x/y) and tilting (z)",
    "gyro_bias": "it needs a still period or turns with good odometry",
    "accel_bias": "it needs tilting and speed changes",
    "track_width": "it needs turning",
    "yaw_rate_scale": "it needs turning",
    "speed_scale": "it needs driving at speed with good GNSS",
    "rotation_rpy": "a level drive does not show the IMU's roll against the vehicle's (turns, "
                    "speed changes and slopes show pitch and yaw)",
    "hard_iron": "it needs turning through many headings (and tilt for the vertical axis)",
    "soft_iron": "it needs turning through many headings (and tilt for the vertical terms)",
    "time_offset": "it needs speed changes and turns",
}
#: |ρ| above which two estimated components are reported as correlated.
CORRELATION_LIMIT = 0.9


def observability_notes(params: Iterable[ParamEstimate], *,
                        advice: str | None = None) -> list[str]:
    """Return a note for every estimated parameter whose sigma is not clearly below its prior.

    The vehicle graph (``advice`` None) says what driving would show each parameter
    (:data:`HINTS`) and how far the sigma came down, and marks the parameter's ``note`` with
    "barely observable"; the attitude-only graph gives one piece of ``advice`` for all
    (e.g. "turn the sensor through more orientations").
    """
    notes = []
    for p in params:
        if not (p.estimated and p.observable is False):
            continue
        if advice is not None:
            notes.append(f"{p.key} is barely observable in this log: its posterior sigma is "
                         f"not clearly below the prior; {advice}")
        elif p.sigma is not None:
            ratio = np.max(np.asarray(p.sigma) / np.asarray(p.prior_sigma))
            hint = HINTS.get(p.name, "the log does not excite it")
            notes.append(f"{p.key} is barely observable in this log: {hint} (posterior sigma "
                         f"is {ratio:.0%} of the prior)")
            p.note = (p.note + "; " if p.note else "") + "barely observable"
    return notes


def correlated_pairs(labels: Sequence[str], joint: np.ndarray | None,
                     estimated: set[str] | None = None, *,
                     across_params_only: bool = False) -> list[tuple[str, str, float]]:
    """Return pairs of calibration components with |ρ| > :data:`CORRELATION_LIMIT`.

    ``labels`` name the rows of ``joint`` (``sensor.param[i]``); only parameters in
    ``estimated`` count (all when None). ``across_params_only`` skips pairs within one
    parameter (the attitude graph's soft-iron elements), and components whose sigma is
    numerically zero next to the largest (held by a gauge, not estimated).
    """
    if joint is None:
        return []
    sd = np.sqrt(np.maximum(np.diag(joint), 1e-300))
    rho = joint / np.outer(sd, sd)
    names = [str(n) for n in labels]
    base = [n.split("[")[0] for n in names]
    live = sd > 1e-9 * (1 + sd.max()) if across_params_only else np.ones(len(names), bool)
    out = []
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            if estimated is not None and not (base[i] in estimated and base[j] in estimated):
                continue
            if across_params_only and (base[i] == base[j] or not (live[i] and live[j])):
                continue
            if abs(rho[i, j]) > CORRELATION_LIMIT:
                out.append((names[i], names[j], float(rho[i, j])))
    return out


def downweighted_notes(residuals: dict[str, SensorResiduals], robust_k: float) -> list[str]:
    """Return a note per GNSS sensor whose fixes the robust kernel down-weighted."""
    return [f"{name}: {r.downweighted} of {len(r.table)} fixes down-weighted by the robust "
            f"kernel (beyond {robust_k:g} sigma)"
            for name, r in residuals.items() if r.kind == "gnss" and r.downweighted]


def lag_note(sensor: str, dx: float, enu: np.ndarray, t_s: np.ndarray) -> str | None:
    """Flag a lever arm that moved far along x: a GNSS time lag looks the same when driving.

    ``dx`` is the estimate minus the initial value (m); ``enu`` and ``t_s`` the fixes. Made only
    when the sensor's ``time_offset`` is not estimated (an estimated one is reported itself).
    """
    if abs(dx) < 0.3:
        return None
    d = np.linalg.norm(np.diff(enu[:, :2], axis=0), axis=1)
    speed = float(np.sum(d) / max(t_s[-1] - t_s[0], 1e-9))
    if speed <= 0.1:
        return None
    return (f"{sensor}.lever_arm x moved {dx:+.2f} m from its initial value: at this log's "
            f"mean speed ({speed:.1f} m/s) a GNSS stamp lag of {-dx / speed:+.2f} s fits the "
            f"fixes the same way; list it as estimate: [time_offset] to estimate it, or hold "
            f"the lever arm fixed if it is known")
