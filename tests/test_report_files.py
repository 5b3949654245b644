"""Files other tools read: TUM for evo, KML 2.2, GeoJSON, residuals.csv, calibration.yaml's
provenance and round trip, and atomic writing (a run killed mid-write keeps the old files)."""

from __future__ import annotations

import hashlib
import json
import math
import subprocess
import sys
import xml.etree.ElementTree as ET
from dataclasses import replace
from datetime import datetime
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from simrun import SimRun

from roamcal import pipeline
from roamcal.config import merge_calibration
from roamcal.report import OUTPUT_FILES, write_outputs
from roamcal.report.residuals import noise_hint, stat_rows
from roamcal.report.residuals_csv import RESIDUALS_CSV_COLUMNS, read_residuals_csv
from roamcal.report.trajectory import read_trajectory

KML = "{http://www.opengis.net/kml/2.2}"
GX = "{http://www.google.com/kml/ext/2.2}"


def test_every_output_file_is_written(sim_run: SimRun) -> None:
    names = {p.name for p in sim_run.out.iterdir()}
    assert names == set(OUTPUT_FILES)
    assert {p.name for p in sim_run.result.files} == set(OUTPUT_FILES)


def test_tum_is_read_by_evo_and_matches_the_csv(sim_run: SimRun) -> None:
    file_interface = pytest.importorskip("evo.tools.file_interface")
    traj = file_interface.read_tum_trajectory_file(str(sim_run.out / "trajectory.tum"))
    csv = read_trajectory(sim_run.out / "trajectory.csv")
    assert traj.num_poses == len(csv)
    assert np.allclose(traj.timestamps, csv["t"].to_numpy(), atol=1e-6, rtol=0)
    assert np.allclose(traj.positions_xyz, csv[["x", "y", "z"]].to_numpy(), atol=1e-6)
    # evo keeps quaternions w-first; the file holds them x, y, z, w (TUM order)
    assert np.allclose(traj.orientations_quat_wxyz, csv[["qw", "qx", "qy", "qz"]].to_numpy(),
                       atol=1e-8)
    assert traj.path_length > 10.0  # a real drive, not zeros


def test_tum_lines_have_eight_numbers(sim_run: SimRun) -> None:
    lines = (sim_run.out / "trajectory.tum").read_text().splitlines()
    body = [ln for ln in lines if not ln.startswith("#")]
    assert body and all(len(ln.split()) == 8 for ln in body)
    stamps = [float(ln.split()[0]) for ln in body]
    assert stamps == sorted(stamps)
    q = np.array([[float(v) for v in ln.split()[4:]] for ln in body])
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6)


def test_kml_is_kml_2_2_with_line_track_and_fixes(sim_run: SimRun) -> None:
    root = ET.parse(sim_run.out / "trajectory.kml").getroot()
    assert root.tag == f"{KML}kml"
    doc = root.find(f"{KML}Document")
    assert doc is not None
    csv = read_trajectory(sim_run.out / "trajectory.csv")
    line = doc.find(f"{KML}Placemark/{KML}LineString/{KML}coordinates")
    coords = np.array([[float(v) for v in c.split(",")] for c in line.text.split()])
    assert coords.shape == (len(csv), 3)
    # lon,lat,alt order
    assert np.allclose(coords[:, 0], csv["lon"], atol=1e-7)
    assert np.allclose(coords[:, 1], csv["lat"], atol=1e-7)
    track = doc.find(f"{KML}Placemark/{GX}Track")
    whens = [w.text for w in track.findall(f"{KML}when")]
    gcoords = track.findall(f"{GX}coord")
    assert len(whens) == len(gcoords) == len(csv)
    first = datetime.fromisoformat(whens[0].replace("Z", "+00:00"))
    assert abs(first.timestamp() - csv["t"].iloc[0]) < 1e-3
    folders = {f.findtext(f"{KML}name"): f for f in doc.findall(f"{KML}Folder")}
    fix_folder = next(f for name, f in folders.items() if name.startswith("gnss fixes"))
    fixes = fix_folder.findall(f"{KML}Placemark")
    n_fixes = len(sim_run.result.stream["gnss"])
    assert len(fixes) == n_fixes
    assert all(p.find(f"{KML}TimeStamp/{KML}when") is not None for p in fixes)
    down = sum(p.findtext(f"{KML}styleUrl") == "#outlier" for p in fixes)
    assert down == sim_run.result.solution.residuals["gnss"].table["downweighted"].sum()


def _strict(text: str) -> object:
    def bad(name: str) -> None:
        raise ValueError(f"non-JSON constant {name}")

    return json.loads(text, parse_constant=bad)


