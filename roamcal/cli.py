"""The ``roamcal`` command line: a thin click layer over the library.

This is the only module that knows about click. Every command calls library functions; known
errors (:class:`~roamcal.errors.RoamcalError`) become one line on stderr and exit code 2
(1 for a failed quality gate); ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import click

from roamcal import __version__
from roamcal.console import make_console, print_table
from roamcal.errors import GateFailed, RoamcalError

if TYPE_CHECKING:
    from rich.console import Console

    from roamcal.batch import LogResult
    from roamcal.checks import CheckReport

err_console = make_console(stderr=True)
console = make_console()

LOGS = click.argument("logs", nargs=-1, required=True, type=click.Path(path_type=Path))
CONFIG = click.option("--config", "-c", "config_path", type=click.Path(path_type=Path),
                      help="YAML config naming the sensors (see README).")
ACCEPT_CHECKS = click.option(
    "--accept-checks", "accept_checks", is_flag=True,
    help="Take a run whose built-in quality checks fail (not converged, > 20 % of a sensor's "
         "readings down-weighted, a parameter out of its physical range, a moving IMU without "
         "a position source) as it is: the failures stay listed, as warnings, and the exit "
         "code is 0.")


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="roamcal")
@click.option("--debug", is_flag=True, help="Show tracebacks instead of one-line errors.")
@click.pass_context
def cli(ctx: click.Context, debug: bool) -> None:
    """Calibrate a ground vehicle's sensors and rebuild its trajectory from recorded logs."""
    ctx.ensure_object(dict)
    ctx.obj["debug"] = debug


def _load_config(config_path: Path | None):
    """Load the config if one was named."""
    if config_path is None:
        return None
    from roamcal.config import load_config

    return load_config(config_path)


@cli.command()
@click.option("--out", "-o", "out_dir", type=click.Path(path_type=Path), required=True,
              help="Folder to write the log, truth.yaml, truth.csv and config.yaml into.")
@click.option("--duration", type=float, default=120.0, show_default=True, help="Seconds.")
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed.")
@click.option("--format", "formats", multiple=True, default=("mcap",), show_default=True,
              type=click.Choice(["mcap", "ros1", "ros2", "csv"]),
              help="Log format(s); repeat for several.")
@click.option("--diff-drive", is_flag=True, help="Add differential-drive wheel rates.")
@click.option("--gnss-outage", type=str, default=None, metavar="T0:T1",
              help="Seconds from the start with no GNSS fixes, e.g. 60:90.")
@click.option("--gnss-sigma", type=float, default=0.3, show_default=True, help="Metres.")
@click.option("--name", type=str, default="drive", show_default=True,
              help="Base name of the log files.")
@click.option("--truth-init", is_flag=True,
              help="Start config.yaml's parameters at the truth instead of 10 % off.")
@click.option("--truth-rate", type=float, default=100.0, show_default=True,
              help="Rows per second of truth.csv (must divide the IMU's 100 Hz).")
@click.option("--gnss-lag", type=float, default=0.1, show_default=True, metavar="S",
              help="Seconds the GNSS stamps are late against the IMU clock (the truth's "
                   "time_offset; non-zero lists it under estimate: in config.yaml).")
@click.option("--wheel-lag", type=float, default=0.03, show_default=True, metavar="S",
              help="Seconds the wheel-odometry stamps are late against the IMU clock.")
def simulate(out_dir: Path, duration: float, seed: int, formats: tuple[str, ...],
             diff_drive: bool, gnss_outage: str | None, gnss_sigma: float, name: str,
             truth_init: bool, truth_rate: float, gnss_lag: float, wheel_lag: float) -> None:
    """Write a simulated drive with known ground truth and calibration."""
    from roamcal import sim
    from roamcal.fsutil import require_writable_folder, write_error

    require_writable_folder(out_dir)
    outage = sim.parse_window(gnss_outage) if gnss_outage else None
    opts = sim.SimOptions(duration_s=duration, seed=seed, diff_drive=diff_drive,
                          gnss_outage_s=outage, gnss_sigma_m=gnss_sigma,
                          truth_init=truth_init, truth_rate_hz=truth_rate,
                          gnss_lag_s=gnss_lag, wheel_lag_s=wheel_lag)
    try:
        written = sim.simulate_to_dir(out_dir, opts, formats=formats, name=name)
    except OSError as err:  # a log writer's refused write (full disk) names no file itself
        if isinstance(err, RoamcalError):
            raise
        raise write_error(out_dir, err) from None
    for path in written:
        console.print(f"wrote {path}")


