"""residuals.json: per sensor, how well the solution explains its readings.

Per sensor: ``count`` (readings), ``rms`` and ``whitened_rms`` over all components, ``p50``,
``p95``, ``max`` of the per-reading whitened norm, ``downweighted`` (by the robust kernel) and
``outliers`` (rejected before the solve); per component the same in the component's unit
(``mean``, ``rms``, ``whitened_rms``, ``p50``/``p95``/``max`` of |residual|). Residual =
prediction − reading. Rejected readings are counted as outliers and left out of the statistics.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from roamcal import __version__
from roamcal.fsutil import atomic_write_text
from roamcal.solution import SensorResiduals, Solution


def _num(x: float) -> float | None:
    """Return a JSON-safe float (None for NaN or infinity)."""
    x = float(x)
    return x if math.isfinite(x) else None


def _stats(values: np.ndarray) -> dict[str, float | None]:
    """Return p50, p95, max of |values| (NaN-free input)."""
    if len(values) == 0:
        return {"p50": None, "p95": None, "max": None}
    a = np.abs(values)
    return {"p50": _num(np.percentile(a, 50)), "p95": _num(np.percentile(a, 95)),
            "max": _num(a.max())}


def sensor_stats(res: SensorResiduals) -> dict[str, Any]:
    """Return one sensor's residuals.json entry."""
    table = res.table
    outlier = (table["outlier"].to_numpy(dtype=bool) if "outlier" in table.columns
               else np.zeros(len(table), dtype=bool))
    used = table.loc[~outlier]
    comps: dict[str, Any] = {}
    raw_sq, white_sq = [], []
    white_cols = []
    for comp, unit in zip(res.components, res.units, strict=True):
        v = used[comp].to_numpy(dtype=float)
        v = v[np.isfinite(v)]
        entry: dict[str, Any] = {"unit": unit, "count": len(v),
                                 "mean": _num(v.mean()) if len(v) else None,
                                 "rms": _num(np.sqrt(np.mean(v ** 2))) if len(v) else None}
        wcol = f"w_{comp}"
        if wcol in used.columns:
            w = used[wcol].to_numpy(dtype=float)
            w = w[np.isfinite(w)]
            entry["whitened_rms"] = _num(np.sqrt(np.mean(w ** 2))) if len(w) else None
            white_sq.append(w ** 2)
            white_cols.append(wcol)
        entry.update(_stats(v))
        comps[comp] = entry
        raw_sq.append(v ** 2)
    allraw = np.concatenate(raw_sq) if raw_sq else np.zeros(0)
    allwhite = np.concatenate(white_sq) if white_sq else np.zeros(0)
    if white_cols:
        w = used.loc[:, white_cols].to_numpy(dtype=float)
        norms = np.sqrt(np.nansum(w ** 2, axis=1))
        norms = norms[np.isfinite(norms)]
    else:
        norms = np.zeros(0)
    down = int(res.downweighted)
    if "downweighted" in table.columns and not down:
        down = int(table["downweighted"].to_numpy(dtype=bool).sum())
    return {
        "kind": res.kind,
        "count": len(used),
        "rms": _num(np.sqrt(allraw.mean())) if len(allraw) else None,
        "whitened_rms": _num(np.sqrt(allwhite.mean())) if len(allwhite) else None,
        **_stats(norms),
        "downweighted": down,
        "outliers": int(outlier.sum()),
        "components": comps,
    }


def residuals_doc(solution: Solution) -> dict[str, Any]:
    """Return the residuals.json document of a solution."""
    return {
        "roamcal_version": __version__,
        "note": "residual = prediction - reading; whitened by the reading's sigma; p50/p95/max "
                "of the per-reading whitened norm (sensor) or of |residual| (component)",
        "sensors": {name: sensor_stats(r) for name, r in solution.residuals.items()},
    }


