"""trajectory.kml: the track for Google Earth and GIS tools (KML 2.2, OGC 07-147r2).

The Document holds: the trajectory as a ``LineString`` (clamped to the ground), the same track
with a time per point as a ``gx:Track`` (Google's extension: Google Earth's time slider plays
it), a Folder of timestamped pose ``Point`` placemarks (at most :data:`MAX_POSE_MARKS`, for
readers without the extension) and, when given, a Folder per GNSS sensor with its fixes, those
the robust kernel down-weighted in red. Coordinates are ``lon,lat,alt`` (degrees WGS84, metres
above the ellipsoid). A run without geodetic positions (attitude-only) writes no KML.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np
import pandas as pd

from roamcal.fsutil import atomic_write_text
from roamcal.report.plotdata import stride_index

KML_NS = "http://www.opengis.net/kml/2.2"
GX_NS = "http://www.google.com/kml/ext/2.2"
KML_FILE = "trajectory.kml"
MAX_POSE_MARKS = 500
MAX_FIX_MARKS = 5000


def iso_times(t_ns: np.ndarray) -> np.ndarray:
    """Return ISO 8601 UTC timestamps with milliseconds ('2023-11-14T22:13:20.000Z')."""
    stamps = np.asarray(t_ns, dtype=np.int64).astype("datetime64[ns]")
    return np.char.add(np.datetime_as_string(stamps, unit="ms"), "Z")


def _t_ns(table: pd.DataFrame) -> np.ndarray:
    if "t_ns" in table.columns:
        return table["t_ns"].to_numpy(dtype=np.int64)
    return np.round(table["t"].to_numpy(dtype=float) * 1e9).astype(np.int64)


def geodetic(table: pd.DataFrame) -> pd.DataFrame | None:
    """Return the rows with finite lat/lon (alt 0 where unknown), or None if there are none."""
    if not {"lat", "lon"} <= set(table.columns):
        return None
    keep = np.isfinite(table["lat"].to_numpy(float)) & np.isfinite(table["lon"].to_numpy(float))
    if not keep.any():
        return None
    out = pd.DataFrame({"t_ns": _t_ns(table)[keep],
                        "lat": table["lat"].to_numpy(float)[keep],
                        "lon": table["lon"].to_numpy(float)[keep]})
    alt = (table["alt"].to_numpy(float)[keep] if "alt" in table.columns
           else np.zeros(int(keep.sum())))
    out["alt"] = np.where(np.isfinite(alt), alt, 0.0)
    if "downweighted" in table.columns:
        out["downweighted"] = table["downweighted"].to_numpy(dtype=bool)[keep]
    return out


def _coords(g: pd.DataFrame, sep: str = ",") -> list[str]:
    return [f"{lon:.8f}{sep}{lat:.8f}{sep}{alt:.3f}"
            for lon, lat, alt in g[["lon", "lat", "alt"]].to_numpy()]


def _point(name: str, when: str, coord: str, style: str) -> str:
    return (f"<Placemark><name>{escape(name)}</name><TimeStamp><when>{when}</when></TimeStamp>"
            f"<styleUrl>#{style}</styleUrl><Point><coordinates>{coord}</coordinates></Point>"
            "</Placemark>")


_STYLES = (
    '<Style id="track"><LineStyle><color>ffff7f00</color><width>3</width></LineStyle></Style>'
    '<Style id="pose"><IconStyle><scale>0.4</scale><Icon><href>'
    "http://maps.google.com/mapfiles/kml/shapes/shaded_dot.png</href></Icon></IconStyle>"
    "<LabelStyle><scale>0</scale></LabelStyle></Style>"
    '<Style id="fix"><IconStyle><color>ff00aa00</color><scale>0.5</scale><Icon><href>'
    "http://maps.google.com/mapfiles/kml/shapes/placemark_circle.png</href></Icon></IconStyle>"
    "<LabelStyle><scale>0</scale></LabelStyle></Style>"
    '<Style id="outlier"><IconStyle><color>ff0000ff</color><scale>0.8</scale><Icon><href>'
    "http://maps.google.com/mapfiles/kml/shapes/placemark_circle.png</href></Icon></IconStyle>"
    "<LabelStyle><scale>0</scale></LabelStyle></Style>"
)


def kml_text(trajectory: pd.DataFrame, fixes: Mapping[str, pd.DataFrame] | None = None,
             name: str = "roamcal trajectory") -> str | None:
    """Return the KML document, or None when the trajectory has no geodetic positions."""
    g = geodetic(trajectory)
    if g is None:
        return None
    whens = iso_times(g["t_ns"].to_numpy())
    coords = _coords(g)
    parts = [
        '<?xml version="1.0" encoding="UTF-8"?>\n',
        f'<kml xmlns="{KML_NS}" xmlns:gx="{GX_NS}"><Document>',
        f"<name>{escape(name)}</name>",
        f"<description>{len(g)} poses, {whens[0]} to {whens[-1]}</description>",
        _STYLES,
        "<Placemark><name>trajectory</name><styleUrl>#track</styleUrl>"
        "<LineString><tessellate>1</tessellate><coordinates>",
        " ".join(coords),
        "</coordinates></LineString></Placemark>",
        "<Placemark><name>trajectory (timed)</name><styleUrl>#track</styleUrl><gx:Track>",
        "".join(f"<when>{w}</when>" for w in whens),
        "".join(f"<gx:coord>{c}</gx:coord>" for c in _coords(g, " ")),
        "</gx:Track></Placemark>",
        "<Folder><name>poses</name>",
    ]
    parts.extend(_point(f"pose {i}", whens[i], coords[i], "pose")
                 for i in stride_index(len(g), MAX_POSE_MARKS))
    parts.append("</Folder>")
    for sensor, table in (fixes or {}).items():
        f = geodetic(table)
        if f is None:
            continue
        fwhen = iso_times(f["t_ns"].to_numpy())
        fcoords = _coords(f)
        down = (f["downweighted"].to_numpy(dtype=bool) if "downweighted" in f.columns
                else np.zeros(len(f), dtype=bool))
        parts.append(f"<Folder><name>{escape(sensor)} fixes ({int(down.sum())} "
                     "down-weighted)</name>")
        parts.extend(_point(f"{sensor} {'down-weighted ' if down[i] else ''}fix", fwhen[i],
                            fcoords[i], "outlier" if down[i] else "fix")
                     for i in stride_index(len(f), MAX_FIX_MARKS))
        parts.append("</Folder>")
    parts.append("</Document></kml>\n")
    return "".join(parts)


def write_kml(path: str | Path, trajectory: pd.DataFrame,
              fixes: Mapping[str, pd.DataFrame] | None = None) -> Path | None:
    """Write trajectory.kml atomically; return its path (None: no geodetic positions)."""
    text = kml_text(trajectory, fixes)
    if text is None:
        return None
    atomic_write_text(path, text)
    return Path(path)
