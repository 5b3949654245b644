"""YAML to a validated :class:`~roamcal.config.schema.Config`, and back.

The schema is a public contract (see README "Config"). :func:`load_config` validates it up front
and raises :class:`~roamcal.errors.ConfigError` naming the file, the key path and what was
expected, so a wrong key never surfaces later as a traceback.
"""

from __future__ import annotations

import difflib
import hashlib
import reprlib
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from roamcal.config import bounds
from roamcal.config.schema import Config, Datum, SensorConfig, SolverConfig
from roamcal.errors import ConfigError
from roamcal.kinds import KIND_COLUMNS, SensorKind
from roamcal.models import SPECS
from roamcal.units import UNIT_TABLES

TOP_KEYS = ("datum", "keyframe_rate", "sensors", "solver")
SENSOR_KEYS = (
    "kind", "topic", "file", "columns", "units", "fields", "position", "rotation_rpy",
    "noise", "params", "estimate", "stamp", "robust", "delimiter", "msgtype", "planar",
    "parent_frame", "child_frame",
)
SOLVER_KEYS = ("max_iterations", "relative_tolerance", "verbose")
ROBUST_KERNELS = ("none", "huber", "cauchy")
#: How alike a misspelt name and an option must be (difflib ratio) to be suggested.
CLOSE_MATCH = 0.6


def closest(word: str, options: Iterable[str]) -> str | None:
    """Return the option nearest to a misspelt name, or None when none is close enough."""
    match = difflib.get_close_matches(word, list(options), n=1, cutoff=CLOSE_MATCH)
    return match[0] if match else None


def did_you_mean(word: str, options: Iterable[str]) -> str:
    """Return ``" (did you mean 'X'?)"`` for the nearest option, or ``""``."""
    match = closest(word, options)
    return f" (did you mean {match!r}?)" if match is not None else ""


class _Checker:
    """Validate one parsed YAML document, collecting the file path for messages."""

    def __init__(self, path: str) -> None:
        self.path = path

    def fail(self, key: str, message: str) -> ConfigError:
        """Return the error naming this file and ``key``."""
        return ConfigError(self.path, key, message)

    def mapping(self, value: Any, key: str) -> dict[str, Any]:
        """Return a mapping with string keys (None counts as empty)."""
        if value is None:
            return {}
        if not isinstance(value, dict):
            raise self.fail(key, f"expected a mapping, got {type(value).__name__} {quote(value)}")
        for k in value:
            if not isinstance(k, str):
                raise self.fail(key, f"keys must be strings, got {quote(k)}")
        return value

    def number(self, value: Any, key: str, positive: bool = False) -> float:
        """Return a finite number (a bool is not one), positive if asked."""
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(key, f"expected a number, got {quote(value)}")
        if not np.isfinite(value) or (positive and value <= 0):
            raise self.fail(key, f"expected a {'positive ' if positive else ''}finite number, "
                                 f"got {quote(value)}")
        return float(value)

    def vector3(self, value: Any, key: str, bound: bounds.Bound | None = None
                ) -> tuple[float, float, float]:
        """Return a list of three numbers as a tuple (each within ``bound`` if given)."""
        if not isinstance(value, list | tuple) or len(value) != 3:
            raise self.fail(key, f"expected a list of 3 numbers [x, y, z], got {quote(value)}")
        x, y, z = (self.number(v, f"{key}[{i}]") for i, v in enumerate(value))
        for i, v in enumerate((x, y, z)):
            self.within(v, f"{key}[{i}]", bound)
        return (x, y, z)

    def within(self, value: Any, key: str, bound: bounds.Bound | None) -> None:
        """Refuse a value outside its physical range (:mod:`roamcal.config.bounds`)."""
        why = bound.problem(value) if bound is not None else None
        if why is not None:
            raise self.fail(key, why)

    def string(self, value: Any, key: str) -> str:
        """Return a non-empty string."""
        if not isinstance(value, str) or not value:
            raise self.fail(key, f"expected a non-empty string, got {quote(value)}")
        return value

    def strings(self, value: Any, key: str) -> dict[str, str]:
        """Return a mapping of names to non-empty strings."""
        return {k: self.string(v, f"{key}.{k}") for k, v in self.mapping(value, key).items()}

    def unknown_keys(self, given: dict[str, Any], allowed: tuple[str, ...], key: str) -> None:
        """Refuse the first key not in ``allowed``, suggesting the nearest one."""
        for k in given:
            if k not in allowed:
                hint = did_you_mean(k, allowed)
                where = f"{key}.{k}" if key else k
                raise self.fail(where, f"unknown key{hint}; expected one of {', '.join(allowed)}")