def write_residuals(path: str | Path, solution: Solution) -> Path:
    """Write residuals.json atomically; return its path."""
    atomic_write_text(path, json.dumps(residuals_doc(solution), indent=2) + "\n")
    return Path(path)


#: Whitened RMS outside [LOOSE, TIGHT] earns a hint: 1.0 means the noise setting fits.
NOISE_TIGHT, NOISE_LOOSE = 2.0, 0.5


#: Components whose whitened RMS is not a noise check: an IMU interval's preintegrated error is
#: mostly absorbed by the states it links (15 residual dims against 15 new state dims), so it
#: sits well below 1 even when the noise settings are right.
NO_HINT = frozenset({"preintegration"})


def noise_hint(whitened_rms: float | None) -> str:
    """Return a hint when the whitened RMS says the noise sigma is clearly too tight or loose."""
    if whitened_rms is None or not math.isfinite(whitened_rms):
        return ""
    if whitened_rms > NOISE_TIGHT:
        return f"noise too tight: residuals are {whitened_rms:.1f}x the sigma (raise it)"
    if whitened_rms < NOISE_LOOSE:
        return f"noise too loose: residuals are {whitened_rms:.2f}x the sigma (lower it)"
    return ""


def _held(component: dict[str, Any]) -> bool:
    """True for a component nothing else pulls on (residual exactly 0: z without an IMU, a
    planar source's z, roll and pitch): its noise setting changes nothing, so it earns no hint."""
    rms = component.get("rms")
    return rms is not None and float(rms) == 0.0


def stat_rows(doc: dict[str, Any]) -> list[dict[str, Any]]:
    """Return one row per sensor component of a residuals.json document, with its hint."""
    rows = []
    for name, s in (doc.get("sensors") or {}).items():
        for comp, c in (s.get("components") or {}).items():
            rows.append({"sensor": name, "component": comp, "unit": c.get("unit", ""),
                         "count": c.get("count"), "mean": c.get("mean"), "rms": c.get("rms"),
                         "whitened_rms": c.get("whitened_rms"), "p50": c.get("p50"),
                         "p95": c.get("p95"), "max": c.get("max"),
                         "downweighted": s.get("downweighted", 0),
                         "hint": "" if comp in NO_HINT or _held(c)
                         else noise_hint(c.get("whitened_rms"))})
    return rows


def _g(x: Any) -> str:
    return "" if x is None else f"{x:.2g}"


def terminal_table(doc: dict[str, Any]) -> Any:
    """Build a rich table of residual statistics per sensor and component (fits 80 columns).

    Noise hints go in the caption, one line per component, so the columns stay narrow.
    """
    from rich import box
    from rich.markup import escape
    from rich.table import Table

    rows = stat_rows(doc)
    hints = [f"{r['sensor']}.{r['component']}: {r['hint']}" for r in rows if r["hint"]]
    table = Table(title="residuals (prediction − reading; wRMS = whitened RMS, 1 = noise fits)",
                  title_justify="left", box=box.SIMPLE_HEAD, pad_edge=False, padding=(0, 0),
                  collapse_padding=True,
                  caption="\n".join(escape(h) for h in hints) or None, caption_justify="left")
    for col in ("sensor.component", "unit", "n", "mean", "RMS", "wRMS", "p50", "p95", "max",
                "d-w"):
        table.add_column(col, justify="left" if col in ("sensor.component", "unit") else "right",
                         no_wrap=col != "unit")
    last = None
    for r in rows:
        wr = r["whitened_rms"]
        w = "" if wr is None else (f"{wr:.2f}" if wr < 10 else f"{wr:.3g}")
        table.add_row(escape(f"{r['sensor']}.{r['component']}"), escape(r["unit"]),
                      str(r["count"]),
                      _g(r["mean"]), _g(r["rms"]), f"[yellow]{w}[/]" if r["hint"] else w,
                      _g(r["p50"]), _g(r["p95"]), _g(r["max"]),
                      str(r["downweighted"]) if r["sensor"] != last else "")
        last = r["sensor"]
    return table
