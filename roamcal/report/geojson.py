"""trajectory.geojson: the track and the GNSS fixes as GeoJSON (RFC 7946).

A FeatureCollection: one ``LineString`` feature (the trajectory, properties ``start``/``end``
ISO 8601 UTC and ``poses``), then one ``Point`` feature per GNSS fix (properties ``sensor``,
``time``, ``downweighted``). Positions are ``[lon, lat, alt]`` (WGS84 degrees, metres above
the ellipsoid), the RFC's order; no ``crs`` member (RFC 7946 §4). A run without geodetic
positions (attitude-only) writes no GeoJSON.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from roamcal.fsutil import atomic_write_text
from roamcal.report.kml import MAX_FIX_MARKS, geodetic, iso_times
from roamcal.report.plotdata import stride_index

GEOJSON_FILE = "trajectory.geojson"


def _positions(g: pd.DataFrame) -> list[list[float]]:
    arr = g[["lon", "lat", "alt"]].to_numpy(dtype=float)
    return [[round(lon, 8), round(lat, 8), round(alt, 3)] for lon, lat, alt in arr]


def _bbox(features: list[dict[str, Any]]) -> list[float]:
    """Return [west, south, low, east, north, high] over every feature's positions."""
    pos = []
    for f in features:
        c = f["geometry"]["coordinates"]
        pos.extend(c if f["geometry"]["type"] == "LineString" else [c])
    arr = np.asarray(pos, dtype=float)
    return [*map(float, arr.min(axis=0)), *map(float, arr.max(axis=0))]


def geojson_doc(trajectory: pd.DataFrame, fixes: Mapping[str, pd.DataFrame] | None = None
                ) -> dict[str, Any] | None:
    """Return the FeatureCollection, or None when the trajectory has no geodetic positions."""
    g = geodetic(trajectory)
    if g is None:
        return None
    whens = iso_times(g["t_ns"].to_numpy())
    features: list[dict[str, Any]] = [{
        "type": "Feature",
        "geometry": {"type": "LineString", "coordinates": _positions(g)},
        "properties": {"name": "trajectory", "start": str(whens[0]), "end": str(whens[-1]),
                       "poses": len(g)},
    }]
    for sensor, table in (fixes or {}).items():
        f = geodetic(table)
        if f is None:
            continue
        idx = stride_index(len(f), MAX_FIX_MARKS)
        f = f.iloc[idx]
        fwhen = iso_times(f["t_ns"].to_numpy())
        down = (f["downweighted"].to_numpy(dtype=bool) if "downweighted" in f.columns
                else np.zeros(len(f), dtype=bool))
        for pos, when, dw in zip(_positions(f), fwhen, down, strict=True):
            features.append({"type": "Feature",
                             "geometry": {"type": "Point", "coordinates": pos},
                             "properties": {"sensor": sensor, "time": str(when),
                                            "downweighted": bool(dw)}})
    return {"type": "FeatureCollection", "bbox": _bbox(features), "features": features}


def write_geojson(path: str | Path, trajectory: pd.DataFrame,
                  fixes: Mapping[str, pd.DataFrame] | None = None) -> Path | None:
    """Write trajectory.geojson atomically; return its path (None: no geodetic positions)."""
    doc = geojson_doc(trajectory, fixes)
    if doc is None:
        return None
    atomic_write_text(path, json.dumps(doc, separators=(",", ":"), allow_nan=False) + "\n")
    return Path(path)