def parse_config(doc: Any, path: str = "<config>", sha256: str = "") -> Config:
    """Validate a parsed YAML document and return the :class:`Config` it describes."""
    c = _Checker(path)
    top = c.mapping(doc, "")
    c.unknown_keys(top, TOP_KEYS, "")
    datum = _datum(c, top.get("datum", "auto"))
    rate = c.number(top.get("keyframe_rate", 10.0), "keyframe_rate", positive=True)
    c.within(rate, "keyframe_rate", bounds.KEYFRAME_RATE)
    solver = _solver(c, c.mapping(top.get("solver"), "solver"))
    sensors_raw = c.mapping(top.get("sensors"), "sensors")
    if not sensors_raw:
        raise c.fail("sensors", "expected at least one sensor (a mapping of name: {kind: ...})")
    for name in sensors_raw:
        _sensor_name(c, name)
    sensors = {name: _sensor(c, name, raw) for name, raw in sensors_raw.items()}
    return Config(sensors=sensors, datum=datum, keyframe_rate=rate, solver=solver,
                  path=path, sha256=sha256)


#: Characters a sensor name may not hold: names become CSV headers, file names and key paths.
_NAME_FORBIDDEN = frozenset(',"')


def _sensor_name(c: _Checker, name: str) -> None:
    """Refuse a sensor name that cannot stand in a CSV header or a one-line message."""
    bad = next((ch for ch in name if ch in _NAME_FORBIDDEN or not ch.isprintable()), None)
    if not name.strip() or bad is not None:
        what = "is blank" if bad is None else f"contains {bad!r}"
        raise c.fail(f"sensors.{quote(name)}", f"the sensor name {what}; sensor names become CSV "
                                              f"columns and file names: use letters, digits, "
                                              f"'_' and '-'")


def _datum(c: _Checker, raw: Any) -> Datum | None:
    """Validate ``datum:`` (``auto`` is None: the first GNSS fix)."""
    if raw == "auto":
        return None
    d = c.mapping(raw, "datum")
    if set(d) != {"lat", "lon", "alt"}:
        raise c.fail("datum", f"expected 'auto' or {{lat, lon, alt}}, got {quote(raw)}")
    datum = Datum(*(c.number(d[k], f"datum.{k}") for k in ("lat", "lon", "alt")))
    if not -90 <= datum.lat <= 90 or not -180 <= datum.lon <= 360:
        raise c.fail("datum", f"lat must be in [-90, 90] and lon in [-180, 360] degrees, "
                              f"got {datum.lat}, {datum.lon}")
    c.within(datum.alt, "datum.alt", bounds.ALTITUDE)
    return datum


def _solver(c: _Checker, raw: dict[str, Any]) -> SolverConfig:
    """Validate ``solver:``."""
    c.unknown_keys(raw, SOLVER_KEYS, "solver")
    max_it = raw.get("max_iterations", 100)
    if isinstance(max_it, float) and not max_it.is_integer():
        raise c.fail("solver.max_iterations", f"expected a whole number, got {quote(max_it)}")
    if not isinstance(raw.get("verbose", False), bool):
        raise c.fail("solver.verbose", f"expected true or false, got {quote(raw['verbose'])}")
    iterations = c.number(max_it, "solver.max_iterations", positive=True)
    c.within(iterations, "solver.max_iterations", bounds.MAX_ITERATIONS)
    tolerance = c.number(raw.get("relative_tolerance", 1e-6), "solver.relative_tolerance",
                         positive=True)
    c.within(tolerance, "solver.relative_tolerance", bounds.RELATIVE_TOLERANCE)
    return SolverConfig(max_iterations=int(iterations), relative_tolerance=tolerance,
                        verbose=bool(raw.get("verbose", False)))


