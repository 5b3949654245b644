"""report.html: one self-contained file (embedded PNGs, no scripts or outside links) that shows
the calibration, the residual statistics and the figures; ``roamcal report DIR`` rebuilds it."""

from __future__ import annotations

import base64
import re
import shutil
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
import yaml
from cliutil import run_cli
from simrun import SimRun

from roamcal.report.html import build_report
from roamcal.report.plotdata import MAX_POINTS, read_plotdata, stride_index

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


class _Page(HTMLParser):
    """Collect tags and the attributes that could point outside the file."""

    def __init__(self) -> None:
        super().__init__()
        self.tags: list[str] = []
        self.refs: list[tuple[str, str, str]] = []
        self.images: list[str] = []
        self.style = ""
        self._in_style = False

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.tags.append(tag)
        self._in_style = tag == "style"
        for name, value in attrs:
            if name in ("src", "href", "srcset", "data", "action", "poster") and value:
                self.refs.append((tag, name, value))
            if tag == "img" and name == "src" and value:
                self.images.append(value)

    def handle_endtag(self, tag: str) -> None:
        self._in_style = False

    def handle_data(self, data: str) -> None:
        if self._in_style:
            self.style += data


def _page(path: Path) -> _Page:
    page = _Page()
    page.feed(path.read_text(encoding="utf-8"))
    return page


def test_report_is_one_file_with_embedded_images_and_no_outside_links(sim_run: SimRun) -> None:
    page = _page(sim_run.out / "report.html")
    assert "script" not in page.tags and "link" not in page.tags and "iframe" not in page.tags
    assert all(value.startswith("data:image/png;base64,") for _, _, value in page.refs)
    assert "url(" not in page.style and "@import" not in page.style
    assert len(page.images) >= 8
    for src in page.images:
        assert base64.b64decode(src.split(",", 1)[1]).startswith(PNG_MAGIC)
    text = re.sub(r"data:image/png;base64,[A-Za-z0-9+/=]+", "", (sim_run.out / "report.html")
                  .read_text(encoding="utf-8"))
    assert "http://" not in text and "https://" not in text


def test_report_shows_calibration_residuals_and_every_figure(sim_run: SimRun) -> None:
    text = (sim_run.out / "report.html").read_text(encoding="utf-8")
    cal = yaml.safe_load((sim_run.out / "calibration.yaml").read_text())
    for sensor, params in cal["sensors"].items():
        for name, entry in params.items():
            if isinstance(entry, dict):
                assert f"{sensor}.{name}" in text
    k = cal["sensors"]["wheels"]["k_speed"]
    assert f"{k['value']:.6g} ± {k['sigma']:.2g}" in text
    for sensor in sim_run.result.solution.residuals:
        assert f"{sensor}: whitened residuals" in text  # a figure per sensor
    for caption in ("Top view", "Altitude", "IMU bias over time",
                    "mag: readings before and after calibration",
                    "wheels: speed from the odometry"):
        assert caption in text
    assert "whitened RMS" in text and "Provenance" in text
    assert cal["log"]["files"][0]["sha256"] in text


def test_plotdata_is_decimated_and_holds_the_magnetometer_before_and_after(sim_run: SimRun
                                                                           ) -> None:
    data = read_plotdata(sim_run.out / "plotdata.npz")
    assert all(len(v) <= MAX_POINTS for v in data.values() if v.ndim)
    raw, cal = data["mag/mag/raw"], data["mag/mag/calibrated"]
    spread = [np.std(np.linalg.norm(a, axis=1)) / np.median(np.linalg.norm(a, axis=1))
              for a in (raw, cal)]
    assert spread[1] < 0.5 * spread[0]  # calibration makes the field norm steadier
    est, pred = data["odom/wheels/estimated"], data["odom/wheels/predicted"]
    ok = np.isfinite(est)
    assert np.sqrt(np.mean((est[ok] - pred[ok]) ** 2)) < 0.1  # m/s: gains explain the speed
    assert data["gnss/gnss/downweighted"].sum() == \
        sim_run.result.solution.residuals["gnss"].table["downweighted"].sum()
    idx = stride_index(1_000_000, 4000)
    assert len(idx) <= 4000 and idx[0] == 0 and idx[-1] == 999_999


