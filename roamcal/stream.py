"""The measurement stream: the one in-memory form every importer produces and the graph consumes.

A :class:`MeasurementStream` maps sensor names to :class:`SensorData`. Each holds the sensor's
kind, where it came from, and a time-sorted columnar table (a pandas DataFrame): column ``t_ns``
(int64, nanoseconds since the Unix epoch, or since the start of a CSV file's own clock) followed
by float64 value columns and optional float64 variance columns. Units are SI unless stated.

Columns of every kind (required values, then optional values and variances ``var_*``):

- **imu** — gyro_x gyro_y gyro_z [rad/s]; accel_x accel_y accel_z [m/s^2] (specific force,
  sensor frame). Optional: qw qx qy qz (orientation, if published); var_gyro_x..z [(rad/s)^2],
  var_accel_x..z [(m/s^2)^2].
- **gnss** — lat lon [deg] alt [m, ellipsoid], *or* x y z [m, local ENU at the datum].
  Optional: status (sensor_msgs/NavSatStatus); var_e var_n var_u [m^2] (ENU).
- **magnetometer** — mag_x mag_y mag_z in the source's unit (tesla for
  sensor_msgs/MagneticField, or the config's ``units.mag``; recorded in ``SensorData.units``).
  Optional: var_mag_x..z.
- **ackermann** — speed steer in the vehicle's raw units (e.g. PLC counts; ``units.steer: deg``
  converts to rad). Optional: var_speed var_steer.
- **diff_drive** — wheel_left wheel_right [rad/s wheel rates]. Optional: var_wheel_left/right.
- **odometry** — vx vy vz [m/s] wx wy wz [rad/s] (body twist). Optional: x y z qw qx qy qz
  (pose, if published); var_vx..var_wz.
- **pose** — x y z [m] qw qx qy qz. Optional: var_x var_y var_z [m^2] var_roll var_pitch
  var_yaw [rad^2].

Quaternions are Hamilton, scalar first. Vectors are in the sensor's own frame unless named as
world (ENU). Each sensor also carries :class:`DropCounts`: what its importer removed or
fixed, and why. Every importer passes its tables through :func:`screen`, so a value beyond
its column's physical range and an unusable variance are handled the same in every format.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from roamcal.errors import LogReadError
from roamcal.kinds import KIND_COLUMNS, PLAUSIBLE, QUATERNION_NORM_TOLERANCE, SensorKind


@dataclass(frozen=True)
class Source:
    """Where a sensor's data came from: file, topic inside it (None for CSV), message type."""

    file: str
    topic: str | None = None
    msgtype: str | None = None

    def __str__(self) -> str:
        return f"{self.file} [{self.topic}]" if self.topic else self.file


@dataclass
class DropCounts:
    """What an importer removed or fixed for one sensor, for the terminal and the reports."""

    read: int = 0
    nonfinite: int = 0
    implausible: int = 0  # a value outside its column's physical range (kinds.PLAUSIBLE)
    no_fix: int = 0
    duplicate_stamps: int = 0
    out_of_order: int = 0
    default_covariance: int = 0
    log_time_used: int = 0
    tf_repeated: int = 0  # tf poses: lead-link stamps that republish the transform before them
    tf_outside_span: int = 0  # tf poses: stamps outside another link's time span (no extrapolation)

    def as_dict(self) -> dict[str, int]:
        """Return the counts as a plain dict (for JSON reports)."""
        return dict(self.__dict__)


@dataclass
class SensorData:
    """One sensor's measurements: kind, source and a time-sorted table (see module docstring)."""

    name: str
    kind: SensorKind
    table: pd.DataFrame
    source: Source
    drops: DropCounts = field(default_factory=DropCounts)
    warnings: list[str] = field(default_factory=list)
    units: dict[str, str] = field(default_factory=dict)  # e.g. {"mag": "T"}: non-SI columns

    def __post_init__(self) -> None:
        self.table = normalize_table(self.kind, self.table, self.name)

    @property
    def t_ns(self) -> np.ndarray:
        """Timestamps, int64 nanoseconds."""
        return self.table["t_ns"].to_numpy()

    @property
    def t_s(self) -> np.ndarray:
        """Timestamps in float seconds (loses sub-microsecond precision at epoch scale)."""
        return self.t_ns.astype(np.float64) * 1e-9

    def values(self, *columns: str) -> np.ndarray:
        """Return the named columns as one float64 array of shape (n, len(columns))."""
        return self.table.loc[:, list(columns)].to_numpy(dtype=np.float64)

    def has(self, *columns: str) -> bool:
        """Tell whether the table holds all the named columns."""
        return all(c in self.table.columns for c in columns)

    def __len__(self) -> int:
        return len(self.table)

    @property
    def span_s(self) -> float:
        """Time from first to last sample, seconds."""
        t = self.t_ns
        return float(t[-1] - t[0]) * 1e-9 if len(t) > 1 else 0.0

    @property
    def rate_hz(self) -> float:
        """Mean sample rate, Hz (0 for fewer than two samples)."""
        span = self.span_s
        return (len(self) - 1) / span if span > 0 else 0.0


