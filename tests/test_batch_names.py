"""Per-log folders of ``roamcal batch`` stay inside --out, whatever the logs are called."""

from __future__ import annotations

import os
import unicodedata
from pathlib import Path

import pytest
from cliutil import run_cli

from roamcal.batch import BatchError
from roamcal.batch.plan import BatchOptions, plan, unique_stems
from roamcal.config import load_config

SAMPLE_CONFIG = Path(__file__).resolve().parents[1] / "sample_logs" / "drive_60s" / "config.yaml"

HOSTILE = ["logs/...bag", "logs/..mcap", "logs/.mcap", "x/a\x01b.mcap", "y/a\\b.mcap",
           "z/drive.mcap", "w/drive.mcap", "q/\udcff.mcap", "r/\x1b[31mred.bag", "s/.bag"]


def test_folder_names_are_safe_and_unique() -> None:
    names = unique_stems(HOSTILE)
    assert len(set(names)) == len(names)
    for name in names:
        assert name and name.strip(".")  # never '', '.', '..', '...'
        assert "/" not in name and "\\" not in name and os.sep not in name
        assert not any(unicodedata.category(c) in ("Cc", "Cs") for c in name), name


def test_every_planned_folder_resolves_inside_out(tmp_path: Path) -> None:
    out = tmp_path / "out"
    opts = BatchOptions(logs=tuple(HOSTILE), config=load_config(SAMPLE_CONFIG), out_dir=out)
    for job in plan(opts):
        target = Path(job.out_dir).resolve()
        assert out.resolve() in target.parents


def test_a_symlinked_log_folder_pointing_outside_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (out / "drive").symlink_to(elsewhere, target_is_directory=True)
    opts = BatchOptions(logs=("logs/drive.mcap",), config=load_config(SAMPLE_CONFIG),
                        out_dir=out)
    with pytest.raises(BatchError, match="outside --out"):
        plan(opts)


@pytest.mark.parametrize("name", ["...bag", "..mcap"])
def test_a_log_named_dots_never_touches_the_parent_of_out(tmp_path, monkeypatch, capsys,
                                                          name: str) -> None:
    """The reported data loss: a corrupt ``...bag`` deleted an earlier run beside --out."""
    parent = tmp_path / "runs"
    parent.mkdir()
    earlier = {"calibration.yaml": "earlier: run\n", "report.html": "<html>earlier</html>"}
    for fname, text in earlier.items():
        (parent / fname).write_text(text)
    logs = tmp_path / "logs"
    logs.mkdir()
    (logs / name).write_bytes(b"not a log at all")
    out = parent / "batch"
    code, _, err = run_cli(monkeypatch, capsys, "batch", logs / name, "--config", SAMPLE_CONFIG,
                           "--out", out, "--jobs", "1")
    assert code == 2, err  # the log is bad input; the batch itself still reports
    for fname, text in earlier.items():
        assert (parent / fname).read_text() == text
    assert sorted(p.name for p in parent.iterdir()) == ["batch", *sorted(earlier)]
    assert (out / "summary.json").exists()
    inside = [p for p in out.iterdir() if p.is_dir()]
    assert all(out.resolve() in p.resolve().parents for p in inside)
