"""report.html: one self-contained page a person reads to judge a calibration.

Everything is inside the file: CSS inline, figures as base64 PNG ``data:`` URIs, no scripts,
no fonts, no links to anything outside (it opens offline, mails as one attachment). It is
built from a run's folder alone — calibration.yaml, residuals.json, trajectory.csv,
residuals.csv and plotdata.npz (see :mod:`roamcal.report.plotdata`) — so
``roamcal report DIR`` rebuilds it from an earlier run, and a missing optional file only leaves
its figures out.
"""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import yaml

from roamcal.errors import RoamcalError
from roamcal.fsutil import atomic_write_text
from roamcal.report.plotdata import PLOTDATA_FILE, read_plotdata
from roamcal.report.plots import all_figures
from roamcal.report.residuals import stat_rows
from roamcal.report.residuals_csv import RESIDUALS_CSV_FILE, read_residuals_csv

REPORT_FILE = "report.html"


class ReportError(RoamcalError):
    """A run folder lacks what report.html is built from."""


_CSS = """
body{font-family:-apple-system,"Segoe UI",Helvetica,Arial,sans-serif;margin:1.5em auto;
max-width:1100px;color:#222;line-height:1.35;padding:0 1em}
h1{font-size:1.5em;margin-bottom:.2em}h2{font-size:1.2em;border-bottom:1px solid #ccc;
margin-top:1.6em}table{border-collapse:collapse;font-size:.85em;margin:.5em 0}
th,td{border:1px solid #ddd;padding:3px 7px;text-align:right;vertical-align:top}
th{background:#f3f3f3}td.l,th.l{text-align:left}tr.fixed td{color:#888}
.warn{background:#fff4d6}.bad{background:#fde0e0}.ok{background:#e6f4e6}
.box{padding:.6em 1em;border-radius:6px;margin:.6em 0}
figure{margin:1em 0}figcaption{font-size:.85em;color:#555}img{max-width:100%}
code{font-size:.9em}.small{font-size:.8em;color:#555}
"""


def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _num(x: Any, digits: int = 6) -> str:
    if x is None:
        return "—"
    try:
        return f"{float(x):.{digits}g}"
    except (TypeError, ValueError):
        return _e(x)


def value_sigma(value: Any, sigma: Any) -> str:
    """Return 'v ± s' per element; matrix rows on separate lines (HTML)."""
    v = np.asarray(value if value is not None else np.nan, dtype=float)
    s = None if sigma is None else np.asarray(sigma, dtype=float)
    if v.ndim == 0:
        return _num(v) + ("" if s is None else f" ± {_num(s, 2)}")
    if v.ndim == 2:
        return "<br>".join(value_sigma(v[i], None if s is None else s[i]) for i in range(len(v)))
    parts = [_num(x) + ("" if s is None else f" ± {_num(e, 2)}")
             for x, e in zip(v, s if s is not None else [None] * len(v), strict=True)]
    return "[" + ", ".join(parts) + "]"


def calibration_table(doc: dict[str, Any]) -> str:
    """Return the calibration as an HTML table: value ± sigma, unit, state, note."""
    rows = ["<table><tr><th class=l>parameter</th><th class=l>value ± sigma</th>"
            "<th class=l>unit</th><th class=l>state</th><th class=l>note</th></tr>"]
    for sensor, params in (doc.get("sensors") or {}).items():
        if not isinstance(params, dict):
            continue
        for name, p in params.items():
            if not isinstance(p, dict):
                continue
            fixed = p.get("fixed", not p.get("estimated", True))
            state = "fixed" if fixed else ("weak" if p.get("observable") is False else
                                           "estimated")
            cls = " class=fixed" if fixed else (" class=warn" if state == "weak" else "")
            rows.append(f"<tr{cls}><td class=l><code>{_e(sensor)}.{_e(name)}</code></td>"
                        f"<td class=l>{value_sigma(p.get('value'), p.get('sigma'))}</td>"
                        f"<td class=l>{_e(p.get('unit', ''))}</td><td class=l>{state}</td>"
                        f"<td class=l>{_e(p.get('note', ''))}</td></tr>")
    rows.append("</table>")
    return "".join(rows)