@cli.command("inspect")
@LOGS
@click.option("--json", "as_json", is_flag=True, help="Print the topic list as JSON.")
@click.option("--write-config", "config_out", type=click.Path(path_type=Path), default=None,
              help="Write a starter config naming every readable topic (placements from "
                   "/tf_static).")
@click.option("--force", is_flag=True, help="Let --write-config replace an existing file.")
@CONFIG
def inspect_cmd(logs: tuple[Path, ...], as_json: bool, config_out: Path | None, force: bool,
                config_path: Path | None) -> None:
    """List each topic of the logs: type, count, rate, span, gaps, and its role.

    With --config, also import the logs as the config says, print what was read and dropped,
    and run every check calibrate makes before solving (exit 2 if it would refuse).
    """
    from roamcal import inspect as insp
    from roamcal.fsutil import check_log_paths

    check_log_paths(logs)
    config = _load_config(config_path)

    warnings: list[str] = []
    reports = insp.inspect_logs(logs, warnings)
    for text in warnings:
        err_console.print(f"roamcal: warning: {text}", markup=False, soft_wrap=True)
    if as_json:
        click.echo(insp.to_json(reports))
    else:
        for table in insp.topic_tables(reports):
            print_table(console, table)
    if config is not None:
        from roamcal.io import load_stream

        stream = load_stream(logs, config)
        insp.print_drop_summary(stream, err_console if as_json else console)
        ready = insp.check_config(stream, config)
        for text in ready.notes:
            err_console.print(f"roamcal: note: {text}", markup=False, soft_wrap=True)
        for text in ready.problems[:-1]:
            err_console.print(f"roamcal: error: {config_path}: calibrate would refuse: {text}",
                              markup=False, soft_wrap=True)
        if ready.problems:
            raise RoamcalError(f"{config_path}: calibrate would refuse: {ready.problems[-1]}")
        (err_console if as_json else console).print(
            f"{config_path}: calibrate's checks pass ({ready.pipeline} graph)")
    if config_out is not None:
        for text in insp.write_starter_config(reports, config_out, force=force):
            err_console.print(f"roamcal: warning: {text}", markup=False, soft_wrap=True)
        (err_console if as_json else console).print(f"wrote {config_out}")


@cli.command("calibrate")
@LOGS
@CONFIG
@click.option("--out", "-o", "out_dir", type=click.Path(path_type=Path), default=None,
              help="Folder for calibration.yaml, trajectory.csv/.tum/.kml/.geojson, "
                   "residuals.json/.csv, estimate.mcap, report.html, plotdata.npz and "
                   "config.used.yaml [default: ./roamcal_out/<log-stem>].")
@click.option("--force", is_flag=True,
              help="Replace the outputs of an earlier run in --out (each file atomically).")
@click.option("--calibration", "calibration_path", type=click.Path(path_type=Path),
              default=None, help="Start from an earlier calibration.yaml's values.")
@click.option("--json", "as_json", is_flag=True,
              help="Print a machine-readable summary (parameters, sigmas, convergence, checks) "
                   "to stdout instead of the tables.")