def test_geojson_is_rfc7946_lon_lat(sim_run: SimRun) -> None:
    doc = _strict((sim_run.out / "trajectory.geojson").read_text())
    assert doc["type"] == "FeatureCollection" and "crs" not in doc
    line, *points = doc["features"]
    assert line["type"] == "Feature" and line["geometry"]["type"] == "LineString"
    csv = read_trajectory(sim_run.out / "trajectory.csv")
    pos = np.array(line["geometry"]["coordinates"])
    assert pos.shape == (len(csv), 3)
    assert np.allclose(pos[:, 0], csv["lon"], atol=1e-7)
    assert np.allclose(pos[:, 1], csv["lat"], atol=1e-7)
    assert np.all(np.abs(pos[:, 0]) <= 180) and np.all(np.abs(pos[:, 1]) <= 90)
    lo, hi = np.array(doc["bbox"][:3]), np.array(doc["bbox"][3:])
    assert np.all(pos >= lo - 1e-9) and np.all(pos <= hi + 1e-9)
    assert len(points) == len(sim_run.result.stream["gnss"])
    assert all(p["geometry"]["type"] == "Point" and p["properties"]["sensor"] == "gnss"
               for p in points)
    n_down = sum(p["properties"]["downweighted"] for p in points)
    assert n_down == sim_run.result.solution.residuals["gnss"].table["downweighted"].sum()


def test_residuals_csv_columns_agree_with_the_json(sim_run: SimRun) -> None:
    header = (sim_run.out / "residuals.csv").read_text().splitlines()[0].split(",")
    assert tuple(header) == RESIDUALS_CSV_COLUMNS
    table = read_residuals_csv(sim_run.out / "residuals.csv")
    doc = json.loads((sim_run.out / "residuals.json").read_text())
    assert set(table["sensor"]) == set(doc["sensors"])
    for sensor, entry in doc["sensors"].items():
        rows = table.loc[(table["sensor"] == sensor) & ~table["outlier"]]
        for comp, c in entry["components"].items():
            part = rows.loc[rows["component"] == comp]
            assert len(part) == c["count"]
            assert math.isclose(np.sqrt(np.mean(part["residual"] ** 2)), c["rms"],
                                rel_tol=1e-5)
            if c.get("whitened_rms") is not None:
                assert math.isclose(np.sqrt(np.mean(part["whitened"] ** 2)),
                                    c["whitened_rms"], rel_tol=1e-5)
        per_reading = rows.drop_duplicates("t")
        assert per_reading["downweighted"].sum() == entry["downweighted"]


def test_calibration_yaml_carries_provenance(sim_run: SimRun) -> None:
    doc = yaml.safe_load((sim_run.out / "calibration.yaml").read_text())
    from roamcal import __version__

    assert doc["roamcal_version"] == __version__
    (entry,) = doc["log"]["files"]
    assert entry["name"] == sim_run.log.name
    assert entry["sha256"] == hashlib.sha256(sim_run.log.read_bytes()).hexdigest()
    cfg_path = Path(sim_run.config.path)
    assert doc["config"]["sha256"] == hashlib.sha256(cfg_path.read_bytes()).hexdigest()
    assert doc["log"]["duration_s"] == pytest.approx(30.0, abs=0.2)
    solver = sim_run.result.solution.solver
    assert doc["solver"]["iterations"] == solver.iterations
    assert doc["solver"]["final_error"] == pytest.approx(solver.final_error, rel=1e-9)
    assert doc["solver"]["initial_error"] == pytest.approx(solver.initial_error, rel=1e-9)
    assert doc["datum"]["lat"] == pytest.approx(sim_run.result.solution.datum.lat)
    for p in sim_run.result.solution.params:
        e = doc["sensors"][p.sensor][p.name]
        assert e["fixed"] is (not p.estimated)
        assert (e["sigma"] is None) is (not p.estimated)
        assert e["unit"] == p.unit
    pairs = sim_run.result.solution.correlations
    assert [(c["a"], c["b"]) for c in doc["correlations"]] == [(a, b) for a, b, _ in pairs]
    assert [c["rho"] for c in doc["correlations"]] == pytest.approx([r for *_, r in pairs],
                                                                    abs=1e-3)
    assert all(abs(c["rho"]) > 0.9 for c in doc["correlations"])


def test_calibration_chains_as_the_next_run_s_initial_values(sim_run: SimRun, tmp_path: Path
                                                              ) -> None:
    merged, skipped = merge_calibration(sim_run.config, sim_run.out / "calibration.yaml")
    assert not skipped
    k = sim_run.result.solution.param("wheels", "k_speed")
    assert merged.sensors["wheels"].params["k_speed"] == pytest.approx(float(k.value))
    again = pipeline.calibrate([sim_run.log], sim_run.config, tmp_path / "again",
                               calibration=sim_run.out / "calibration.yaml")
    k2 = again.solution.param("wheels", "k_speed")
    assert abs(float(k2.value) - float(k.value)) < 0.5 * float(k.sigma)


