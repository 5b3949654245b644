"""CSV/text importer: user files with arbitrary headers, mapped to stream columns by the config.

Every configured sensor whose ``file:`` names the log contributes its ``columns:`` (stream column
-> header name, plus ``t``); the file is read once with pandas' C parser for all of them. Fields
are separated by comma, semicolon, tab or whitespace (sniffed from the header and first data
line, or the sensor's ``delimiter:``). Values are converted to roamcal's units with
:mod:`roamcal.units`, from the config's ``units:`` or, when it names none, a unit written in the
header (``Gyroscope X (deg/s)``); magnetometer values keep their unit, recorded in
``SensorData.units``. Time is seconds unless ``units.t`` (or a header such as ``t_ns``) says
otherwise; integer ns/us/ms columns are read as int64, so stamps keep every digit.

Without ``columns:`` a sensor reads the stream's own column names (``t``/``t_ns``, ``gyro_x``, ...,
what ``roamcal simulate`` writes) or, failing that, obvious aliases (``Time``, ``Gyroscope X``,
``latitude``) with a warning naming the guess. Without a config only stream-named files are read.
"""

from __future__ import annotations

import csv as _csv
import re
import reprlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from roamcal import units as U
from roamcal.config import Config, SensorConfig, closest
from roamcal.errors import ConfigError
from roamcal.io.errors import CsvReadError
from roamcal.models import SPECS
from roamcal.stream import (
    KIND_COLUMNS,
    DropCounts,
    SensorData,
    SensorKind,
    Source,
    clean_variances,
    count_order_problems,
    screen,
    variance_note,
)

#: Longest column name read; a longer header field is not a header (a corrupt or binary file).
MAX_HEADER_CHARS = 1000
_SHORT = reprlib.Repr()
_SHORT.maxstring = 60
_SEPS = {",": ",", ";": ";", "\t": "\t", "tab": "\t", "whitespace": r"\s+"}
_HEAD_BYTES = 1 << 20
_INT_TIME_UNITS = ("ns", "us", "ms")


@dataclass(frozen=True)
class Layout:
    """How a text file is laid out: header names, first data line (0-based), separator."""

    header: tuple[str, ...]
    data_line: int
    sep: str
    decimal: str = "."

    @property
    def sep_label(self) -> str:
        """The separator as a user would name it."""
        return {r"\s+": "whitespace", "\t": "tab"}.get(self.sep, repr(self.sep))


@dataclass(frozen=True)
class Plan:
    """What one sensor takes from the file: stream column -> header name, and units."""

    name: str
    kind: SensorKind
    columns: dict[str, str]  # includes "t"
    units: dict[str, str]  # unit key -> unit (t, gyro, ...), canonical spelling
    warnings: tuple[str, ...] = ()
    record_units: dict[str, str] = field(default_factory=dict)


def read(path: Path, config: Config | None) -> list[SensorData]:
    """Read a CSV/text log into one SensorData per configured sensor that names this file."""
    path = Path(path)
    _check_file(path)
    sensors = _configured(path, config) if config is not None else None
    layout = sniff(path, _delimiter(sensors, config) if sensors else None)
    if sensors is None:
        plans = _infer_plans(path, layout)
    else:
        assert config is not None
        plans = [_plan(path, layout, s, config) for s in sensors]
    frame = _read_frame(path, layout, plans)
    return [_build(path, layout, frame, p) for p in plans]


def _check_file(path: Path) -> None:
    """Raise CsvReadError for a missing, unreadable or empty file."""
    if not path.exists():
        raise CsvReadError(str(path), "no such file")
    if not path.is_file():
        raise CsvReadError(str(path), "not a file (a CSV log must be a text file)")
    if path.stat().st_size == 0:
        raise CsvReadError(str(path), "the file is empty; expected a header line and data rows")


def _same_file(name: str, path: Path, config: Config) -> bool:
    """Tell whether a config ``file:`` entry names this log (basename or path)."""
    if name == path.name:
        return True
    want = Path(name)
    cands = [want] if want.is_absolute() else [want, Path(config.path).parent / want]
    target = path.resolve()
    return any(c.resolve() == target for c in cands)