@ACCEPT_CHECKS
def calibrate_cmd(logs: tuple[Path, ...], config_path: Path | None, out_dir: Path | None,
                  force: bool, calibration_path: Path | None, as_json: bool,
                  accept_checks: bool) -> None:
    """Calibrate the sensors of one run (one or more logs) and write the results.

    Logs with GNSS or poses use the vehicle graph; a hand-held IMU (maybe with a magnetometer)
    and no position source uses the attitude-only graph (a moving vehicle needs GNSS or poses).
    A --out folder that holds an earlier run's calibration.yaml is refused (exit 2) unless
    --force. CSV logs need --config; ROS logs without one are mapped by message type. Exit 1
    when a built-in quality check fails (not converged, more than 20 % of a sensor's readings
    down-weighted, a parameter out of its physical range, a moving IMU without a position
    source); every output is still written, the failures listed first.
    """
    from rich.progress import BarColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

    from roamcal import pipeline
    from roamcal.fsutil import check_log_paths
    from roamcal.report import OUTPUT_FILES
    from roamcal.report.calibration import check_lines, terminal_table
    from roamcal.stream import MeasurementStream

    check_log_paths(logs)
    config = _load_config(config_path)
    out = out_dir if out_dir is not None else pipeline.default_out_dir(logs)
    _hold_out(out, OUTPUT_FILES)
    pipeline.check_out_dir(out, force)

    def show_stream(stream: MeasurementStream) -> None:
        try:
            from roamcal.inspect import print_drop_summary
        except ImportError:
            return
        print_drop_summary(stream, err_console)

    bar = Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(),
                   TimeElapsedColumn(), console=err_console, transient=True,
                   disable=not err_console.is_terminal)
    with bar:
        task = bar.add_task("import", total=1.0)

        def progress(stage: str, fraction: float | None) -> None:
            bar.update(task, description=stage,
                       completed=fraction if fraction is not None else None)

        result = pipeline.calibrate(logs, config, out, progress=progress,
                                    calibration=calibration_path, on_stream=show_stream,
                                    accept_checks=accept_checks)
    sol = result.solution
    if not as_json:
        for line in check_lines(result.checks):
            console.print(line, markup=False, soft_wrap=True)
    if result.auto_config and not as_json:
        console.print("no --config: sensors mapped by message type "
                      f"({', '.join(result.config.sensors)})", markup=False)
    for key in result.skipped:
        err_console.print(f"roamcal: warning: {calibration_path}: {key} is not a parameter of "
                          f"this config; ignored", markup=False, soft_wrap=True)
    if as_json:
        import json

        click.echo(json.dumps(pipeline.summary_doc(result), indent=2))
        _gate_checks(result.checks, out)
        return
    print_table(console, terminal_table(sol))
    from roamcal.report.residuals import residuals_doc
    from roamcal.report.residuals import terminal_table as residual_table

    print_table(console, residual_table(residuals_doc(sol)))
    spread = sol.extras.get("field_norm_spread")
    if isinstance(spread, dict):
        for name, s in spread.items():
            a, u = s["all"], s["undisturbed"]
            console.print(f"{name}: field-norm spread, all {a['count']} readings: "
                          f"{a['before']:.2%} raw → {a['after']:.2%} calibrated (sphere fit "
                          f"{a['sphere_fit']:.2%}); undisturbed {u['count']} (rule: "
                          f"{u['rule']}): {u['before']:.2%} → {u['after']:.2%} (sphere fit "
                          f"{u['sphere_fit']:.2%}); noise floor {s['noise_floor']:.2%}; "
                          f"{s['rejected']} readings left out of the solve as disturbance",
                          markup=False, soft_wrap=True)
    for note in sol.notes:
        console.print(f"note: {note}", markup=False, soft_wrap=True)
    t = result.seconds
    console.print(f"{result.pipeline} graph: {sol.solver.iterations} iterations, "
                  f"{'converged' if sol.solver.converged else 'NOT converged'}; "
                  f"import {t.get('load', 0):.2f} s, solve {t.get('solve', 0):.2f} s, "
                  f"write {t.get('write', 0):.2f} s", markup=False)
    console.print(f"wrote {', '.join(str(f) for f in result.files)}", markup=False,
                  soft_wrap=True)
    _gate_checks(result.checks, out)


def _gate_checks(checks: CheckReport, out: Path) -> None:
    """Exit 1 (GateFailed) when a built-in check failed and --accept-checks was not given."""
    if checks.blocking:
        raise GateFailed(f"{checks.headline()}; every output is written to {out}; pass "
                         f"--accept-checks to take the result as it is")


class _BatchProgress:
    """Show a batch's live progress bar (done, running, failed, time left) and one line per log.

    The batch's progress hook (:class:`roamcal.batch.Observer`), drawn only on a terminal.
    """

    def __init__(self, out: Console) -> None:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            SpinnerColumn,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.failed = 0
        self.progress = Progress(
            SpinnerColumn(), TextColumn("calibrating"), BarColumn(), MofNCompleteColumn(),
            TextColumn("{task.fields[running]} running, {task.fields[failed]} failed"),
            TimeElapsedColumn(), TextColumn("left"), TimeRemainingColumn(),
            console=out, transient=True, disable=not out.is_terminal)
        self.task = self.progress.add_task("batch", total=0, running=0, failed=0)

    def __enter__(self) -> _BatchProgress:
        self.progress.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.progress.stop()

    def start(self, total: int) -> None:
        """Set the number of logs."""
        self.progress.update(self.task, total=total)

    def running(self, count: int) -> None:
        """Show how many logs run now."""
        self.progress.update(self.task, running=count)

    def finished(self, result: LogResult) -> None:
        """Print the log's line and advance the bar."""
        from rich.markup import escape

        if result.ok:
            line = f"[green]ok[/]   {escape(result.stem)}  {result.duration_s:.1f} s"
        else:
            self.failed += 1
            line = f"[red]FAIL[/] {escape(result.stem)}: {escape(result.error)}"
        self.progress.console.print(line, soft_wrap=True)
        self.progress.update(self.task, advance=1, failed=self.failed)


