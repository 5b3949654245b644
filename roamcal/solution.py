"""What a solve returns: calibration estimates, trajectory, residuals and solver summary.

Every pipeline (the vehicle graph, the attitude-only graph, fixed-lag tracking) returns a
:class:`Solution`; every writer in ``roamcal.report`` reads one. Keeping this record plain
(numpy and pandas, no GTSAM types) lets the writers and tests work without the solver.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from roamcal.geometry import Datum

if TYPE_CHECKING:
    from roamcal.checks import CheckReport

#: trajectory.csv columns (contract): at least t..qz; the rest when known.
TRAJECTORY_COLUMNS = (
    "t", "x", "y", "z", "qw", "qx", "qy", "qz", "vx", "vy", "vz", "lat", "lon", "alt",
    "sigma_x", "sigma_y", "sigma_z",
)


@dataclass
class ParamEstimate:
    """One calibration parameter after the solve (value and sigma in the parameter's unit)."""

    sensor: str
    name: str
    value: np.ndarray
    sigma: np.ndarray | None  # None when held fixed
    unit: str
    estimated: bool
    prior_sigma: np.ndarray | None = None
    observable: bool | None = None  # False: posterior sigma not clearly below the prior
    note: str = ""

    @property
    def key(self) -> str:
        """``sensor.param`` — the name used in gates, diffs and messages."""
        return f"{self.sensor}.{self.name}"


@dataclass
class SensorResiduals:
    """Residuals of one sensor: per-measurement table plus what the robust kernel down-weighted.

    ``table`` has ``t_ns`` and one column per component (prediction − reading, in the
    component's unit) plus ``w_<component>`` whitened values; ``downweighted`` is a bool column.
    """

    sensor: str
    kind: str
    components: tuple[str, ...]
    units: tuple[str, ...]
    table: pd.DataFrame
    downweighted: int = 0


@dataclass
class SolverSummary:
    """How the solve went."""

    iterations: int
    initial_error: float
    final_error: float
    seconds: float
    converged: bool
    n_keyframes: int = 0
    n_factors: int = 0
    method: str = "LevenbergMarquardt"


@dataclass
class Solution:
    """Everything a run produced, ready for the writers."""

    params: list[ParamEstimate]
    trajectory: pd.DataFrame  # columns: TRAJECTORY_COLUMNS subset; t in seconds (float, epoch)
    residuals: dict[str, SensorResiduals]
    solver: SolverSummary
    datum: Datum | None = None
    bias_series: pd.DataFrame | None = None  # t, gyro_bias_x..z, accel_bias_x..z
    notes: list[str] = field(default_factory=list)
    correlations: list[tuple[str, str, float]] = field(default_factory=list)
    extras: dict[str, object] = field(default_factory=dict)  # e.g. field-norm spread
    checks: CheckReport | None = None  # the built-in quality checks (roamcal.checks), once run

    def param(self, sensor: str, name: str) -> ParamEstimate:
        """Return one parameter's estimate (KeyError if absent)."""
        for p in self.params:
            if p.sensor == sensor and p.name == name:
                return p
        raise KeyError(f"{sensor}.{name}")