def residual_table(doc: dict[str, Any]) -> str:
    """Return residual statistics per sensor component as an HTML table with noise hints."""
    head = ("sensor.component", "unit", "count", "mean", "RMS", "whitened RMS", "p50", "p95",
            "max", "down-weighted", "hint")
    rows = ["<table><tr>" + "".join(
        f"<th{' class=l' if h in ('sensor.component', 'unit', 'hint') else ''}>{h}</th>"
        for h in head) + "</tr>"]
    for r in stat_rows(doc):
        cls = " class=warn" if r["hint"] else ""
        rows.append(
            f"<tr{cls}><td class=l><code>{_e(r['sensor'])}.{_e(r['component'])}</code></td>"
            f"<td class=l>{_e(r['unit'])}</td><td>{_e(r['count'])}</td>"
            + "".join(f"<td>{_num(r[k], 3)}</td>" for k in ("mean", "rms", "whitened_rms",
                                                             "p50", "p95", "max"))
            + f"<td>{_e(r['downweighted'])}</td><td class=l>{_e(r['hint'])}</td></tr>")
    rows.append("</table>")
    return "".join(rows)


def _summary(cal: dict[str, Any], res: dict[str, Any]) -> str:
    solver = cal.get("solver") or {}
    log = cal.get("log") or {}
    converged = bool(solver.get("converged"))
    hints = [r for r in stat_rows(res) if r["hint"]]
    cls = "ok" if converged and not hints else ("bad" if not converged else "warn")
    lines = [f"solver: {_e(solver.get('method', ''))}, {_e(solver.get('iterations', '?'))} "
             f"iterations, {'converged' if converged else '<b>NOT converged</b>'}; error "
             f"{_num(solver.get('initial_error'), 4)} → {_num(solver.get('final_error'), 4)}; "
             f"{_e(solver.get('keyframes', '?'))} keyframes, {_e(solver.get('factors', '?'))} "
             f"factors, {_num(solver.get('seconds'), 3)} s"]
    if log.get("duration_s") is not None:
        lines.append(f"log span {_num(log['duration_s'], 4)} s "
                     f"(from t = {_num(log.get('start_s'), 13)} s)")
    if hints:
        lines.append(f"{len(hints)} residual component(s) suggest a noise setting to revisit "
                     "(see the residual table)")
    return f"<div class='box {cls}'>" + "<br>".join(lines) + "</div>"


def _notes(cal: dict[str, Any]) -> str:
    items = [f"<li>{_e(n)}</li>" for n in cal.get("notes") or []]
    corr = cal.get("correlations") or []
    items += [f"<li>strong correlation: <code>{_e(c.get('a'))}</code> and "
              f"<code>{_e(c.get('b'))}</code>, ρ = {_num(c.get('rho'), 3)} (the log cannot "
              "tell them apart well)</li>" for c in corr if isinstance(c, dict)]
    return "<ul>" + "".join(items) + "</ul>" if items else "<p>none</p>"


def _provenance(cal: dict[str, Any]) -> str:
    log = cal.get("log") or {}
    rows = ["<table><tr><th class=l>log</th><th>bytes</th><th class=l>SHA-256</th></tr>"]
    for f in log.get("files") or []:
        rows.append(f"<tr><td class=l>{_e(f.get('name'))}</td><td>{_e(f.get('bytes'))}</td>"
                    f"<td class=l><code>{_e(f.get('sha256'))}</code></td></tr>")
    rows.append("</table>")
    cfg = cal.get("config") or {}
    datum = cal.get("datum")
    datum_text = ("auto/none" if not datum else
                  f"lat {_num(datum.get('lat'), 10)}°, lon {_num(datum.get('lon'), 10)}°, "
                  f"alt {_num(datum.get('alt'), 6)} m")
    rows.append(f"<p class=small>config: {_e(cfg.get('path', '—'))} (SHA-256 "
                f"<code>{_e(cfg.get('sha256') or '—')}</code>)<br>datum (ENU origin): "
                f"{datum_text}<br>roamcal {_e(cal.get('roamcal_version', '?'))}, created "
                f"{_e(cal.get('created', '?'))}</p>")
    return "".join(rows)