def _configured(path: Path, config: Config) -> list[SensorConfig]:
    """Return the config's sensors whose ``file:`` names this log (CsvReadError if none)."""
    found = [s for s in config.sensors.values() if s.file and _same_file(s.file, path, config)]
    if found:
        return found
    files = sorted({f"{s.file!r} ({s.name})" for s in config.sensors.values() if s.file})
    if files:
        have = f"the config's file: names are {', '.join(files)}"
    else:
        have = "the config names no CSV source (no sensor has a file: key)"
    raise CsvReadError(str(path), f"no sensor in {config.path} has file: {path.name!r}; {have}; "
                                  f"add file: {path.name} to the sensor(s) this file holds")


def _delimiter(sensors: Sequence[SensorConfig], config: Config | None) -> str | None:
    """Return the one ``delimiter:`` the sensors of a file agree on (None: sniff)."""
    given = [(s.name, s.delimiter) for s in sensors if s.delimiter is not None]
    for name, d in given[1:]:
        if d != given[0][1]:
            raise ConfigError(config.path if config else "<config>", f"sensors.{name}.delimiter",
                              f"{d!r} differs from sensors.{given[0][0]}.delimiter "
                              f"{given[0][1]!r} for the same file; give one delimiter")
    return given[0][1] if given else None


# --- layout -----------------------------------------------------------------------------------

_NUM = re.compile(r"^[+-]?(\d+([.,]\d*)?|[.,]\d+)([eE][+-]?\d+)?$|^[+-]?(nan|inf|infinity)$", re.I)


def sniff(path: Path, delimiter: str | None = None) -> Layout:
    """Find the header line, the separator and the decimal mark from the file's first lines."""
    with path.open("rb") as fh:
        head = fh.read(_HEAD_BYTES)
    lines = head.decode("utf-8-sig", errors="replace").splitlines()
    idx = next((i for i, ln in enumerate(lines) if ln.strip() and not ln.lstrip().startswith("#")),
               None)
    if idx is None:
        raise CsvReadError(str(path), "holds no header line (only blank or # comment lines)")
    header_line = lines[idx]
    data = next((ln for ln in lines[idx + 1:] if ln.strip()), None)
    sep = _SEPS[delimiter] if delimiter else _guess_sep(header_line, data)
    names = _split(header_line, sep, path)
    if names and all(_NUM.match(n) for n in names if n):
        comment = lines[idx - 1].lstrip() if idx > 0 else ""
        if not comment.startswith("#"):
            raise CsvReadError(str(path), "the first line holds numbers, not column names; add a "
                                          "header line naming the columns (e.g. t,gyro_x,...)")
        data, header_line = header_line, comment.lstrip("#")
        names = _split(header_line, sep, path)
    if data is None:
        raise CsvReadError(str(path), "has a header line but no data rows")
    if sep == r"\s+" and len(data.split()) != len(names):
        raise CsvReadError(str(path), f"the header names {len(names)} columns but the first data "
                                      f"row has {len(data.split())} whitespace-separated values; "
                                      f"header names must not contain spaces")
    decimal = "," if sep in (";", r"\s+", "\t") and "," in data and "." not in data else "."
    return Layout(header=_unique(names), data_line=idx + 1, sep=sep, decimal=decimal)


def _guess_sep(header: str, data: str | None) -> str:
    """Pick the separator both lines use equally often (comma, semicolon, tab), else whitespace."""
    cands = [c for c in (",", ";", "\t") if header.count(c)]
    for c in cands:
        if data is None or data.count(c) == header.count(c):
            return c
    return cands[0] if cands else r"\s+"


def _split(line: str, sep: str, path: Path | None = None) -> list[str]:
    """Split a header line into stripped names (CsvReadError for a field over the limit)."""
    if sep == r"\s+":
        names = line.split()
    else:
        try:
            names = [n.strip().strip('"').strip()
                     for n in next(_csv.reader([line], delimiter=sep))]
        except _csv.Error as err:
            raise CsvReadError(str(path or "<csv>"), f"cannot read the header line ({err}); a "
                                                     f"header names columns, each a short "
                                                     f"field") from None
    long = next((n for n in names if len(n) > MAX_HEADER_CHARS), None)
    if long is not None:
        raise CsvReadError(str(path or "<csv>"), f"a header field is {len(long)} characters long "
                                                 f"({_SHORT.repr(long)}); a column name has at "
                                                 f"most {MAX_HEADER_CHARS}: is this a CSV log?")
    return names