def _cli(args: list[str], monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
         ) -> tuple[int, str, str]:
    return run_cli(monkeypatch, capsys, *args, columns=None)


def _page_text(text: str) -> _Page:
    page = _Page()
    page.feed(text)
    return page


def test_report_command_rebuilds_the_page_from_the_folder(sim_run: SimRun, tmp_path: Path,
                                                          monkeypatch, capsys) -> None:
    run_dir = tmp_path / "out"
    shutil.copytree(sim_run.out, run_dir)
    original = (run_dir / "report.html").read_bytes()
    (run_dir / "report.html").unlink()
    code, out, _ = _cli(["report", str(run_dir)], monkeypatch, capsys)
    assert code == 0 and "report.html" in out
    rebuilt = (run_dir / "report.html").read_bytes()
    assert rebuilt == original  # the same files give the same page, figures and tables alike
    other = tmp_path / "elsewhere.html"
    code, _, _ = _cli(["report", str(run_dir), "--out", str(other)], monkeypatch, capsys)
    assert code == 0 and other.read_bytes() == rebuilt
    assert {p.name for p in run_dir.iterdir()} == {p.name for p in sim_run.out.iterdir()}


BUILD = """
import sys
from pathlib import Path
from roamcal.report.html import build_report
Path(sys.argv[2]).write_text(build_report(Path(sys.argv[1])), encoding="utf-8")
print(*sys.modules)
"""


@pytest.mark.slow  # a subprocess run; the full suite keeps it
def test_report_is_built_from_the_run_folder_alone(sim_run: SimRun, tmp_path: Path) -> None:
    """The page comes from the run's files: no log read, no solve, no GTSAM (it stays quick).

    How long it takes is bench/bench_report.py's figure.
    """
    run_dir = tmp_path / "run"
    shutil.copytree(sim_run.out, run_dir)  # a folder away from the log
    page = tmp_path / "page.html"
    proc = subprocess.run([sys.executable, "-c", BUILD, str(run_dir), str(page)],
                          capture_output=True, text=True, timeout=120, check=True)
    assert page.read_bytes() == (sim_run.out / "report.html").read_bytes()
    loaded = set(proc.stdout.split())
    heavy = {m for m in loaded if m.split(".")[0] in ("gtsam", "mcap", "rosbags")
             or m.startswith(("roamcal.io", "roamcal.vehicle", "roamcal.attitude",
                              "roamcal.pipeline"))}
    assert not heavy, sorted(heavy)


def test_report_of_a_folder_that_is_not_a_run_says_so(tmp_path: Path, monkeypatch, capsys
                                                      ) -> None:
    code, _, err = _cli(["report", str(tmp_path)], monkeypatch, capsys)
    assert code == 2
    assert "calibration.yaml" in err and "Traceback" not in err


def test_report_of_an_older_run_without_plot_files_still_builds(sim_run: SimRun, tmp_path: Path
                                                                ) -> None:
    old = tmp_path / "old"
    shutil.copytree(sim_run.out, old)
    (old / "plotdata.npz").unlink()
    (old / "residuals.csv").unlink()
    page = _page_text(build_report(old))
    assert 1 <= len(page.images) < len(_page(sim_run.out / "report.html").images)
    assert "wheels.k_speed" in build_report(old)


def test_residual_plot_of_held_components_warns_nothing() -> None:
    """A planar pose source holds z, roll and pitch: their residuals are all NaN-whitened."""
    import warnings

    import pandas as pd

    from roamcal.report.plots import residual_figure

    t = np.arange(20.0)
    rows = [{"sensor": "pose", "component": c, "t": ti, "residual": r, "whitened": w,
             "outlier": False, "downweighted": False}
            for ti in t for c, r, w in (("x", 0.01 * ti, 0.2 * ti), ("z", 0.0, np.nan))]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        png = residual_figure(pd.DataFrame(rows), "pose", 0.0)
    assert png is not None and png[:4] == b"\x89PNG"
