"""Reading calibration.yaml back: the one reader, and a file's values merged into a config.

``calibrate --calibration``, ``track``, ``diff`` and ``batch --reference`` all read the file
through :func:`load_calibration`, so a missing or malformed file gives the same
:class:`~roamcal.errors.ConfigError` (naming the file) everywhere. The schema and the writer
are in :mod:`roamcal.report.calibration`; here only ``sensors.<name>.<param>.value``,
``.estimated``, ``sensors.<name>.kind`` and ``datum`` are read.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from roamcal.config.schema import Config, Datum
from roamcal.config.validate import parse_yaml, quote, read_limited
from roamcal.errors import ConfigError
from roamcal.models import SPECS


def load_calibration(path: str | Path, *, what: str = "calibration") -> dict[str, Any]:
    """Read a calibration.yaml (ConfigError naming the file if it is not one).

    ``what`` names the file's role in the messages, e.g. ``"reference calibration"``.
    """
    p = Path(path)
    doc = parse_yaml(read_limited(p, what), str(p))
    if not isinstance(doc, dict) or not isinstance(doc.get("sensors"), dict):
        raise ConfigError(str(p), "sensors", "not a calibration file: expected a top-level "
                                             "'sensors:' mapping (the calibration.yaml schema)")
    check_numbers(doc, p)
    return doc


def check_numbers(doc: dict[str, Any], path: str | Path) -> None:
    """Refuse parameter entries whose value or sigma is not numbers (ConfigError naming the key).

    A value or sigma is null, a number or nested lists of numbers; a sigma is not negative.
    A tampered file so fails where it is read, not as a TypeError in whatever reads it next.
    """
    for name, entries in sensor_entries(doc).items():
        for pname, entry in entries.items():
            if not isinstance(entry, dict):
                continue
            for attr in ("value", "sigma"):
                raw = entry.get(attr)
                if raw is None:
                    continue
                key = f"sensors.{name}.{pname}.{attr}"
                try:
                    arr = np.asarray(raw, dtype=np.float64)
                except (TypeError, ValueError):
                    raise ConfigError(str(path), key, f"expected a number or a list of numbers, "
                                                      f"got {quote(raw)}") from None
                if attr == "sigma" and bool(np.any(arr < 0)):
                    raise ConfigError(str(path), key, f"a sigma must not be negative, got "
                                                      f"{quote(raw)}")


def sensor_entries(doc: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Return the calibration's sensors that are mappings (kind and parameter entries)."""
    return {name: e for name, e in doc.get("sensors", {}).items() if isinstance(e, dict)}


def calibration_datum(doc: dict[str, Any]) -> Datum | None:
    """Return the calibration's datum, or None when it has none (``datum: null``)."""
    datum = doc.get("datum")
    if isinstance(datum, dict) and all(isinstance(datum.get(k), int | float)
                                       for k in ("lat", "lon", "alt")):
        return Datum(float(datum["lat"]), float(datum["lon"]), float(datum["alt"]))
    return None


def merge_calibration(config: Config, calibration: dict[str, Any] | str | Path,
                      *, estimated_only: bool = False) -> tuple[Config, list[str]]:
    """Return the config with a calibration's values as initial ``params``, and what was skipped.

    Sensors the config does not name and parameters its kind does not know are skipped (listed
    as ``sensor.param``); with ``estimated_only`` fixed parameters keep the config's values.
    """
    doc = calibration if isinstance(calibration, dict) else load_calibration(calibration)
    where = "<calibration>" if isinstance(calibration, dict) else str(calibration)
    sensors = dict(config.sensors)
    skipped: list[str] = []
    for name, entries in sensor_entries(doc).items():
        params = {k: v for k, v in entries.items() if isinstance(v, dict)}
        if name not in sensors:
            skipped.extend(f"{name}.{k}" for k in params)
            continue
        sc = sensors[name]
        spec = SPECS[sc.kind]
        new = dict(sc.params)
        for pname, entry in params.items():
            if pname not in spec.param_names or "value" not in entry or entry["value"] is None:
                skipped.append(f"{name}.{pname}")
                continue
            if estimated_only and not entry.get("estimated", True):
                continue
            try:
                arr = spec.param(pname).as_array(entry["value"])
            except (ValueError, TypeError) as err:
                raise ConfigError(where, f"sensors.{name}.{pname}.value", str(err)) from None
            if not np.all(np.isfinite(arr)):
                raise ConfigError(where, f"sensors.{name}.{pname}.value",
                                  "expected finite numbers")
            bound = spec.param(pname).bound
            why = bound.problem(arr) if bound is not None else None
            if why is not None:
                raise ConfigError(where, f"sensors.{name}.{pname}.value", why)
            new[pname] = arr.tolist()
        sensors[name] = replace(sc, params=new)
    return replace(config, sensors=sensors), skipped