def _unique(names: Sequence[str]) -> tuple[str, ...]:
    """Name blank header fields and make repeated names unique (``a``, ``a.1``)."""
    out: list[str] = []
    for i, n in enumerate(names):
        base = n or f"unnamed_{i}"
        cand, k = base, 1
        while cand in out:
            cand, k = f"{base}.{k}", k + 1
        out.append(cand)
    return tuple(out)


# --- plans: which header column feeds which stream column ---------------------------------------

_ANNOT = re.compile(r"\s*[\(\[]\s*([^\)\]]+?)\s*[\)\]]\s*$")
_SUFFIX = re.compile(r"[_\s](ns|us|ms|s|sec|nsec|usec|msec)$", re.I)


def header_unit(name: str) -> str | None:
    """Return the unit written in a header name: ``Gyro X (deg/s)`` -> ``deg/s``, ``t_ns`` -> ns."""
    m = _ANNOT.search(name)
    if m:
        return m.group(1)
    m = _SUFFIX.search(name)
    return m.group(1) if m else None


def _value_columns(kind: SensorKind) -> tuple[str, ...]:
    spec = KIND_COLUMNS[kind]
    return (*spec.all_values, *spec.variances)


def _stream_named(kind: SensorKind, header: Sequence[str]) -> dict[str, str] | None:
    """Map a kind's columns when the header already uses stream names (None if it does not)."""
    have = set(header)
    t = "t_ns" if "t_ns" in have else "t" if "t" in have else None
    if t is None or not any(set(g) <= have for g in KIND_COLUMNS[kind].required):
        return None
    return {"t": t, **{c: c for c in _value_columns(kind) if c in have}}


def _norm(name: str) -> str:
    """Lower-case a header name without its unit annotation and punctuation."""
    return re.sub(r"[^a-z0-9]", "", _ANNOT.sub("", name).lower())


_AXES = "xyz"
_ALIASES: dict[SensorKind, dict[str, tuple[str, ...]]] = {
    SensorKind.IMU: {
        **{f"gyro_{a}": tuple(p + a for p in ("gyro", "gyroscope", "gyr", "omega", "angvel",
                                                "angularvelocity", "g", "w")) for a in _AXES},
        **{f"accel_{a}": tuple(p + a for p in ("accel", "accelerometer", "acceleration", "acc",
                                                 "a")) for a in _AXES},
    },
    SensorKind.MAGNETOMETER: {
        f"mag_{a}": tuple(p + a for p in ("mag", "magnetometer", "magneticfield", "m", "b"))
        for a in _AXES
    },
    SensorKind.GNSS: {
        "lat": ("lat", "latitude"), "lon": ("lon", "lng", "long", "longitude"),
        "alt": ("alt", "altitude", "height", "h"),
        "x": ("x", "e", "east"), "y": ("y", "n", "north"), "z": ("z", "u", "up"),
    },
    SensorKind.ACKERMANN: {"speed": ("speed", "velocity", "v"),
                           "steer": ("steer", "steering", "steeringangle", "delta")},
    SensorKind.DIFF_DRIVE: {"wheel_left": ("wheelleft", "leftwheel", "left", "wl"),
                            "wheel_right": ("wheelright", "rightwheel", "right", "wr")},
}
_TIME_ALIASES = ("t", "time", "timestamp", "stamp", "times", "sec", "seconds", "tns", "timens",
                 "timestampns", "tus", "timeus", "tms", "timems")


def _guess_columns(kind: SensorKind, header: Sequence[str]) -> dict[str, str] | None:
    """Map a kind's columns from obvious header aliases; None unless unambiguous and complete."""
    norm: dict[str, list[str]] = {}
    for h in header:
        norm.setdefault(_norm(h), []).append(h)
    out: dict[str, str] = {}
    for col, names in (("t", _TIME_ALIASES), *_ALIASES.get(kind, {}).items()):
        hits = [h for n in names for h in norm.get(n, [])]
        if len(hits) > 1 and col == "t":
            hits = hits[:1]  # the first time-like column
        if len(hits) == 1:
            out[col] = hits[0]
    have = set(out)
    if "t" not in out or not any(set(g) <= have for g in KIND_COLUMNS[kind].required):
        return None
    if len(set(out.values())) != len(out):
        return None
    return out


