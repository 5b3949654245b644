"""Run the real ``roamcal`` entry point in-process, as the tests' one way to drive the CLI."""

from __future__ import annotations

import io
import sys
from contextlib import redirect_stderr, redirect_stdout

import pytest

from roamcal.cli import main


def run_cli(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], *args: object,
            columns: int | None = 200) -> tuple[int, str, str]:
    """Run ``roamcal ARGS`` through main (which maps errors to exit codes).

    Returns (exit code, stdout, stderr). ``columns`` widens rich's tables so that one table row
    stays on one line (None keeps the default width).
    """
    monkeypatch.setattr(sys, "argv", ["roamcal", *map(str, args)])
    if columns is not None:
        monkeypatch.setenv("COLUMNS", str(columns))
    code = 0
    try:
        main()
    except SystemExit as exc:
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return code, out, err


def run_main(*args: object) -> tuple[int, str, str]:
    """Run ``roamcal ARGS`` through main where no test fixtures exist (module fixtures).

    Returns (exit code, stdout, stderr), as :func:`run_cli` does.
    """
    out, err = io.StringIO(), io.StringIO()
    code = 0
    with pytest.MonkeyPatch.context() as mp, redirect_stdout(out), redirect_stderr(err):
        mp.setattr(sys, "argv", ["roamcal", *map(str, args)])
        try:
            main()
        except SystemExit as exc:
            code = int(exc.code or 0)
    return code, out.getvalue(), err.getvalue()


def refused(code: int, err: str, *names: str) -> None:
    """Assert exit 2 with one error line on stderr naming each of ``names``."""
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert code == 2, err
    assert "Traceback" not in err
    assert len(lines) == 1 and lines[0].startswith("roamcal: error: "), err
    for name in names:
        assert name in lines[0], lines[0]
