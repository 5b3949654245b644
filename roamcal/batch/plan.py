"""Plan a batch: expand folders and URL patterns into logs, name each log's folder, make jobs."""

from __future__ import annotations

import os
import unicodedata
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from roamcal.batch.errors import BatchError, one_line
from roamcal.batch.gates import Drift, Rule
from roamcal.checks import CheckFailure
from roamcal.config import Config

#: Runs one log into a folder: (local log path, config, output folder) -> message count or None.
Runner = Callable[[Path, Config, Path], "int | None"]

#: Files that are logs when found in a folder (besides ROS 2 bag folders).
LOG_SUFFIXES = (".mcap", ".bag")
_GLOB = set("*?[")


@dataclass(frozen=True)
class BatchOptions:
    """Everything a batch run needs (the CLI's options, validated)."""

    logs: tuple[str, ...]
    config: Config
    out_dir: Path
    jobs: int | None = None  # None: the machine's cores
    scheduler: str | None = None  # tcp://HOST:PORT of a Dask scheduler
    gates: tuple[Rule | Drift, ...] = ()
    junit: Path | None = None
    force: bool = False  # replace an earlier batch's outputs in out_dir
    track: bool = False  # track with a known calibration (config from tracking_config)
    runner: Runner | None = None
    timeout_s: float | None = None  # stop a log running longer (local processes only)
    accept_checks: bool = False  # failed built-in quality checks are warnings, not failures
    calibration_path: str | None = None  # --calibration (track: its failed checks carry over)
    inherited_checks: tuple[CheckFailure, ...] = ()  # that file's own failed checks


@dataclass(frozen=True)
class LogJob:
    """One log to run: where the worker reads it, its folder name, and the config to use."""

    log: str  # as the user named it (for summaries)
    source: str  # what the worker reads: an absolute path, or an fsspec URL (s3://, gs://, ...)
    stem: str  # folder name under DIR (unique within the batch)
    out_dir: str  # DIR/<stem> as the client sees it
    config: Config
    ship: bool = False  # write into a temporary folder and return the files (Dask)
    runner: Runner | None = None  # None: calibrate (or track) with roamcal's own pipeline
    track: bool = False  # track with the calibration in config instead of calibrating
    accept_checks: bool = False  # failed built-in quality checks are warnings, not failures
    calibration_path: str | None = None  # track: the calibration file, for its checks
    inherited_checks: tuple[CheckFailure, ...] = ()


def is_url(log: str) -> bool:
    """Return True for an fsspec URL (``proto://...``) other than a plain local path."""
    return "://" in log and not log.startswith("file://")


def safe_name(name: str) -> str:
    """Return ``name`` as a folder name that stays where it is put.

    Separators, control characters and undecodable bytes (surrogate escapes) become ``_``; a
    name that is empty or only dots (``.``, ``..``, ``...``) becomes ``log`` plus the dots as
    underscores, so ``...bag`` can never name the parent of ``--out``.
    """
    out = "".join("_" if ch in "/\\" or unicodedata.category(ch) in ("Cc", "Cs") else ch
                  for ch in name)
    if not out.strip("."):
        out = "log" + "_" * len(out)
    return out


def log_stem(log: str) -> str:
    """Return a log's folder name: its file stem (a ROS 2 bag folder's name), made safe."""
    path = log.removeprefix("file://")
    pure = PurePosixPath(path.split("://", 1)[-1].rstrip("/")) if is_url(log) else Path(path)
    stem = pure.stem if pure.suffix.lower() in (".mcap", ".bag", ".db3", ".csv") else pure.name
    return safe_name(stem)


def _parent_name(log: str) -> str:
    """Return the name of the folder holding a log (to tell same-named logs apart)."""
    path = log.removeprefix("file://").rstrip("/")
    parent = PurePosixPath(path.split("://", 1)[-1]).parent if is_url(log) else \
        Path(path).resolve().parent
    return safe_name(parent.name) if parent.name else "root"


def _suffix(log: str) -> str:
    """Return a log's file type for names (``mcap``, ``bag``; empty for folders)."""
    return safe_name(PurePosixPath(log.rstrip("/")).suffix.lstrip(".").lower())