def _plan(path: Path, layout: Layout, s: SensorConfig, config: Config) -> Plan:
    """Resolve one configured sensor's columns and units against the file's header."""
    key = f"sensors.{s.name}"
    notes: list[str] = []
    header = layout.header
    if s.columns:
        columns = dict(s.columns)
        for col, h in columns.items():
            if h not in header:
                near = closest(h, [n for n in header if n not in columns.values()])
                hint = "" if near is None else f" (closest: {near!r})"
                raise CsvReadError(
                    str(path), f"column {h!r} ({key}.columns.{col} in {config.path}) is not in "
                               f"the header{hint}; the header has: "
                               f"{', '.join(map(repr, header))} (separator {layout.sep_label})")
        groups = KIND_COLUMNS[s.kind].required
        if not any(set(g) <= set(columns) for g in groups):
            want = " or ".join(", ".join(g) for g in groups)
            raise ConfigError(config.path, f"{key}.columns",
                              f"maps no complete column set for kind {s.kind.value}; "
                              f"expected t and {want}")
    else:
        columns = _stream_named(s.kind, header) or {}
        if not columns:
            columns = _guess_columns(s.kind, header) or {}
            if not columns:
                raise CsvReadError(
                    str(path), f"sensor {s.name!r} ({s.kind.value}) has no columns: mapping in "
                               f"{config.path} and the header is neither stream column names "
                               f"(t, {', '.join(KIND_COLUMNS[s.kind].required[0])}) nor "
                               f"recognisable; add {key}.columns: {{t: {header[0]!r}, ...}}; the "
                               f"header has: {', '.join(map(repr, header))}")
            guess = ", ".join(f"{k}={v!r}" for k, v in columns.items())
            notes.append(f"columns guessed from the header ({guess}); give {key}.columns "
                         f"to override")
    return _resolve_units(s.name, s.kind, columns, dict(s.units), notes, config.path)


def _resolve_units(name: str, kind: SensorKind, columns: dict[str, str], given: dict[str, str],
                   notes: list[str], config_path: str = "<config>") -> Plan:
    """Pick each unit key's unit: the config's, else the header's, else the default."""
    key_of = U.COLUMN_UNIT_KEYS[kind.value]
    resolved: dict[str, str] = {}
    for ukey in (*SPECS[kind].unit_keys, "t"):
        cols = ["t"] if ukey == "t" else [c for c in columns if key_of.get(c) == ukey
                                           and not c.startswith("var_")]
        written = {header_unit(columns[c]) for c in cols} - {None}
        from_header = {U.canonical(ukey, w) for w in written if w} - {None}
        header_says = from_header.pop() if len(from_header) == 1 else None
        if columns.get("t") == "t_ns" and ukey == "t":
            header_says = "ns"
        if ukey in given:
            resolved[ukey] = given[ukey]
            if header_says and header_says != given[ukey]:
                notes.append(f"header says {header_says} but units.{ukey} is {given[ukey]}; "
                             f"using {given[ukey]} as the config says")
        elif header_says:
            resolved[ukey] = header_says
        elif ukey in U.DEFAULT_UNITS:
            resolved[ukey] = U.DEFAULT_UNITS[ukey]
    record: dict[str, str] = {}
    if kind == SensorKind.MAGNETOMETER:
        if "mag" in resolved:
            record["mag"] = resolved["mag"]
        else:
            notes.append("magnetometer unit unknown (no units.mag, none in the header); values "
                         "kept as they are in the file")
    if kind == SensorKind.GNSS and resolved.get("position") == "deg" and "x" in columns:
        raise ConfigError(config_path, f"sensors.{name}.units.position",
                          "'deg' applies to lat/lon columns, but x/y/z are mapped; give a length "
                          "unit (m, cm, mm, km) for local coordinates")
    return Plan(name=name, kind=kind, columns=columns, units=resolved, warnings=tuple(notes),
                record_units=record)


def stem_name(path: Path) -> str:
    """Return a sensor name from a file's stem: characters a config refuses in names become _."""
    name = "".join(ch if ch.isprintable() and ch not in ',"' else "_" for ch in path.stem)
    return name if name.strip() else "sensor"


