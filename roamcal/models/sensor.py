"""The one protocol every sensor kind of the vehicle graph implements, and what it is given.

A sensor object (one per configured sensor, its class in ``models/<kind>.py`` and listed in
``roamcal.models.SENSORS``) owns its readings in solver time, its calibration slots, its factors
or numpy rows, its residuals, its parameter estimates and its fixed-lag factors, as Kalibr's
``IccSensors`` do; ``roamcal.vehicle`` only orchestrates: it asks every sensor in turn.

Nothing here imports gtsam or the config at run time (``roamcal.config`` reads the specs of this
package): factor-building methods import gtsam themselves, and the config types appear in
annotations only.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

import numpy as np

from roamcal import geometry as geo
from roamcal.kinds import SensorKind
from roamcal.models.factors import IntervalRows

if TYPE_CHECKING:
    from collections.abc import Callable

    import gtsam

    from roamcal.solution import ParamEstimate, SensorResiduals

# ----------------------------------------------------------------------------- calibration vector


@dataclass(frozen=True)
class CalibEntry:
    """One estimated parameter's slot in the calibration vector c0."""

    sensor: str
    param: str
    start: int
    size: int


@dataclass
class CalibLayout:
    """Where each estimated numpy-side parameter lives in c0, with its initial value and prior."""

    entries: list[CalibEntry] = field(default_factory=list)
    initial: list[float] = field(default_factory=list)
    prior_sigma: list[float] = field(default_factory=list)

    @property
    def dim(self) -> int:
        """Length of c0."""
        return len(self.initial)

    def add(self, sensor: str, param: str, value: np.ndarray, sigma: np.ndarray) -> CalibEntry:
        """Append a parameter and return its entry."""
        e = CalibEntry(sensor, param, self.dim, int(np.size(value)))
        self.entries.append(e)
        self.initial.extend(np.ravel(value).tolist())
        sig = np.ravel(np.asarray(sigma, dtype=float))
        self.prior_sigma.extend((np.full(e.size, sig[0]) if sig.size == 1 else sig).tolist())
        return e

    def find(self, sensor: str, param: str) -> CalibEntry | None:
        """Return a parameter's entry, or None when it is held fixed."""
        for e in self.entries:
            if e.sensor == sensor and e.param == param:
                return e
        return None


# ----------------------------------------------------------------------------- what sensors get