def _sensor(c: _Checker, name: str, raw: Any) -> SensorConfig:
    """Validate one entry of ``sensors:``."""
    key = f"sensors.{name}"
    s = c.mapping(raw, key)
    c.unknown_keys(s, SENSOR_KEYS, key)
    kind = _kind(c, s, key)
    spec, cols = SPECS[kind], KIND_COLUMNS[kind]

    topic = c.string(s["topic"], f"{key}.topic") if "topic" in s else None
    file = c.string(s["file"], f"{key}.file") if "file" in s else None
    if topic and file:
        raise c.fail(key, "give either topic: (a bag/MCAP source) or file: (a CSV), not both")
    columns = _columns(c, s.get("columns"), key, kind, csv=bool(file))
    fields = c.strings(s.get("fields"), f"{key}.fields")
    c.unknown_keys(fields, cols.all_values + cols.variances, f"{key}.fields")
    units = _units(c, s.get("units"), key, (*spec.unit_keys, "t") if file else spec.unit_keys)
    noise = c.mapping(s.get("noise"), f"{key}.noise")
    c.unknown_keys(noise, tuple(n.name for n in spec.noise), f"{key}.noise")
    noise_f = {k: c.number(v, f"{key}.noise.{k}", positive=bounds.noise_bound(k).positive)
               for k, v in noise.items()}
    for k, v in noise_f.items():
        c.within(v, f"{key}.noise.{k}", bounds.noise_bound(k))
    params = _params(c, s.get("params"), key, kind)
    estimate = _estimate(c, s.get("estimate", []), key, kind)

    position = (c.vector3(s["position"], f"{key}.position", bounds.POSITION)
                if "position" in s else (0.0, 0.0, 0.0))
    rotation = (c.vector3(s["rotation_rpy"], f"{key}.rotation_rpy", bounds.ROTATION)
                if "rotation_rpy" in s else (0.0, 0.0, 0.0))
    if kind == SensorKind.IMU and "rotation_rpy" not in params:
        params["rotation_rpy"] = list(rotation)
    if kind in (SensorKind.GNSS, SensorKind.POSE) and "lever_arm" not in params:
        params["lever_arm"] = list(position)
    planar = s.get("planar", False)
    if not isinstance(planar, bool) or (planar and kind != SensorKind.POSE):
        raise c.fail(f"{key}.planar", "expected true or false, on a sensor of kind: pose "
                     "(true: use only x, y and yaw of its poses, for planar SLAM/amcl output)")

    stamp = s.get("stamp", "header")
    if stamp not in ("header", "log"):
        raise c.fail(f"{key}.stamp", f"expected 'header' or 'log', got {quote(stamp)}")
    robust = s.get("robust", "huber" if kind == SensorKind.GNSS else "none")
    if robust not in ROBUST_KERNELS:
        raise c.fail(f"{key}.robust",
                     f"expected one of {', '.join(ROBUST_KERNELS)}, got {quote(robust)}")
    delimiter = s.get("delimiter")
    if delimiter is not None and delimiter not in (",", ";", "\t", "whitespace"):
        raise c.fail(f"{key}.delimiter",
                     f"expected ',', ';', a tab or 'whitespace', got {quote(delimiter)}")
    msgtype = c.string(s["msgtype"], f"{key}.msgtype") if "msgtype" in s else None
    parent_frame, child_frame = _tf_frames(c, s, key, kind, topic, msgtype)

    return SensorConfig(
        name=name, kind=kind, topic=topic, file=file, columns=columns, units=units, fields=fields,
        position=position, rotation_rpy=rotation, noise=noise_f, params=params,
        estimate=estimate, stamp=stamp, robust=robust, delimiter=delimiter, msgtype=msgtype,
        planar=planar, parent_frame=parent_frame, child_frame=child_frame,
    )


