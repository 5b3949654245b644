"""Output writers: one module per file a run leaves in its folder.

``calibration`` (calibration.yaml; roamcal.config reads one back), ``trajectory``
(trajectory.csv), ``residuals`` (residuals.json), ``tum`` (trajectory.tum), ``kml``
(trajectory.kml), ``geojson`` (trajectory.geojson), ``residuals_csv`` (residuals.csv),
``plotdata`` (plotdata.npz: what the report plots), ``html`` (report.html, with ``plots``),
``foxglove`` (estimate.mcap: the estimate in Foxglove's schemas, beside the log), ``diff``
(comparing two calibrations). Batch runs' own outputs (summary, JUnit) live in roamcal.batch.
:func:`write_outputs` writes a calibrate run's files through :func:`write_staged`, which
``roamcal track`` uses too (roamcal.track.write_outputs).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

from roamcal.config import Config, dump_config
from roamcal.fsutil import WriteError, atomic_write_text, folder_lock, write_error, write_problem
from roamcal.solution import Solution
from roamcal.stream import MeasurementStream

CALIBRATION_FILE = "calibration.yaml"
TRAJECTORY_FILE = "trajectory.csv"
RESIDUALS_FILE = "residuals.json"
CONFIG_USED_FILE = "config.used.yaml"
TUM_FILE = "trajectory.tum"
KML_FILE = "trajectory.kml"
GEOJSON_FILE = "trajectory.geojson"
RESIDUALS_CSV_FILE = "residuals.csv"
PLOTDATA_FILE = "plotdata.npz"
REPORT_FILE = "report.html"
ESTIMATE_MCAP_FILE = "estimate.mcap"
OUTPUT_FILES = (CALIBRATION_FILE, TRAJECTORY_FILE, RESIDUALS_FILE, CONFIG_USED_FILE, TUM_FILE,
                KML_FILE, GEOJSON_FILE, RESIDUALS_CSV_FILE, PLOTDATA_FILE, REPORT_FILE,
                ESTIMATE_MCAP_FILE)
TRACK_FILE = "track.json"
CAUSAL_FILES = ("trajectory_causal.csv", "trajectory_causal.tum")
#: What only ``roamcal track`` writes (a calibrate run into the folder removes them).
TRACK_ONLY_FILES = (TRACK_FILE, *CAUSAL_FILES)
_STAGE_PREFIX = ".roamcal-stage-"


def clear_debris(out: Path, names: Sequence[str]) -> None:
    """Remove what a killed earlier run left: staging folders and atomic-write temporaries."""
    for path in out.glob(f"{_STAGE_PREFIX}*"):
        shutil.rmtree(path, ignore_errors=True)
    for name in names:
        for tmp in out.glob(f".{name}.*.tmp"):
            with contextlib.suppress(OSError):
                tmp.unlink()


def write_run_files(stage: Path, solution: Solution, config: Config,
                    stream: MeasurementStream | None) -> None:
    """Write what calibrate and track runs share: trajectories, map files, residuals, plot data.

    Into ``stage`` (a staging folder): trajectory.csv/.tum/.kml/.geojson, residuals.json/.csv,
    plotdata.npz and config.used.yaml (the KML and GeoJSON only where positions are geodetic).
    """
    from roamcal.report import geojson, kml, plotdata, residuals, residuals_csv, trajectory, tum

    trajectory.write_trajectory(stage / TRAJECTORY_FILE, solution.trajectory)
    tum.write_tum(stage / TUM_FILE, solution.trajectory)
    fixes = (plotdata.gnss_fixes(stream, solution, solution.datum) if stream is not None
             else {})
    kml.write_kml(stage / KML_FILE, solution.trajectory, fixes)
    geojson.write_geojson(stage / GEOJSON_FILE, solution.trajectory, fixes)
    residuals.write_residuals(stage / RESIDUALS_FILE, solution)
    residuals_csv.write_residuals_csv(stage / RESIDUALS_CSV_FILE, solution)
    plotdata.write_plotdata(stage / PLOTDATA_FILE, plotdata.plot_data(solution, stream))
    atomic_write_text(stage / CONFIG_USED_FILE, dump_config(config))


def _write_all(stage: Path, solution: Solution, config: Config, logs: Sequence[str | Path],
               stream: MeasurementStream | None) -> list[str]:
    """Write every output file into the staging folder; return their names, calibration last."""
    from roamcal.report import calibration, foxglove, html

    write_run_files(stage, solution, config, stream)
    foxglove.write_estimate_mcap(stage / ESTIMATE_MCAP_FILE, solution, stream, config)
    calibration.write_calibration(stage / CALIBRATION_FILE, solution, config=config,
                                  logs=logs, stream=stream)
    html.write_report(stage)
    names = [n for n in OUTPUT_FILES if (stage / n).exists() and n != CALIBRATION_FILE]
    return [*names, CALIBRATION_FILE]


def write_staged(out_dir: str | Path, write: Callable[[Path], Sequence[str]],
                 owned: Sequence[str]) -> list[Path]:
    """Write a run's files through a staging folder inside ``out_dir``; list them.

    ``write`` writes the files into the staging folder it is given and returns their names in
    the order they are to be renamed into place (the one that marks a finished run last). A file
    of ``owned`` that this run does not make (e.g. the KML of a vehicle run, replaced by an
    attitude-only one) is removed, so two runs never mix.

    The set switches as a whole or not at all: every target is checked before the first rename
    (a folder in a file's place is refused with :class:`WriteError`, the earlier files
    untouched), and each earlier file is moved aside into the staging folder rather than
    overwritten, so a rename the file system still refuses puts every earlier file back. A
    folder of files swapped by one rename would change where the files live (and --out holds
    other runs' files, a batch's log folders), so the check-and-roll-back is used instead.
    The folder's lock (:func:`roamcal.fsutil.folder_lock`) is held throughout.
    """
    out = Path(out_dir)
    with folder_lock(out):
        clear_debris(out, owned)
        try:
            stage = Path(tempfile.mkdtemp(prefix=_STAGE_PREFIX, dir=out))
        except OSError as err:
            raise write_error(out, err) from None
        try:
            names = _write_stage(stage, out, write)
            stale = [n for n in owned if n not in names and os.path.lexists(out / n)
                     and not _is_folder(out / n)]
            check_targets(out, names)
            _swap(stage, out, names, stale)
        finally:
            shutil.rmtree(stage, ignore_errors=True)
    return [out / n for n in names]


def _write_stage(stage: Path, out: Path, write: Callable[[Path], Sequence[str]]) -> list[str]:
    """Run ``write`` into the staging folder; a refused write names the file in ``out``."""
    try:
        return list(write(stage))
    except WriteError as err:
        raise WriteError(str(err).replace(f"{stage}{os.sep}", f"{out}{os.sep}")) from None
    except OSError as err:
        name = Path(err.filename).name if isinstance(err.filename, str) else ""
        raise write_error(out / name if name else out, err) from None


def _is_folder(path: Path) -> bool:
    """Return True for a real folder (a link to one is replaced like a file)."""
    return path.is_dir() and not path.is_symlink()


def check_targets(out: Path, names: Sequence[str]) -> None:
    """Refuse (WriteError) a folder standing where an output file goes; nothing is renamed.

    The CLI calls it before the solve too, where the run's file names are known.
    """
    for name in names:
        if _is_folder(out / name):
            raise WriteError(f"{out / name}: is a folder where roamcal writes its {name}; "
                             f"remove or rename it and run again (the earlier outputs in {out} "
                             f"are unchanged)")


def _swap(stage: Path, out: Path, names: Sequence[str], stale: Sequence[str]) -> None:
    """Move the earlier files aside and the staged ones into place; undo all on any failure."""
    aside = stage / ".previous"
    aside.mkdir()
    undo: list[tuple[Path, Path]] = []  # (from, to) renames that put the folder back
    current = out
    try:
        for name in stale:
            current = out / name
            os.replace(current, aside / name)
            undo.append((aside / name, current))
        for name in names:
            current = out / name
            if os.path.lexists(current):
                os.replace(current, aside / name)
                undo.append((aside / name, current))
            os.replace(stage / name, current)
            undo.append((current, stage / name))
    except OSError as err:
        for src, dst in reversed(undo):
            with contextlib.suppress(OSError):
                os.replace(src, dst)
        raise WriteError(f"{current}: cannot put it in place ({write_problem(err)}); the "
                         f"earlier outputs in {out} are unchanged") from None


def write_outputs(out_dir: str | Path, solution: Solution, config: Config,
                  logs: Sequence[str | Path] = (),
                  stream: MeasurementStream | None = None) -> list[Path]:
    """Write the calibrate run's output files (OUTPUT_FILES, those that apply); list them.

    Through :func:`write_staged`, calibration.yaml last; a track run's own files left in the
    folder (track.json, trajectory_causal.*) are removed.
    """
    return write_staged(out_dir, lambda stage: _write_all(stage, solution, config, logs, stream),
                        (*OUTPUT_FILES, *TRACK_ONLY_FILES))


__all__ = ["CALIBRATION_FILE", "CAUSAL_FILES", "CONFIG_USED_FILE", "ESTIMATE_MCAP_FILE",
           "GEOJSON_FILE", "KML_FILE", "OUTPUT_FILES", "PLOTDATA_FILE", "REPORT_FILE",
           "RESIDUALS_CSV_FILE", "RESIDUALS_FILE",
           "TRACK_FILE", "TRACK_ONLY_FILES", "TRAJECTORY_FILE", "TUM_FILE", "check_targets",
           "clear_debris",
           "write_outputs",
           "write_run_files", "write_staged"]