@cli.command("batch")
@LOGS
@click.option("--config", "-c", "config_path", type=click.Path(path_type=Path), required=True,
              help="YAML config used for every log.")
@click.option("--out", "-o", "out_dir", type=click.Path(path_type=Path), required=True,
              help="Folder for DIR/<log-stem>/ outputs, summary.json and summary.csv.")
@click.option("--jobs", "-j", type=click.IntRange(min=1), default=None,
              help="Logs run at once (processes); default: the machine's cores. Not used "
                   "with --scheduler.")
@click.option("--scheduler", default=None, metavar="tcp://HOST:PORT",
              help="Run on this Dask distributed scheduler instead of local processes.")
@click.option("--fail-on", "fail_on", multiple=True, metavar="RULE",
              help="Fail when RULE holds, e.g. gnss.whitened_rms>2 or wheels.k_speed.sigma>0.001;"
                   " repeat for several.")
@click.option("--reference", type=click.Path(path_type=Path), default=None,
              help="Reference calibration.yaml for --max-drift.")
@click.option("--max-drift", "max_drift", multiple=True, metavar="PARAM=LIMIT",
              help="Fail when a parameter drifts from --reference by more than LIMIT "
                   "(a number, N% or Nsigma), e.g. wheels.k_speed=0.5%; repeat for several.")
@click.option("--junit", "junit_path", type=click.Path(path_type=Path), default=None,
              help="Write a JUnit XML report (one test case per log and gate).")
@click.option("--calibration", "calibration_path", type=click.Path(path_type=Path),
              default=None, help="Start every log from an earlier calibration.yaml's values "
                                 "(with --track: the calibration to hold fixed).")
@click.option("--track", "track_mode", is_flag=True,
              help="Run `roamcal track` on each log with --calibration instead of calibrate.")
@click.option("--force", is_flag=True,
              help="Replace the outputs of an earlier batch in --out.")
@click.option("--timeout-per-log", "timeout_s", type=click.FloatRange(min=0, min_open=True),
              default=None, metavar="SECONDS",
              help="Stop a log that runs longer (its process is killed) and record it as "
                   "timed out; local processes only [default: no limit].")
@ACCEPT_CHECKS
def batch_cmd(logs: tuple[Path, ...], config_path: Path, out_dir: Path, jobs: int | None,
              scheduler: str | None, fail_on: tuple[str, ...], reference: Path | None,
              max_drift: tuple[str, ...], junit_path: Path | None,
              calibration_path: Path | None, track_mode: bool, force: bool,
              timeout_s: float | None, accept_checks: bool) -> None:
    """Calibrate many logs in parallel, check quality gates, write summaries (and JUnit).

    Exit code 0 when every log ran and every gate passed, 1 when a gate or a built-in quality
    check failed (as calibrate's), 2 when a log could not be calibrated (the others still run)
    or the options are wrong.
    """
    from roamcal import batch as bt

    config = _load_config(config_path)
    inherited: tuple = ()
    if track_mode and calibration_path is None:
        raise click.UsageError("--track needs --calibration CALIBRATION.yaml")
    if calibration_path is not None:  # merged here, so Dask workers need not see the file
        from roamcal.config import merge_calibration
        from roamcal.track import tracking_config

        config, skipped = (tracking_config(config, calibration_path) if track_mode
                           else merge_calibration(config, calibration_path))
        if track_mode:  # the calibration's own failed checks carry over to every track
            from roamcal.checks import calibration_failures
            from roamcal.config import load_calibration

            inherited = tuple(calibration_failures(load_calibration(calibration_path),
                                                   str(calibration_path)))
        for key in skipped:
            err_console.print(f"roamcal: warning: {calibration_path}: {key} is not a parameter "
                              f"of this config; ignored", markup=False, soft_wrap=True)
    rules = bt.parse_gates(fail_on, max_drift, reference, config, track=track_mode)
    opts = bt.BatchOptions(logs=tuple(str(x) for x in logs), config=config, out_dir=out_dir,
                           jobs=jobs, scheduler=scheduler, gates=tuple(rules), junit=junit_path,
                           force=force, track=track_mode, timeout_s=timeout_s,
                           accept_checks=accept_checks,
                           calibration_path=str(calibration_path) if track_mode else None,
                           inherited_checks=inherited)
    with _BatchProgress(err_console) as progress:
        outcome = bt.run_batch(opts, progress)
    for gate in outcome.gate_failures:
        err_console.print(f"gate failed: {gate.log}: {gate.message}", markup=False,
                          soft_wrap=True)
    verdict = bt.describe(outcome)
    console.print(f"wrote {out_dir / 'summary.json'}, {out_dir / 'summary.csv'}"
                  + (f", {junit_path}" if junit_path else ""), markup=False)
    if outcome.exit_code == 2:
        raise bt.BatchError(verdict)
    if outcome.exit_code == 1:
        raise GateFailed(verdict)
    console.print(verdict, markup=False)