def test_noise_hints_say_which_way() -> None:
    assert "tight" in noise_hint(4.0) and "loose" in noise_hint(0.1)
    assert noise_hint(1.1) == "" and noise_hint(None) == ""
    rows = stat_rows({"sensors": {"gnss": {"downweighted": 2, "components": {
        "e": {"unit": "m", "count": 5, "whitened_rms": 3.0}}}}})
    assert rows[0]["hint"].startswith("noise too tight") and rows[0]["downweighted"] == 2
    # a component the graph holds (residual exactly 0, e.g. z without an IMU) gets no hint
    rows = stat_rows({"sensors": {"odom": {"components": {
        "vertical": {"unit": "m/s", "count": 9, "rms": 0.0, "whitened_rms": 0.0},
        "lateral": {"unit": "m/s", "count": 9, "rms": 1e-4, "whitened_rms": 0.01}}}}})
    assert [r["hint"] != "" for r in rows] == [False, True]


# ----------------------------------------------------------------------------- atomic writes


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in folder.iterdir()}


def test_failed_write_keeps_the_previous_run_whole(sim_run: SimRun, tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    import roamcal.report.html as html

    out = tmp_path / "out"
    res = sim_run.result
    write_outputs(out, res.solution, res.config, logs=[sim_run.log], stream=res.stream)
    before = _snapshot(out)

    def boom(*args: object, **kwargs: object) -> None:
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(html, "write_report", boom)
    moved = replace(res.solution, trajectory=res.solution.trajectory.assign(
        x=res.solution.trajectory["x"] + 1.0))
    with pytest.raises(RuntimeError, match="disk on fire"):
        write_outputs(out, moved, res.config, logs=[sim_run.log], stream=res.stream)
    assert _snapshot(out) == before  # nothing of the failed run, not even trajectory.csv


KILLER = r"""
import os, signal, sys
from roamcal.fsutil import atomic_open
with atomic_open(sys.argv[1]) as fh:
    fh.write("sensors:\n  half-written: ")
    fh.flush()
    os.kill(os.getpid(), signal.SIGKILL)
"""


@pytest.mark.slow  # a subprocess run; the full suite keeps it
def test_killed_mid_write_leaves_calibration_intact(sim_run: SimRun, tmp_path: Path) -> None:
    out = tmp_path / "out"
    res = sim_run.result
    write_outputs(out, res.solution, res.config, logs=[sim_run.log], stream=res.stream)
    old = (out / "calibration.yaml").read_bytes()
    proc = subprocess.run([sys.executable, "-c", KILLER, str(out / "calibration.yaml")],
                          capture_output=True, timeout=60)
    assert proc.returncode == -9
    assert (out / "calibration.yaml").read_bytes() == old
    k = float(res.solution.param("wheels", "k_speed").value)
    assert yaml.safe_load(old)["sensors"]["wheels"]["k_speed"]["value"] == pytest.approx(k)
    debris = [p.name for p in out.iterdir() if p.name.startswith(".")]
    assert debris  # the killed process could not clean up its temporary file ...
    write_outputs(out, res.solution, res.config, logs=[sim_run.log], stream=res.stream)
    assert not [p.name for p in out.iterdir() if p.name.startswith(".")]  # ... the next run did
    assert {p.name for p in out.iterdir()} == set(OUTPUT_FILES)


def test_a_run_without_positions_removes_the_earlier_map_files(sim_run: SimRun, tmp_path: Path
                                                              ) -> None:
    out = tmp_path / "out"
    res = sim_run.result
    write_outputs(out, res.solution, res.config, logs=[sim_run.log], stream=res.stream)
    assert (out / "trajectory.kml").exists()
    traj = res.solution.trajectory.drop(columns=["lat", "lon", "alt"])
    traj[["x", "y", "z"]] = np.nan
    written = write_outputs(out, replace(res.solution, trajectory=traj), res.config,
                            logs=[sim_run.log], stream=None)
    names = {p.name for p in out.iterdir()}
    assert names == {p.name for p in written}
    assert "trajectory.kml" not in names and "trajectory.geojson" not in names
    tum = pd.read_csv(out / "trajectory.tum", sep=r"\s+", comment="#", header=None)
    assert len(tum) == len(traj) and (tum[[1, 2, 3]] == 0).all().all()


def test_calibrate_prints_the_residual_statistics(sim_run: SimRun, tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch,
                                                  capsys: pytest.CaptureFixture) -> None:
    from roamcal import cli

    monkeypatch.setattr(sys, "argv", ["roamcal", "calibrate", str(sim_run.log), "--config",
                                      str(sim_run.config.path), "--out", str(tmp_path / "o")])
    monkeypatch.setenv("COLUMNS", "80")
    try:
        cli.main()
    except SystemExit as exc:
        assert not exc.code
    out = capsys.readouterr().out
    assert "residuals (" in out and "wRMS" in out
    doc = json.loads((tmp_path / "o" / "residuals.json").read_text())
    for sensor, entry in doc["sensors"].items():
        for comp in entry["components"]:
            assert f"{sensor}.{comp}" in out
    # piped (not a terminal): every row whole on one line, with its count, even at COLUMNS=80
    for sensor, entry in doc["sensors"].items():
        for comp, stats in entry["components"].items():
            row = [ln.split() for ln in out.splitlines() if ln.split()[:1] == [f"{sensor}.{comp}"]]
            assert len(row) == 1 and str(stats["count"]) in row[0], (sensor, comp)