def is_tf_topic(topic: str | None, msgtype: str | None = None) -> bool:
    """Tell whether a topic is a tf topic by its name (``/tf``, ``/ns/tf``) or message type."""
    if msgtype is not None:
        parts = msgtype.strip().split("/")
        return (parts[0], parts[-1]) == ("tf2_msgs", "TFMessage")
    return topic is not None and topic.rstrip("/").rsplit("/", 1)[-1] in ("tf", "tf_static")


def _tf_frames(c: _Checker, s: dict[str, Any], key: str, kind: SensorKind, topic: str | None,
               msgtype: str | None) -> tuple[str | None, str | None]:
    """Validate ``parent_frame:``/``child_frame:``: both, on a pose sensor of a tf topic.

    tf's optional leading slash is dropped. A pose sensor on a tf topic needs both keys; a
    sensor on any other topic takes neither (its poses come from the message itself).
    """
    given = [k for k in ("parent_frame", "child_frame") if k in s]
    tf = is_tf_topic(topic, msgtype)
    if not given:
        if kind == SensorKind.POSE and tf:
            raise c.fail(f"{key}.parent_frame", f"missing: a pose from tf topic {topic} needs "
                                                f"parent_frame: and child_frame: (the chain "
                                                f"whose poses it reads, e.g. map and base_link)")
        return None, None
    first = f"{key}.{given[0]}"
    if kind != SensorKind.POSE:
        raise c.fail(first, f"only a sensor of kind: pose reads its poses from tf, not kind "
                            f"{kind.value}; remove {given[0]}:")
    if topic is None:
        raise c.fail(first, "tf frames need topic: (a tf2_msgs/TFMessage topic such as /tf), "
                            "not file:")
    if not tf:
        raise c.fail(first, f"topic {topic} is not a tf topic (tf2_msgs/TFMessage); "
                            f"parent_frame:/child_frame: apply to tf topics only: remove them, "
                            f"set topic: /tf, or give msgtype: tf2_msgs/msg/TFMessage for a "
                            f"tf topic of another name")
    frames = {k: c.string(s[k], f"{key}.{k}").strip().lstrip("/") for k in given}
    for k, v in frames.items():
        if not v:
            raise c.fail(f"{key}.{k}", f"expected a frame name, got {quote(s[k])}")
    missing = [k for k in ("parent_frame", "child_frame") if k not in frames]
    if missing:
        raise c.fail(f"{key}.{missing[0]}", "missing: a pose from tf needs both parent_frame: "
                                            "and child_frame: (e.g. map and base_link)")
    if frames["parent_frame"] == frames["child_frame"]:
        raise c.fail(f"{key}.child_frame", f"is parent_frame ({frames['parent_frame']}) "
                                           f"itself; name the tracked frame, e.g. base_link")
    return frames["parent_frame"], frames["child_frame"]


def _kind(c: _Checker, s: dict[str, Any], key: str) -> SensorKind:
    """Validate a sensor's ``kind:``."""
    kinds = tuple(k.value for k in SensorKind)
    if "kind" not in s:
        raise c.fail(f"{key}.kind", f"missing; expected one of {', '.join(kinds)}")
    try:
        return SensorKind(s["kind"])
    except ValueError:
        hint = did_you_mean(str(s["kind"]), kinds)
        raise c.fail(f"{key}.kind", f"unknown kind {quote(s['kind'])}{hint}; "
                                    f"expected one of {', '.join(kinds)}") from None