@dataclass(frozen=True)
class Frame:
    """The time base every sensor is built against: keyframe times and the initial attitude.

    Times are float seconds since ``t0_ns``; ``rot`` (N, 3, 3) are the initial keyframe
    rotations (a magnetometer with no configured field starts its field from them).
    """

    t0_ns: int
    t_key: np.ndarray
    rot: np.ndarray
    gyro_t: np.ndarray | None = None  # IMU sample times (s), for :meth:`turns`
    gyro_base: np.ndarray | None = None  # its bias-corrected rates in the base frame (rad/s)

    def seconds(self, t_ns: np.ndarray) -> np.ndarray:
        """Return log stamps as float seconds since ``t0_ns``."""
        return (np.asarray(t_ns) - self.t0_ns).astype(np.float64) * 1e-9

    def stamps(self, t_s: np.ndarray) -> np.ndarray:
        """Return float seconds since ``t0_ns`` as int64 log nanoseconds."""
        return self.t0_ns + np.round(np.asarray(t_s) * 1e9).astype(np.int64)

    def interval_of(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return each time's keyframe interval k and its fraction in [t_k, t_k+1]."""
        t_key = self.t_key
        k = np.clip(np.searchsorted(t_key, t_s, side="right") - 1, 0, len(t_key) - 2)
        return k, (t_s - t_key[k]) / (t_key[k + 1] - t_key[k])

    def turns(self, t_s: np.ndarray, k: np.ndarray
              ) -> tuple[np.ndarray | None, np.ndarray | None]:
        """Return the base's gyro rotations from t_k to each t and from t_k to t_k+1.

        (None, None) without a gyro. For :func:`~roamcal.models.factors.interpolate_rotation`:
        the gyro's bias is the initial one (an error b turns by |b|·Δt, 1e-5 rad for 1e-4 rad/s
        over 0.1 s, and the keyframes absorb the linear part of it).
        """
        if self.gyro_t is None or self.gyro_base is None:
            return None, None
        n = len(t_s)
        start = self.t_key[k]
        both = geo.gyro_turns(self.gyro_t, self.gyro_base, np.concatenate([start, start]),
                              np.concatenate([t_s, self.t_key[k + 1]]))
        return both[:n], both[n:]


def reading_sigmas(data: Any, var_columns: tuple[str, ...], default: list[float]) -> np.ndarray:
    """Return per-reading sigmas: the message's variances where usable, else ``default``.

    A variance counts when it is finite and positive; unknown covariance (0, NaN, -1) falls
    back to the config's noise, column by column.
    """
    sig = np.tile(default, (len(data), 1))
    if data.has(*var_columns):
        var = data.values(*var_columns)
        ok = np.isfinite(var) & (var > 0)
        sig = np.where(ok, np.sqrt(np.where(ok, var, 1.0)), sig)
    return sig


def key_index(t_key: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Return the keyframe index of each time that is a keyframe time (within 2 ms)."""
    i = np.clip(np.searchsorted(t_key, t), 1, len(t_key) - 1)
    return np.where(np.abs(t_key[i - 1] - t) < np.abs(t_key[i] - t), i - 1, i)


class FactorSink:
    """Adds factors to a graph and keeps their indices by sensor name and role.

    Residuals and the fixed-lag replay find a sensor's factors through these handles, never by
    their position in the graph.
    """

    def __init__(self, graph: gtsam.NonlinearFactorGraph) -> None:
        self.graph = graph
        self.handles: dict[str, dict[str, list[int]]] = {}

    def to(self, sensor: str, role: str) -> _RoleSink:
        """Return an object whose ``add(factor)`` records the factor under (sensor, role)."""
        return _RoleSink(self, self.handles.setdefault(sensor, {}).setdefault(role, []))


class _RoleSink:
    """The ``add`` of one (sensor, role): what the models' ``add_factors`` helpers call."""

    def __init__(self, sink: FactorSink, indices: list[int]) -> None:
        self._sink = sink
        self._indices = indices

    def add(self, factor: Any) -> None:
        """Add the factor to the graph and remember its index."""
        self._indices.append(int(self._sink.graph.size()))
        self._sink.graph.add(factor)


@dataclass(frozen=True)
class GraphState:
    """The vehicle graph at some values, as every sensor reads it.

    ``rot``/``pos``/``vel`` are the keyframe states, ``c`` the calibration vector (empty when
    nothing numpy-side is estimated), ``handles`` the factor indices by sensor and role.
    """

    frame: Frame
    values: gtsam.Values
    graph: gtsam.NonlinearFactorGraph
    handles: dict[str, dict[str, list[int]]]
    rot: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    c: np.ndarray

    def factors(self, sensor: str, role: str) -> list[Any]:
        """Return the sensor's factors of that role, in the order it added them."""
        return [self.graph.at(i) for i in self.handles.get(sensor, {}).get(role, [])]


@dataclass(frozen=True)
class Marginals:
    """Marginal covariances of the calibration: IMU bias (at mid-log), lever arms, c0.

    ``mounting`` is the estimated IMU rotation's, in roll/pitch/yaw (rad²).
    """

    bias: np.ndarray | None = None
    lever: dict[str, np.ndarray] = field(default_factory=dict)
    calib: np.ndarray | None = None
    mounting: np.ndarray | None = None


#: Keyframe update k → the factors a sensor contributes to it (fixed-lag replay).
LagFactors = dict[int, list[Any]]


class Sensor(Protocol):
    """One configured sensor in the vehicle graph (see the module docstring).

    ``GROUP`` orders sensors in the graph (IMU, position sources, odometry, magnetometers) and
    ``LAG_GROUP`` within a fixed-lag update; both keep the factor order the solver was tuned on.
    """

    GROUP: ClassVar[int]
    LAG_GROUP: ClassVar[int]
    name: str
    kind: SensorKind

    def calibration(self) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """Return (param, initial value, prior sigma) of what it estimates in c0."""
        ...

    def bind(self, layout: CalibLayout) -> None:
        """Take its slots in the finished calibration layout."""
        ...

    def add_factors(self, sink: FactorSink, values: gtsam.Values) -> None:
        """Add its C++ factors (and the nodes only it touches) to the graph."""
        ...

    def row_source(self, rot: np.ndarray, pos: np.ndarray, c: np.ndarray
                   ) -> Callable[[int, int], IntervalRows] | None:
        """Return a function giving its whitened rows of intervals [lo, hi), or None."""
        ...

    def information_source(self, rot: np.ndarray, pos: np.ndarray, c: np.ndarray
                           ) -> Callable[[int, int], IntervalRows] | None:
        """Return its rows for the covariance (the solve's, unless a column of them is better
        taken noise-free for the information than the exact derivative of the cost)."""
        ...

    def row_error(self, rot: np.ndarray, pos: np.ndarray, c: np.ndarray) -> float:
        """Return ½·Σ e² of its numpy rows (0 for a sensor with C++ factors only)."""
        ...

    def residuals(self, state: GraphState) -> SensorResiduals | None:
        """Return its residuals at the state, or None when it has none to report."""
        ...

    def estimates(self, state: GraphState, marginals: Marginals) -> list[ParamEstimate]:
        """Return every parameter of its kind, estimated or fixed."""
        ...

    def fixed_lag_factors(self, state: GraphState) -> LagFactors:
        """Return its factors per keyframe update, calibration held at the state's values."""
        ...

    def notes(self) -> list[str]:
        """Return what it has to tell the user about how it was set up."""
        ...

    def extras(self, state: GraphState) -> dict[str, object]:
        """Return kind-specific figures for the solution's extras (e.g. field-norm spread)."""
        ...


class SensorBase:
    """Defaults for the protocol: no calibration slots, factors, rows, residuals or notes."""

    GROUP: ClassVar[int] = 9
    LAG_GROUP: ClassVar[int] = 9
    name: str
    kind: SensorKind

    def calibration(self) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """Return nothing: the sensor estimates nothing in c0."""
        return []

    def bind(self, layout: CalibLayout) -> None:
        """Take no slots."""

    def add_factors(self, sink: FactorSink, values: gtsam.Values) -> None:
        """Add no factors."""

    def row_source(self, rot: np.ndarray, pos: np.ndarray, c: np.ndarray
                   ) -> Callable[[int, int], IntervalRows] | None:
        """Return None: no numpy rows."""
        return None

    def information_source(self, rot: np.ndarray, pos: np.ndarray, c: np.ndarray
                           ) -> Callable[[int, int], IntervalRows] | None:
        """Return the solve's rows: the same rows serve the covariance."""
        return self.row_source(rot, pos, c)

    def row_error(self, rot: np.ndarray, pos: np.ndarray, c: np.ndarray) -> float:
        """Return 0: no numpy rows."""
        return 0.0

    def residuals(self, state: GraphState) -> SensorResiduals | None:
        """Return None: nothing to report."""
        return None

    def estimates(self, state: GraphState, marginals: Marginals) -> list[ParamEstimate]:
        """Return no parameters."""
        return []

    def fixed_lag_factors(self, state: GraphState) -> LagFactors:
        """Return no factors."""
        return {}

    def notes(self) -> list[str]:
        """Return no notes."""
        return []

    def extras(self, state: GraphState) -> dict[str, object]:
        """Return no extras."""
        return {}


def slice_rows(r: IntervalRows, lo: int, hi: int) -> IntervalRows:
    """Return the rows of intervals in [lo, hi) (rows sorted by interval)."""
    a, b = np.searchsorted(r.interval, [lo, hi])
    return IntervalRows(r.interval[a:b], r.e[a:b], r.jx0[a:b], r.jx1[a:b], r.jc[a:b])