def normalize_table(kind: SensorKind, table: pd.DataFrame, name: str = "") -> pd.DataFrame:
    """Check a kind's columns, cast dtypes and sort by time (stable, so equal stamps keep order).

    Raises ValueError naming the sensor when a required column set is missing: that is a bug in
    an importer, not bad user input, since importers build tables from the kind's column lists.
    """
    spec = KIND_COLUMNS[kind]
    if "t_ns" not in table.columns:
        raise ValueError(f"sensor {name!r}: table has no t_ns column")
    if not any(all(c in table.columns for c in group) for group in spec.required):
        wanted = " or ".join("/".join(g) for g in spec.required)
        raise ValueError(f"sensor {name!r} ({kind.value}): table needs columns {wanted}")
    allowed = {"t_ns", *spec.all_values, *spec.variances}
    extra = [c for c in table.columns if c not in allowed]
    if extra:
        raise ValueError(f"sensor {name!r} ({kind.value}): unknown columns {extra}")
    out = table.astype({c: np.float64 for c in table.columns if c != "t_ns"})
    out["t_ns"] = out["t_ns"].astype(np.int64)
    if len(out) > 1 and not out["t_ns"].is_monotonic_increasing:
        out = out.sort_values("t_ns", kind="stable")
    return out.reset_index(drop=True)


def count_order_problems(t_ns: np.ndarray) -> tuple[int, int]:
    """Count (out_of_order, duplicate) stamps in arrival order, before sorting."""
    if len(t_ns) < 2:
        return 0, 0
    d = np.diff(t_ns)
    return int(np.count_nonzero(d < 0)), int(np.count_nonzero(d == 0))


@dataclass
class MeasurementStream(Mapping[str, SensorData]):
    """All sensors of one run, by name; several logs merge into one stream."""

    sensors: dict[str, SensorData] = field(default_factory=dict)

    def __getitem__(self, name: str) -> SensorData:
        return self.sensors[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self.sensors)

    def __len__(self) -> int:
        return len(self.sensors)

    def add(self, data: SensorData) -> None:
        """Add a sensor, or append to one of the same name and kind (merging logs)."""
        old = self.sensors.get(data.name)
        if old is None:
            self.sensors[data.name] = data
            return
        if old.kind != data.kind:
            raise ValueError(
                f"sensor {data.name!r} is {old.kind.value} in {old.source} "
                f"but {data.kind.value} in {data.source}"
            )
        if old.units != data.units:
            raise ValueError(
                f"sensor {data.name!r} has units {old.units or 'unstated'} in {old.source} "
                f"but {data.units or 'unstated'} in {data.source}; give the same units"
            )
        shared = np.intersect1d(old.t_ns, data.t_ns).size
        if shared and shared >= 0.5 * min(len(old), len(data)):
            raise ValueError(
                f"sensor {data.name!r} ({data.source}) repeats {shared} of its {len(data)} "
                f"stamps already read from {old.source}: the same recording given twice "
                f"(one drive in two formats?); pass only one of them"
            )
        merged = pd.concat([old.table, data.table], ignore_index=True)
        for key, value in data.drops.as_dict().items():
            setattr(old.drops, key, getattr(old.drops, key) + value)
        old.warnings.extend(data.warnings)
        old.table = normalize_table(old.kind, merged, old.name)

    def of_kind(self, kind: SensorKind) -> list[SensorData]:
        """Return the sensors of one kind, in insertion order."""
        return [s for s in self.sensors.values() if s.kind == kind]

    @property
    def t0_ns(self) -> int:
        """Earliest stamp over all sensors."""
        return min(int(s.t_ns[0]) for s in self.sensors.values() if len(s))

    @property
    def t1_ns(self) -> int:
        """Latest stamp over all sensors."""
        return max(int(s.t_ns[-1]) for s in self.sensors.values() if len(s))

    @property
    def n_messages(self) -> int:
        """Total number of samples over all sensors."""
        return sum(len(s) for s in self.sensors.values())

    def memory_bytes(self) -> int:
        """Memory held by all tables (deep), bytes."""
        return int(sum(s.table.memory_usage(deep=True).sum() for s in self.sensors.values()))


# --- screening: the same rules for every importer ------------------------------------------

#: Farthest a reading's stamp may lie from its sensor's median stamp (one day): one log is a
#: drive, so a stamp beyond is a corrupt time field (a zeroed seconds field reads as 1970).
MAX_STAMP_SPREAD_NS = 86_400 * 10**9