def _columns(c: _Checker, raw: Any, key: str, kind: SensorKind, *, csv: bool) -> dict[str, str]:
    """Validate ``columns:``: stream column names to source columns, one complete set."""
    cols = KIND_COLUMNS[kind]
    columns = c.strings(raw, f"{key}.columns")
    c.unknown_keys(columns, ("t", *cols.all_values, *cols.variances), f"{key}.columns")
    if columns and not any(all(k in columns for k in g) for g in cols.required):
        want = " or ".join(", ".join(g) for g in cols.required)
        missing = [k for k in cols.required[0] if k not in columns]
        raise c.fail(f"{key}.columns", f"maps no complete column set for kind {kind.value} "
                                       f"(missing {', '.join(missing)}); expected t and {want}")
    if csv and columns and "t" not in columns:
        raise c.fail(f"{key}.columns.t", "missing; name the CSV column that holds the time")
    return columns


def _units(c: _Checker, raw: Any, key: str, allowed: tuple[str, ...]) -> dict[str, str]:
    """Validate ``units:``: each key's unit must be one its table knows."""
    units = c.strings(raw, f"{key}.units")
    c.unknown_keys(units, allowed, f"{key}.units")
    for k, v in units.items():
        table = UNIT_TABLES[k]
        if v not in table:
            raise c.fail(f"{key}.units.{k}", f"unknown unit {quote(v)}{did_you_mean(v, table)}; "
                                             f"expected one of {', '.join(table)}")
    return units


def _params(c: _Checker, raw: Any, key: str, kind: SensorKind) -> dict[str, Any]:
    """Validate ``params:`` (a value, or a calibration.yaml entry ``{value: ..., sigma: ...}``)."""
    spec = SPECS[kind]
    params = c.mapping(raw, f"{key}.params")
    c.unknown_keys(params, spec.param_names, f"{key}.params")
    out: dict[str, Any] = {}
    for pname, value in params.items():
        pkey = f"{key}.params.{pname}"
        if isinstance(value, dict):
            if "value" not in value:
                raise c.fail(pkey, "expected a value, or a mapping with a 'value' key")
            value = value["value"]
        try:
            arr = spec.param(pname).as_array(value)
        except (ValueError, TypeError) as err:
            shape = spec.param(pname).shape
            want = ("a number" if shape == () else "a 3x3 matrix as nested rows"
                    if shape == (3, 3) else f"a list of {shape[0]} numbers")
            msg = (str(err) if str(err).startswith("expected")
                   else f"expected {want}, got {quote(value)}")
            raise c.fail(pkey, msg) from None
        if not np.all(np.isfinite(arr)):
            raise c.fail(pkey, f"expected finite numbers, got {quote(value)}")
        c.within(arr, pkey, spec.param(pname).bound)
        out[pname] = arr.tolist()
    return out


def _estimate(c: _Checker, raw: Any, key: str, kind: SensorKind) -> tuple[str, ...]:
    """Validate ``estimate:``: the kind's parameter names, each once."""
    names = SPECS[kind].param_names
    if not isinstance(raw, list):
        raise c.fail(f"{key}.estimate", f"expected a list of parameter names, got {quote(raw)}")
    for i, p in enumerate(raw):
        if p in raw[:i]:
            raise c.fail(f"{key}.estimate[{i}]",
                         f"{quote(p)} is listed twice; list each parameter once")
        if p not in names:
            expected = ", ".join(names) or "(none: this kind has no parameters)"
            raise c.fail(f"{key}.estimate[{i}]", f"unknown parameter {quote(p)}"
                                                 f"{did_you_mean(str(p), names)} for kind "
                                                 f"{kind.value}; expected one of {expected}")
    return tuple(raw)


#: Largest config or calibration file read (a config is a few kB, a calibration.yaml tens).
MAX_FILE_BYTES = 4 << 20
#: Most YAML nodes a document may hold once its aliases are expanded (a 30-sensor config has
#: a few thousand): a "billion laughs" alias bomb is refused before anything walks it.
MAX_EXPANDED_NODES = 200_000

_SHORT = reprlib.Repr()
_SHORT.maxstring, _SHORT.maxother, _SHORT.maxlist, _SHORT.maxdict, _SHORT.maxlevel = (
    60, 60, 8, 6, 3)