def _infer_plans(path: Path, layout: Layout) -> list[Plan]:
    """Find the kinds a stream-named file holds (no config); CsvReadError if it holds none."""
    claims: list[tuple[int, SensorKind, dict[str, str]]] = []
    for kind in SensorKind:
        cols = _stream_named(kind, layout.header)
        if cols:
            claims.append((len(cols), kind, cols))
    claims.sort(key=lambda c: -c[0])
    taken: set[str] = set()
    chosen: list[tuple[SensorKind, dict[str, str]]] = []
    for _, kind, cols in claims:
        req = [g for g in KIND_COLUMNS[kind].required if set(g) <= set(cols)]
        if any(not (set(g) & taken) for g in req):
            chosen.append((kind, {k: v for k, v in cols.items() if k == "t" or v not in taken}))
            taken |= {v for k, v in cols.items() if k != "t"}
    if not chosen:
        shown = ", ".join(layout.header[:8]) + (", ..." if len(layout.header) > 8 else "")
        raise CsvReadError(
            str(path), f"cannot read this CSV without a config: its header ({shown})"
                       " is not roamcal stream column names (t or t_ns, then e.g. gyro_x..accel_z, "
                       "lat/lon/alt, mag_x..mag_z); pass --config with a sensor whose file: names "
                       "this file and whose columns: maps its header (see docs/config.md)")
    stem = stem_name(path)
    return [_resolve_units(stem if len(chosen) == 1 else f"{stem}_{kind.value}", kind, cols, {},
                           [])
            for kind, cols in chosen]


# --- reading and building -----------------------------------------------------------------------


def _read_frame(path: Path, layout: Layout, plans: Sequence[Plan]) -> pd.DataFrame:
    """Read the columns the plans use, once, with the C parser (int64 for integer time units)."""
    used = sorted({layout.header.index(h) for p in plans for h in p.columns.values()})
    int_time = {p.columns["t"] for p in plans if p.units.get("t") in _INT_TIME_UNITS}
    kwargs = dict(sep=layout.sep, header=None, names=list(layout.header), usecols=used,
                  skiprows=layout.data_line, index_col=False, engine="c", decimal=layout.decimal,
                  encoding="utf-8-sig", encoding_errors="replace", low_memory=False,
                  comment="#")
    try:
        try:
            frame = pd.read_csv(path, dtype=dict.fromkeys(int_time, "Int64"), **kwargs)
        except (TypeError, ValueError, OverflowError):
            if not int_time:
                raise
            frame = pd.read_csv(path, **kwargs)  # fractional or non-numeric stamps
    except pd.errors.EmptyDataError:
        raise CsvReadError(str(path), "has a header line but no data rows") from None
    except (pd.errors.ParserError, ValueError, UnicodeError) as err:
        msg = " ".join(str(err).split())
        raise CsvReadError(str(path), f"cannot parse as {layout.sep_label}-separated text: {msg}"
                                      f"; check the delimiter (sensors.<name>.delimiter)") from None
    if frame.empty:
        raise CsvReadError(str(path), "has a header line but no data rows")
    for h in frame.columns:
        _check_numeric(path, layout, frame[h], h in int_time or h in
                       {p.columns["t"] for p in plans})
    return frame


def _check_numeric(path: Path, layout: Layout, col: pd.Series, is_time: bool) -> None:
    """Raise CsvReadError naming the column and row of the first value that is not a number."""
    if pd.api.types.is_numeric_dtype(col):
        return
    coerced = pd.to_numeric(col, errors="coerce")
    bad = np.flatnonzero(coerced.isna().to_numpy() & col.notna().to_numpy())
    if len(bad) == 0:
        return
    i = int(bad[0])
    hint = ("; time must be numbers (seconds, or ns/us/ms with units.t)" if is_time else
            "; a decimal comma needs ';' or tab separators" if "," in str(col.iloc[i])[:100]
            else "")
    raise CsvReadError(str(path), f"column {col.name!r}, data row {i + 1} (line "
                                  f"{layout.data_line + i + 1}): {_SHORT.repr(col.iloc[i])} is "
                                  f"not a number ({len(bad)} such value(s) in that column){hint}")


def _time_values(col: pd.Series) -> tuple[np.ndarray, np.ndarray]:
    """Return (values, finite mask) of a time column, int64 kept exact when it is integer."""
    if isinstance(col.dtype, pd.Int64Dtype) or pd.api.types.is_integer_dtype(col):
        ok = np.array(col.notna().to_numpy(), dtype=bool)
        return col.to_numpy(dtype=np.int64, na_value=0), ok
    vals = pd.to_numeric(col, errors="coerce").to_numpy(dtype=np.float64)
    return vals, np.array(np.isfinite(vals), dtype=bool)


_MAX_T_NS = 4.0e18  # 2096-10-02 since the Unix epoch: later stamps mean a wrong time unit