@cli.command("report")
@click.argument("run_dir", type=click.Path(path_type=Path))
@click.option("--out", "-o", "out_path", type=click.Path(path_type=Path), default=None,
              help="Where to write the HTML [default: RUN_DIR/report.html].")
def report_cmd(run_dir: Path, out_path: Path | None) -> None:
    """Rebuild report.html from the files of an earlier calibrate or track run in RUN_DIR.

    Reads calibration.yaml (a track run: track.json), residuals.json, trajectory.csv,
    residuals.csv and plotdata.npz; the page is one self-contained file (figures embedded, no
    external links).
    """
    from roamcal.report.html import write_report

    target = write_report(run_dir, out_path)
    console.print(f"wrote {target}", markup=False, soft_wrap=True)


@cli.command("diff")
@click.argument("calibration_a", type=click.Path(path_type=Path))
@click.argument("calibration_b", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print the comparison as JSON.")
@click.option("--fail-above", "fail_above", type=float, default=None, metavar="SIGMAS",
              help="Exit 1 when any parameter differs by more than SIGMAS sigmas.")
def diff_cmd(calibration_a: Path, calibration_b: Path, as_json: bool,
             fail_above: float | None) -> None:
    """Compare two calibration.yaml files parameter by parameter, in sigmas.

    Δ = B − A per element, and Δ/σ with σ = √(σA² + σB²); |Δ/σ| > 3 is flagged.
    """
    import json

    from roamcal.report import diff

    diffs = diff.compare_files(calibration_a, calibration_b)
    doc = diff.diff_doc(diffs, calibration_a, calibration_b)
    if as_json:
        click.echo(json.dumps(doc, indent=2))
    else:
        print_table(console, diff.terminal_table(diffs, calibration_a, calibration_b))
    diff.gate(diffs, fail_above)  # exit 1 over the threshold; 2 for NaN or nothing compared


@cli.command("track")
@LOGS
@click.option("--calibration", "calibration_path", type=click.Path(path_type=Path),
              required=True, help="calibration.yaml from roamcal calibrate (held fixed).")
@CONFIG
@click.option("--out", "-o", "out_dir", type=click.Path(path_type=Path), default=None,
              help="Folder for trajectory.csv/.tum/.kml/.geojson, residuals.json/.csv, "
                   "track.json, estimate.mcap, report.html, plotdata.npz and config.used.yaml "
                   "[default: ./roamcal_out/<log-stem>-track].")
@click.option("--refine", is_flag=True,
              help="Let the calibration move, starting from the file's values.")
@click.option("--mode", type=click.Choice(["batch", "fixed-lag"]), default="batch",
              show_default=True, help="Batch smoothing, or a fixed-lag replay as a real-time "
                                      "tracker would run.")
@click.option("--lag", "lag_s", type=click.FloatRange(min=0, min_open=True), default=5.0,
              show_default=True, help="Fixed-lag window, seconds.")
@click.option("--smoother", type=click.Choice(["incremental", "batch"]), default="incremental",
              show_default=True, help="GTSAM's IncrementalFixedLagSmoother (iSAM2) or "
                                      "BatchFixedLagSmoother.")
@click.option("--drop-gnss", "drop", multiple=True, metavar="T0:T1",
              help="Cut GNSS fixes from T0 to T1 seconds after the log start (simulate an "
                   "outage; the report gives the drift against them); repeat for several.")
@click.option("--force", is_flag=True, help="Write into a folder holding a calibrate run.")
@ACCEPT_CHECKS
def track_cmd(logs: tuple[Path, ...], calibration_path: Path, config_path: Path | None,
              out_dir: Path | None, refine: bool, mode: str, lag_s: float, smoother: str,
              drop: tuple[str, ...], force: bool, accept_checks: bool) -> None:
    """Rebuild the trajectory of a drive with a known calibration.

    Without --config, the config.used.yaml beside the calibration is used (else ROS topics are
    mapped by message type). Writes trajectory.csv, trajectory.tum (evo), trajectory.kml and
    .geojson, residuals.json/.csv, track.json (GNSS gaps and drift; fixed-lag latency and
    departure from the batch track) and report.html, atomically as calibrate does; fixed-lag
    mode adds trajectory_causal.csv/.tum. With --drop-gnss the drift is given against the
    held-out fixes (beside their own noise) and against the batch track that kept every fix.
    The built-in quality checks run as in calibrate (exit 1 unless --accept-checks).
    """
    from roamcal import track as tk

    options = tk.TrackOptions(mode=tk.TrackMode(mode), refine=refine, lag_s=lag_s,
                              smoother=smoother, drop_gnss=tk.parse_windows(drop),
                              accept_checks=accept_checks)
    from roamcal.fsutil import check_log_paths

    check_log_paths(logs)
    first = logs[0]
    out = out_dir if out_dir is not None else (
        Path("roamcal_out") / f"{first.name if first.is_dir() else first.stem}-track")
    _hold_out(out, tk.TRACK_FILES)
    config = tk.load_tracking_config(calibration_path, config_path)
    if (out / "calibration.yaml").exists() and not force:
        raise tk.TrackError(f"{out} holds a calibrate run (calibration.yaml): its "
                            f"trajectory.csv would be replaced; pass another --out, or --force")
    with err_console.status("tracking", spinner="dots") if err_console.is_terminal else \
            _nullcontext():
        result = tk.track(logs, calibration_path, config, options, out)
    for key in result.skipped:
        err_console.print(f"roamcal: warning: {calibration_path}: {key} is not a parameter of "
                          f"this config; ignored", markup=False, soft_wrap=True)
    for line in tk.summary_lines(result):
        console.print(line, markup=False, soft_wrap=True)
    console.print(f"wrote {', '.join(str(f) for f in result.files)}", markup=False,
                  soft_wrap=True)
    if result.solution.checks is not None:
        _gate_checks(result.solution.checks, out)


def _hold_out(out: Path, names: Sequence[str]) -> None:
    """Refuse an unusable --out, hold its lock until the command ends, check the file names.

    FolderInUse when another run holds it; WriteError when a folder stands where one of
    ``names`` (the files the run writes) goes.
    """
    from roamcal.fsutil import folder_lock, require_writable_folder
    from roamcal.report import check_targets

    require_writable_folder(out)
    click.get_current_context().with_resource(folder_lock(out))
    check_targets(out, names)


def _nullcontext():
    """Return a do-nothing context manager."""
    import contextlib

    return contextlib.nullcontext()


def main() -> None:
    """Entry point: run the CLI, turning known errors into one line and an exit code."""
    debug = "--debug" in sys.argv[1:]
    try:
        cli.main(standalone_mode=False)
        sys.stdout.flush()  # a full disk under a redirected stdout fails here, not at exit
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    except click.Abort:
        err_console.print("roamcal: aborted")
        sys.exit(130)
    except click.ClickException as exc:
        exc.show()
        sys.exit(2)
    except GateFailed as exc:
        if debug:
            raise
        err_console.print(f"roamcal: quality gate failed: {exc}", soft_wrap=True, markup=False)
        sys.exit(1)
    except RoamcalError as exc:
        if debug:
            raise
        err_console.print(f"roamcal: error: {exc}", soft_wrap=True, markup=False)
        sys.exit(2)
    except KeyboardInterrupt:
        err_console.print("roamcal: interrupted")
        sys.exit(130)
    except OSError as exc:  # the system refused a read or write the library did not expect
        if debug:
            raise
        _quiet_stdout()
        from roamcal.fsutil import write_problem

        line = (f"{exc.filename}: {write_problem(exc)}" if exc.filename else
                f"the system refused a read or write ({exc.strerror or type(exc).__name__}); "
                f"is stdout redirected to a full or read-only disk?")
        err_console.print(f"roamcal: error: {line}", soft_wrap=True, markup=False)
        sys.exit(2)


def _quiet_stdout() -> None:
    """Point stdout at /dev/null, so that a stdout the disk refused fails no second time."""
    import os

    with contextlib.suppress(OSError, ValueError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