def _figure(caption: str, png: bytes) -> str:
    data = base64.b64encode(png).decode("ascii")
    return (f"<figure><img alt='{_e(caption)}' src='data:image/png;base64,{data}'>"
            f"<figcaption>{_e(caption)}</figcaption></figure>")


SECTIONS = (("trajectory", "Trajectory"), ("residuals", "Residuals per sensor"),
            ("imu", "IMU bias"), ("magnetometer", "Magnetometer"), ("odometry", "Odometry"))


def report_html(cal: dict[str, Any], res: dict[str, Any], trajectory: pd.DataFrame,
                residuals: pd.DataFrame | None, plotdata: dict[str, np.ndarray],
                title: str = "") -> str:
    """Return the whole report page from the run's documents and tables."""
    names = ", ".join(f.get("name", "") for f in (cal.get("log") or {}).get("files") or [])
    title = title or f"roamcal calibration — {names or 'run'}"
    figures = all_figures(trajectory, residuals, plotdata)
    parts = ["<!DOCTYPE html><html lang=en><head><meta charset='utf-8'>",
             "<meta name=viewport content='width=device-width, initial-scale=1'>",
             f"<title>{_e(title)}</title><style>{_CSS}</style></head><body>",
             f"<h1>{_e(title)}</h1>", _summary(cal, res),
             "<h2>Calibration</h2>", calibration_table(cal),
             "<h2>Residual statistics</h2>",
             "<p class=small>residual = prediction − reading. Whitened RMS is the residual "
             "RMS over the noise sigma: about 1 when the noise setting fits, ≫ 1 when it is "
             "too tight, ≪ 1 when too loose.</p>", residual_table(res),
             "<h2>Notes and warnings</h2>", _notes(cal)]
    for key, heading in SECTIONS:
        chosen = [(c, p) for s, c, p in figures if s == key]
        if chosen:
            parts.append(f"<h2>{heading}</h2>")
            parts.extend(_figure(c, p) for c, p in chosen)
    parts += ["<h2>Provenance</h2>", _provenance(cal), "</body></html>\n"]
    return "".join(parts)


def _load_yaml(path: Path) -> dict[str, Any]:
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as err:
        raise ReportError(f"{path}: cannot read it ({err}); is this a roamcal run folder?"
                          ) from None
    if not isinstance(doc, dict):
        raise ReportError(f"{path}: not a calibration.yaml (expected a mapping)")
    return doc


def build_report(run_dir: str | Path) -> str:
    """Return report.html text for a run folder (ReportError when it is not one)."""
    from roamcal.report.trajectory import read_trajectory

    d = Path(run_dir)
    cal_path, traj_path = d / "calibration.yaml", d / "trajectory.csv"
    if not d.is_dir() or not cal_path.exists() or not traj_path.exists():
        raise ReportError(f"{d}: no calibration.yaml and trajectory.csv here; pass the --out "
                          "folder of a roamcal calibrate run")
    cal = _load_yaml(cal_path)
    res_path = d / "residuals.json"
    try:
        res = json.loads(res_path.read_text(encoding="utf-8")) if res_path.exists() else {}
    except (OSError, json.JSONDecodeError) as err:
        raise ReportError(f"{res_path}: not valid JSON ({err})") from None
    try:
        trajectory = read_trajectory(traj_path)
        table = (read_residuals_csv(d / RESIDUALS_CSV_FILE)
                 if (d / RESIDUALS_CSV_FILE).exists() else None)
    except (OSError, ValueError, KeyError, pd.errors.ParserError) as err:
        raise ReportError(f"{d}: cannot read the run's tables ({err})") from None
    return report_html(cal, res, trajectory, table, read_plotdata(d / PLOTDATA_FILE))


def write_report(run_dir: str | Path, out: str | Path | None = None) -> Path:
    """Build report.html from a run folder and write it atomically (default: DIR/report.html)."""
    target = Path(out) if out is not None else Path(run_dir) / REPORT_FILE
    atomic_write_text(target, build_report(run_dir))
    return target