def _check_time_range(path: Path, plan: Plan, t: np.ndarray, unit: str) -> None:
    """Raise CsvReadError when the time column, read in ``unit``, lies beyond year 2096."""
    if len(t) == 0:
        return
    biggest = float(np.max(np.abs(t)))
    if biggest * U.factor("t", unit) > _MAX_T_NS:
        raise CsvReadError(
            str(path), f"time column {plan.columns['t']!r} of sensor {plan.name!r} reaches "
                       f"{biggest:.6g} {unit}, beyond the year 2096: the unit is probably "
                       f"smaller; set sensors.{plan.name}.units.t to ms, us or ns")


def _build(path: Path, layout: Layout, frame: pd.DataFrame, plan: Plan) -> SensorData:
    """Turn the plan's columns of the frame into a converted, sorted SensorData."""
    t_raw, keep = _time_values(frame[plan.columns["t"]])
    factors = U.column_factors(plan.kind.value, plan.units, plan.columns)
    values: dict[str, np.ndarray] = {}
    for col, h in plan.columns.items():
        if col == "t":
            continue
        v = pd.to_numeric(frame[h], errors="coerce").to_numpy(dtype=np.float64)
        if not col.startswith("var_"):  # an unusable variance falls back to the default noise
            keep &= np.isfinite(v)
        with np.errstate(over="ignore", invalid="ignore"):
            values[col] = v * factors[col] if factors[col] != 1.0 else v
    n = len(frame)
    n_keep = int(keep.sum())
    unit = plan.units.get("t", "s")
    _check_time_range(path, plan, t_raw[keep], unit)
    t_ns = U.to_ns(t_raw[keep], unit)
    columns = {"t_ns": t_ns, **{c: v[keep] for c, v in values.items()}}
    no_var = clean_variances(plan.kind, columns)
    ooo, dup = count_order_problems(t_ns)
    drops = DropCounts(read=n, nonfinite=n - n_keep, out_of_order=ooo, duplicate_stamps=dup,
                       default_covariance=no_var)
    notes = list(plan.warnings)
    if n_keep < n:
        notes.append(f"dropped {n - n_keep} of {n} rows with a missing, NaN or inf value")
    if no_var:
        notes.append(variance_note(f"{plan.name} ({path.name})", no_var, n_keep))
    if ooo or dup:
        notes.append(f"{ooo} out-of-order and {dup} repeated time stamps; table sorted by time")
    return screen(SensorData(name=plan.name, kind=plan.kind, table=pd.DataFrame(columns),
                             source=Source(file=str(path), topic=None, msgtype="csv"),
                             drops=drops, warnings=notes, units=dict(plan.record_units)))


@dataclass(frozen=True)
class Guess:
    """A sensor ``roamcal inspect`` recognises in a CSV file: its columns and unit guesses."""

    plan: Plan
    unit_sources: dict[str, str]  # unit key -> "header" (written in it) or "default" (a guess)
    how: str  # "stream names" or "aliases"


def guess_sensors(path: Path) -> list[Guess]:
    """Recognise the sensors of a CSV file by its header (stream names, then aliases).

    Each header column goes to at most one sensor; kinds that claim more columns go first.
    """
    layout = sniff(path)
    claims = []
    for kind in SensorKind:
        cols, how = _stream_named(kind, layout.header), "stream names"
        if cols is None:
            cols, how = _guess_columns(kind, layout.header), "aliases"
        if cols:
            claims.append((len(cols), kind, cols, how))
    claims.sort(key=lambda c: -c[0])
    taken: set[str] = set()
    chosen = []
    for _, kind, cols, how in claims:
        free = {k: v for k, v in cols.items() if k == "t" or v not in taken}
        if any(set(g) <= set(free) for g in KIND_COLUMNS[kind].required):
            chosen.append((kind, free, how))
            taken |= {v for k, v in free.items() if k != "t"}
    out = []
    for kind, cols, how in chosen:
        stem = stem_name(path)
        name = stem if len(chosen) == 1 else f"{stem}_{kind.value}"
        plan = _resolve_units(name, kind, cols, {}, [])
        key_of = U.COLUMN_UNIT_KEYS[kind.value]
        sources = {}
        for ukey in plan.units:
            heads = [cols[c] for c in cols if (c == "t" if ukey == "t" else key_of.get(c) == ukey)]
            sources[ukey] = ("header" if any(header_unit(h) for h in heads)
                             or (cols.get("t") == "t_ns" and ukey == "t") else "default")
        out.append(Guess(plan, sources, how))
    return out
