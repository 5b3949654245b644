"""report.html: one self-contained page a person reads to judge a calibration or a track run.

Everything is inside the file: CSS inline, figures as base64 PNG ``data:`` URIs, no scripts,
no fonts, no links to anything outside (it opens offline, mails as one attachment). It is
built from a run's folder alone — calibration.yaml (a track run: track.json), residuals.json,
trajectory.csv, residuals.csv and plotdata.npz (see :mod:`roamcal.report.plotdata`) — so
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

from roamcal.checks import entry_subject
from roamcal.config import load_calibration
from roamcal.errors import ConfigError, RoamcalError
from roamcal.fsutil import atomic_write_text
from roamcal.report import TRACK_FILE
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


def checks_box(checks: Any) -> str:
    """Return the built-in quality checks (a run file's ``checks:``) as the page's first box."""
    if not isinstance(checks, dict):
        return ""
    failed = [f for f in checks.get("failed") or [] if isinstance(f, dict)]
    if not failed:
        return ("<div class='box ok'>built-in quality checks passed: converged, down-weighted "
                "share, physical ranges</div>")
    accepted = checks.get("status") == "accepted"
    head = ("built-in quality checks failed, accepted as warnings (--accept-checks)" if accepted
            else "<b>built-in quality checks FAILED</b> (the command exited 1)")
    items = "".join(f"<li><code>{_e(f.get('check'))}</code> "
                    f"<code>{_e(entry_subject(f))}</code>: value {_num(f.get('value'), 4)}, limit "
                    f"{_e(f.get('limit'))}; {_e(f.get('message'))}</li>" for f in failed)
    return f"<div class='box {'warn' if accepted else 'bad'}'>{head}<ul>{items}</ul></div>"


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


def _page(title: str, body: list[str], trajectory: pd.DataFrame,
          residuals: pd.DataFrame | None, plotdata: dict[str, np.ndarray],
          tail: list[str], gains: str = "estimated") -> str:
    """Return a whole page: head, ``body``, the figure sections, then ``tail``."""
    figures = all_figures(trajectory, residuals, plotdata, gains)
    parts = ["<!DOCTYPE html><html lang=en><head><meta charset='utf-8'>",
             "<meta name=viewport content='width=device-width, initial-scale=1'>",
             f"<title>{_e(title)}</title><style>{_CSS}</style></head><body>",
             f"<h1>{_e(title)}</h1>", *body]
    for key, heading in SECTIONS:
        chosen = [(c, p) for s, c, p in figures if s == key]
        if chosen:
            parts.append(f"<h2>{heading}</h2>")
            parts.extend(_figure(c, p) for c, p in chosen)
    parts += [*tail, "</body></html>\n"]
    return "".join(parts)


def _residual_section(res: dict[str, Any]) -> list[str]:
    return ["<h2>Residual statistics</h2>",
            "<p class=small>residual = prediction − reading. Whitened RMS is the residual "
            "RMS over the noise sigma: about 1 when the noise setting fits, ≫ 1 when it is "
            "too tight, ≪ 1 when too loose.</p>", residual_table(res)]


def report_html(cal: dict[str, Any], res: dict[str, Any], trajectory: pd.DataFrame,
                residuals: pd.DataFrame | None, plotdata: dict[str, np.ndarray],
                title: str = "") -> str:
    """Return the whole report page from the run's documents and tables."""
    names = ", ".join(f.get("name", "") for f in (cal.get("log") or {}).get("files") or [])
    title = title or f"roamcal calibration — {names or 'run'}"
    body = [checks_box(cal.get("checks")), _summary(cal, res), "<h2>Calibration</h2>",
            calibration_table(cal),
            *_residual_section(res), "<h2>Notes and warnings</h2>", _notes(cal)]
    return _page(title, body, trajectory, residuals, plotdata,
                 ["<h2>Provenance</h2>", _provenance(cal)])


def _track_summary(doc: dict[str, Any], res: dict[str, Any]) -> str:
    solver = doc.get("solver") or {}
    converged = bool(solver.get("converged"))
    hints = [r for r in stat_rows(res) if r["hint"]]
    cls = "ok" if converged and not hints else ("bad" if not converged else "warn")
    source = doc.get("calibration_file") or "the calibration given"
    cal = (f"calibration held fixed from <code>{_e(source)}</code> (only the IMU biases, "
           "which are states, were estimated)" if doc.get("calibration") != "refined" else
           f"calibration refined, starting from <code>{_e(source)}</code>")
    lines = [f"{_e(doc.get('mode', '?'))} track: {_e(doc.get('keyframes', '?'))} keyframes "
             f"over {_num(doc.get('span_s'), 4)} s; {cal}",
             f"solver: {_e(solver.get('method', ''))}, {_e(solver.get('iterations', '?'))} "
             f"iterations, {'converged' if converged else '<b>NOT converged</b>'}, "
             f"{_num(solver.get('seconds'), 3)} s"]
    if hints:
        lines.append(f"{len(hints)} residual component(s) suggest a noise setting to revisit "
                     "(see the residual table)")
    return f"<div class='box {cls}'>" + "<br>".join(lines) + "</div>"


def _track_calibration(doc: dict[str, Any]) -> str:
    refined = doc.get("refined")
    if doc.get("calibration") != "refined" or not isinstance(refined, dict):
        return (f"<p>Held fixed from <code>{_e(doc.get('calibration_file') or '—')}</code>: this "
                "run did not estimate it; that file holds its values and sigmas.</p>")
    rows = ["<table><tr><th class=l>parameter</th><th class=l>value ± sigma</th></tr>"]
    rows += [f"<tr><td class=l><code>{_e(k)}</code></td><td class=l>"
             f"{value_sigma(v.get('value'), v.get('sigma'))}</td></tr>"
             for k, v in refined.items() if isinstance(v, dict)]
    return "".join([*rows, "</table>"])


_GAP_COLUMNS = (("held_out", "held-out fixes", 0), ("rms_m", "rms", 3), ("max_m", "max", 3),
                ("end_m", "at end", 3), ("fix_sigma_m", "fix sigma", 3),
                ("fix_residual_rms_m", "fix residual rms", 3), ("full_rms_m", "rms", 3),
                ("full_max_m", "max", 3), ("full_end_m", "at end", 3),
                ("dead_reckoning_m", "dead reckoning", 3), ("max_sigma_m", "max sigma", 3))


def gap_table(gaps: list[dict[str, Any]]) -> str:
    """Return the GNSS gaps of track.json as an HTML table, drift beside the fixes' noise."""
    if not gaps:
        return "<p>no GNSS gaps</p>"
    rows = ["<table><tr><th class=l rowspan=2>sensor</th><th class=l rowspan=2>window</th>"
            "<th rowspan=2>duration s</th><th rowspan=2>driven m</th>"
            "<th colspan=4>vs held-out fixes, m</th><th colspan=2>fixes' own noise, m</th>"
            "<th colspan=3>vs batch track with every fix, m</th>"
            "<th colspan=2>without fixes, m</th></tr><tr>"
            + "".join(f"<th>{h}</th>" for _, h, _ in _GAP_COLUMNS) + "</tr>"]
    for g in gaps:
        what = "cut" if g.get("cut") else "gap"
        rows.append(f"<tr><td class=l>{_e(g.get('sensor'))}</td><td class=l>{what} "
                    f"{_num(g.get('t0_s'), 5)}–{_num(g.get('t1_s'), 5)} s</td>"
                    f"<td>{_num(g.get('duration_s'), 4)}</td><td>{_num(g.get('distance_m'), 4)}"
                    "</td>" + "".join(f"<td>{_num(g.get(k), d) if d else _e(g.get(k, '—'))}</td>"
                                      for k, _, d in _GAP_COLUMNS) + "</tr>")
    return "".join([*rows, "</table>"])


def _fixed_lag(doc: dict[str, Any]) -> list[str]:
    fl = doc.get("fixed_lag")
    if not isinstance(fl, dict):
        return []
    lat = fl.get("latency_ms") or {}
    dep = fl.get("departure_from_batch_m") or {}
    items = [f"<li>{_e(fl.get('smoother'))} smoother, lag {_num(fl.get('lag_s'), 4)} s: "
             f"{_e(lat.get('updates', '?'))} updates, latency p50 {_num(lat.get('p50_ms'), 3)} ms,"
             f" p99 {_num(lat.get('p99_ms'), 3)} ms, max {_num(lat.get('max_ms'), 3)} ms</li>"]
    if dep:
        items.append(f"<li>departure from the batch track: causal rms "
                     f"{_num(dep.get('causal_rms_m'), 3)} m (max {_num(dep.get('causal_max_m'), 3)}"
                     f" m), smoothed rms {_num(dep.get('smoothed_rms_m'), 3)} m (max "
                     f"{_num(dep.get('smoothed_max_m'), 3)} m)</li>")
    return ["<h2>Fixed-lag replay</h2>", "<ul>" + "".join(items) + "</ul>"]


def track_report_html(doc: dict[str, Any], res: dict[str, Any], trajectory: pd.DataFrame,
                      residuals: pd.DataFrame | None, plotdata: dict[str, np.ndarray]) -> str:
    """Return the report page of a track run (track.json, not a calibration it did not make)."""
    title = f"roamcal track — {', '.join(doc.get('logs') or []) or 'run'}"
    notes = [*(doc.get("notes") or []),
             *(f"{k}: in the calibration but not a parameter of this config; ignored"
               for k in doc.get("skipped_calibration_entries") or [])]
    body = [checks_box(doc.get("checks")), _track_summary(doc, res), "<h2>Calibration</h2>",
            _track_calibration(doc),
            "<h2>GNSS gaps and drift</h2>",
            "<p class=small>Horizontal errors. Against held-out fixes (cut windows) the error "
            "holds the fixes' own noise, shown beside it; against the batch track that kept "
            "every fix (same calibration) it is the drift the cut caused. Without fixes: pure "
            "dead reckoning's error at the first fix after the gap, and the track's largest "
            "position sigma inside it.</p>", gap_table(doc.get("gnss_gaps") or []),
            *_fixed_lag(doc), *_residual_section(res), "<h2>Notes and warnings</h2>",
            _notes({"notes": notes})]
    tail = ["<h2>Provenance</h2>",
            f"<p class=small>logs: {_e(', '.join(doc.get('logs') or []) or '—')}<br>calibration: "
            f"{_e(doc.get('calibration_file') or '—')}<br>roamcal "
            f"{_e(doc.get('roamcal_version', '?'))}</p>"]
    gains = "refined" if doc.get("calibration") == "refined" else "held fixed"
    return _page(title, body, trajectory, residuals, plotdata, tail, gains)


def _load_yaml(path: Path) -> dict[str, Any]:
    """Read a run's calibration.yaml with the one calibration reader (ReportError if bad)."""
    try:
        return load_calibration(path)
    except ConfigError as err:
        raise ReportError(f"{err}; is this a roamcal run folder?") from None


def _load_json(path: Path) -> dict[str, Any]:
    try:
        doc = json.loads(path.read_text(encoding="utf-8")) if path.exists() else {}
    except (OSError, ValueError) as err:  # ValueError: bad JSON, or bytes that are not UTF-8
        raise ReportError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(doc, dict):
        raise ReportError(f"{path}: expected a JSON object; rerun the command that wrote it")
    return doc


def build_report(run_dir: str | Path) -> str:
    """Return report.html text for a calibrate or track run folder (ReportError otherwise).

    A folder with track.json is a track run (a calibrate run into it removes track.json).
    """
    from roamcal.report.trajectory import read_trajectory

    d = Path(run_dir)
    cal_path, traj_path, track_path = d / "calibration.yaml", d / "trajectory.csv", d / TRACK_FILE
    is_track = track_path.exists()
    if not d.is_dir() or not traj_path.exists() or not (is_track or cal_path.exists()):
        raise ReportError(f"{d}: no trajectory.csv with calibration.yaml or track.json here; "
                          "pass the --out folder of a roamcal calibrate or track run")
    head = _load_json(track_path) if is_track else _load_yaml(cal_path)
    res = _load_json(d / "residuals.json")
    try:
        trajectory = read_trajectory(traj_path)
        table = (read_residuals_csv(d / RESIDUALS_CSV_FILE)
                 if (d / RESIDUALS_CSV_FILE).exists() else None)
    except (OSError, ValueError, KeyError, pd.errors.ParserError) as err:
        raise ReportError(f"{d}: cannot read the run's tables ({err})") from None
    plot = read_plotdata(d / PLOTDATA_FILE)
    try:
        if is_track:
            return track_report_html(head, res, trajectory, table, plot)
        return report_html(head, res, trajectory, table, plot)
    except (TypeError, ValueError, KeyError, AttributeError, IndexError) as err:
        raise ReportError(f"{d}: the run's files hold values of the wrong type or shape "
                          f"({type(err).__name__}: {str(err)[:120]}); restore them, or rerun "
                          f"the command that wrote them") from None


def write_report(run_dir: str | Path, out: str | Path | None = None) -> Path:
    """Build report.html from a run folder and write it atomically (default: DIR/report.html)."""
    target = Path(out) if out is not None else Path(run_dir) / REPORT_FILE
    atomic_write_text(target, build_report(run_dir))
    return target