def usable_variances(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (rows whose variance group is usable, elements usable) of an (n, k) array.

    A group (one covariance diagonal) is usable when every element is finite and not negative
    and one is positive; then a zero element alone is unknown. NaN, inf, negative or all-zero
    groups are unknown as a whole: the config's or the kind's default noise stands in.
    """
    finite = np.isfinite(values)
    with np.errstate(invalid="ignore"):
        rows = finite.all(axis=1) & (values >= 0).all(axis=1) & (values > 0).any(axis=1)
        return rows, rows[:, None] & (values > 0)


def clean_variances(kind: SensorKind, table: dict[str, np.ndarray]) -> int:
    """Set unusable variances to NaN in place (:func:`usable_variances`); return the rows hit.

    Variance columns no row can use are removed, as if the source carried none.
    """
    n = len(table["t_ns"])
    hit = np.zeros(n, dtype=bool)
    for group in KIND_COLUMNS[kind].groups:
        cols = [c for c in group if c in table]
        if not cols:
            continue
        arr = np.column_stack([np.asarray(table[c], dtype=np.float64) for c in cols])
        elems = usable_variances(arr)[1]
        hit |= ~elems.all(axis=1)
        for j, c in enumerate(cols):
            if elems[:, j].any():
                table[c] = np.where(elems[:, j], arr[:, j], np.nan)
            else:
                del table[c]
    return int(hit.sum())


def variance_note(label: str, hit: int, n: int) -> str:
    """Say how many readings fell back to the default noise, and why."""
    return (f"{label}: {hit} of {n} readings carry no usable variance (NaN, inf, zero or "
            f"negative, or unknown); the config's or the kind's default noise is used for them")


def implausible_rows(kind: SensorKind, table: pd.DataFrame, where: str) -> tuple[np.ndarray, str]:
    """Return the rows holding a value beyond its column's range, and a note naming them.

    Raises LogReadError (``where`` names the file and topic) for a column whose range is
    refused as a whole (latitude, longitude): such a value means a wrong column or unit.
    """
    bad = np.zeros(len(table), dtype=bool)
    first = ""
    for col in KIND_COLUMNS[kind].all_values:
        rng = PLAUSIBLE.get(col)
        if rng is None or col not in table.columns:
            continue
        v = table[col].to_numpy(dtype=np.float64)
        out = np.isfinite(v) & ((v < rng.lo) | (v > rng.hi))
        if not out.any():
            continue
        i = int(np.flatnonzero(out)[0])
        if rng.refuse:
            raise LogReadError(where, f"column {col} holds {v[i]:.6g} {rng.unit} in "
                                      f"{int(out.sum())} of {len(v)} readings (the first is "
                                      f"reading {i + 1}), outside [{rng.lo:g}, {rng.hi:g}]: "
                                      f"a wrong column or unit; check the mapping of {col}")
        bad |= out
        first = first or f"{col} = {v[i]:.3g}, outside [{rng.lo:g}, {rng.hi:g}] {rng.unit}"
    return bad, first


def _check_quaternions(data: SensorData) -> None:
    """Refuse a pose source whose orientation quaternions are not unit quaternions."""
    if data.kind != SensorKind.POSE or not len(data):
        return
    norm = np.linalg.norm(data.values("qw", "qx", "qy", "qz"), axis=1)
    bad = ~(np.abs(norm - 1.0) <= QUATERNION_NORM_TOLERANCE)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        what = "all zero" if norm[i] == 0 else f"of norm {norm[i]:.6g}"
        raise LogReadError(data.source.file, f"pose sensor {data.name!r}: {int(bad.sum())} of "
                                             f"{len(data)} orientations are not unit quaternions "
                                             f"(the first, reading {i + 1}, is {what}); a pose "
                                             f"source must publish normalised quaternions",
                           data.source.topic)


def screen(data: SensorData) -> SensorData:
    """Apply the plausibility rules to a freshly imported sensor (in place; returns it).

    Rows with an absurd value or a stamp a day or more from the sensor's others are dropped and
    counted (``drops.implausible``); a latitude or
    longitude out of range, a non-unit pose quaternion, or a ROS log time at or past 2^63 ns
    (read as negative) is refused with a LogReadError naming the file and topic.
    """
    where = str(data.source.file)
    if data.source.topic is not None and len(data) and int(data.t_ns[0]) < 0:
        raise LogReadError(where, f"sensor {data.name!r}: a time stamp lies before 1970 or at or "
                                  f"past 2^63 ns (the year 2262); the log's clock or bytes are "
                                  f"corrupt", data.source.topic)
    bad, first = implausible_rows(data.kind, data.table, str(data.source))
    if len(data):  # a stamp a day or more from the sensor's median: a corrupt time field
        t = data.t_ns
        far = np.abs(t - np.median(t)) > MAX_STAMP_SPREAD_NS
        if far.any():
            i = int(np.flatnonzero(far)[0])
            first = first or (f"a stamp {(t[i] - np.median(t)) * 1e-9 / 86400:+.3g} days "
                              f"from the median")
            bad |= far
    if bad.any():
        n = len(data)
        data.table = data.table.loc[~bad].reset_index(drop=True)
        data.drops.implausible += int(bad.sum())
        data.warnings.append(f"{data.name} ({data.source}): dropped {int(bad.sum())} of {n} "
                             f"readings with a physically impossible value (first: {first})")
    _check_quaternions(data)
    return data