def quote(value: Any) -> str:
    """Return a short repr of a config value for a message (bounded, whatever its size)."""
    return _SHORT.repr(value)


def read_limited(path: Path, what: str) -> bytes:
    """Read at most :data:`MAX_FILE_BYTES` of a file (ConfigError if larger or unreadable)."""
    try:
        with path.open("rb") as fh:
            text = fh.read(MAX_FILE_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError(str(path), "", f"no such {what} file") from None
    except OSError as err:
        raise ConfigError(str(path), "", f"cannot read the {what} ({err.strerror})") from None
    if len(text) > MAX_FILE_BYTES:
        raise ConfigError(str(path), "", f"larger than {MAX_FILE_BYTES >> 20} MiB: not a "
                                         f"{what} (a {what} is a few kB of YAML)")
    return text


def load_config(path: str | Path) -> Config:
    """Read and validate a YAML config file."""
    p = Path(path)
    if p.exists() and not p.is_file():
        raise ConfigError(str(p), "", "not a regular file; pass the config's YAML file")
    text = read_limited(p, "config")
    return parse_config(parse_yaml(text, str(p)), str(p), hashlib.sha256(text).hexdigest())


def _expanded_size(node: yaml.Node, path: str, limit: int) -> int:
    """Return how many nodes a YAML node stands for with aliases expanded (ConfigError > limit).

    Each distinct node is counted once and its size reused, so the walk is linear in the
    document even when the expansion is exponential; a node that contains itself is refused.
    """
    sizes: dict[int, int] = {}
    active: set[int] = set()

    def size(n: yaml.Node) -> int:
        key = id(n)
        if key in sizes:
            return sizes[key]
        if key in active:
            raise ConfigError(path, "", "a YAML alias refers to itself; remove the recursion")
        active.add(key)
        total = 1
        if isinstance(n, yaml.SequenceNode):
            total += sum(size(c) for c in n.value)
        elif isinstance(n, yaml.MappingNode):
            _unique_keys(n, path)
            total += sum(size(k) + size(v) for k, v in n.value)
        active.discard(key)
        if total > limit:
            raise ConfigError(path, "", f"expands to more than {limit} YAML nodes (aliases "
                                        f"repeated inside aliases?); write the values out")
        sizes[key] = total
        return total

    return size(node)


_MERGE_TAG = "tag:yaml.org,2002:merge"


def _unique_keys(node: yaml.MappingNode, path: str) -> None:
    """Refuse a mapping that gives one key twice (YAML would silently keep the last)."""
    seen: set[str] = set()
    for k, _ in node.value:
        if not isinstance(k, yaml.ScalarNode) or k.tag == _MERGE_TAG:
            continue
        if k.value in seen:
            raise ConfigError(path, "", f"key {quote(k.value)} is given twice in one mapping "
                                        f"(line {k.start_mark.line + 1}); YAML would silently "
                                        f"keep the last: give each key once")
        seen.add(k.value)


def parse_yaml(text: bytes, path: str) -> Any:
    """Parse a YAML file's bytes (ConfigError naming the file, line and column if malformed).

    The document is composed first and its expanded size bounded (:data:`MAX_EXPANDED_NODES`)
    before any Python object is built from it.
    """
    loader = None
    try:
        loader = yaml.SafeLoader(text)  # decodes the bytes: may raise a ReaderError
        node = loader.get_single_node()
        if node is None:
            return None
        _expanded_size(node, path, MAX_EXPANDED_NODES)
        return loader.construct_document(node)
    except RecursionError:
        raise ConfigError(path, "", "nested too deeply to read; flatten the YAML") from None
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(err, "problem", None) or str(err).splitlines()[0]
        raise ConfigError(path, "", f"not valid YAML{where}: {problem}") from None
    finally:
        if loader is not None:
            loader.dispose()


def dump_config(config: Config) -> str:
    """Return the effective config as YAML text (for ``config.used.yaml``)."""
    return yaml.safe_dump(config.to_dict(), sort_keys=False)