def unique_stems(logs: Sequence[str]) -> list[str]:
    """Return one distinct folder name per log.

    The stem when it is unique, else ``<parent>_<stem>``, else ``<parent>_<stem>_<type>`` (a
    drive recorded as both .mcap and .bag), else a ``-N`` suffix.
    """
    names = [log_stem(x) for x in logs]
    for widen in (lambda x, s: f"{_parent_name(x)}_{s}",
                  lambda x, s: f"{s}_{_suffix(x)}" if _suffix(x) else s):
        counts = Counter(names)
        names = [widen(x, s) if counts[s] > 1 else s for x, s in zip(logs, names, strict=True)]
    seen: Counter[str] = Counter()
    out = []
    for name in names:
        seen[name] += 1
        out.append(name if seen[name] == 1 else f"{name}-{seen[name]}")
    return out


def _folder_logs(folder: Path) -> list[str]:
    """Return the logs under a folder that is not itself a log, sorted by path.

    MCAP files, ROS 1 bags and ROS 2 bag folders at any depth; a ROS 2 bag folder is one log
    (its storage files inside are not counted again).
    """
    found: list[str] = []
    for here, dirs, files in os.walk(folder):
        keep = []
        for d in sorted(dirs):
            if (Path(here) / d / "metadata.yaml").exists():
                found.append(str(Path(here) / d))
            elif not d.startswith("."):
                keep.append(d)
        dirs[:] = keep
        found += [str(Path(here) / f) for f in files if Path(f).suffix.lower() in LOG_SUFFIXES]
    return sorted(found)


def _url_glob(pattern: str) -> list[str]:
    """Expand a URL pattern with fsspec on this machine (BatchError when nothing matches)."""
    try:
        import fsspec  # optional: the [cluster] extra

        fs, path = fsspec.core.url_to_fs(pattern)
        matches = sorted(fs.glob(path))
    except ImportError:
        raise BatchError("log URLs need fsspec: pip install 'roamcal[cluster]'") from None
    except Exception as err:  # back ends raise their own types (credentials, network)
        raise BatchError(f"{pattern}: cannot list it ({type(err).__name__}: {one_line(err)})"
                         ) from None
    if not matches:
        raise BatchError(f"{pattern}: matches no log")
    proto = pattern.split("://", 1)[0]
    return [m if "://" in m else f"{proto}://{m.lstrip('/')}" for m in matches]


def expand_logs(logs: Sequence[str]) -> list[str]:
    """Expand URL patterns (``s3://bucket/drives/*.mcap``) and folders of logs into logs.

    A folder that is a ROS 2 bag stays one log; any other folder stands for the MCAP files,
    ROS 1 bags and ROS 2 bag folders under it. Plain paths are kept as given, so a
    missing file is reported as that log's failure, not as a usage error.
    """
    out: list[str] = []
    for log in logs:
        if is_url(log) and _GLOB & set(log.split("://", 1)[1]):
            out += _url_glob(log)
            continue
        path = Path(log.removeprefix("file://"))
        if not is_url(log) and path.is_dir() and not (path / "metadata.yaml").exists():
            inner = _folder_logs(path)
            if inner:
                out += inner
                continue
        out.append(log)
    return out


def log_folder(out_dir: Path, stem: str) -> Path:
    """Return ``out_dir/stem``, refusing one that resolves outside ``out_dir`` (a symlink)."""
    root = out_dir.resolve()
    target = out_dir / stem
    if target.resolve() == root or root not in target.resolve().parents:
        raise BatchError(f"{target}: resolves to {target.resolve()}, outside --out {out_dir}; "
                         f"remove that link, or pass another --out")
    return target


def plan(opts: BatchOptions) -> list[LogJob]:
    """Return one job per log of ``opts.logs`` (already expanded), in input order."""
    ship = opts.scheduler is not None
    stems = unique_stems(opts.logs)
    for stem in stems:
        log_folder(opts.out_dir, stem)
    return [LogJob(log, log if is_url(log) else str(Path(log.removeprefix("file://")).absolute()),
                   stem, str(opts.out_dir / stem), opts.config, ship=ship, runner=opts.runner,
                   track=opts.track, accept_checks=opts.accept_checks,
                   calibration_path=opts.calibration_path,
                   inherited_checks=opts.inherited_checks)
            for log, stem in zip(opts.logs, stems, strict=True)]
