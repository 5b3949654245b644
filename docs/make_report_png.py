"""Regenerate docs/report.png: the top of the report of the README's quick start.

Runs the README's calibrate command on ``sample_logs/drive_60s`` into a temporary folder, then
takes a screenshot of its report.html with headless Chromium (Debian's ``chromium`` package)
and stores it as an 8-bit palette PNG. Run from the project root:

    python docs/make_report_png.py
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_logs" / "drive_60s"
TARGET = ROOT / "docs" / "report.png"
WIDTH, HEIGHT = 1000, 1850  # the page's top: summary, calibration, residuals, notes, track


def chromium() -> str:
    """Return the Chromium executable (SystemExit naming the package when it is missing)."""
    for name in ("chromium", "chromium-browser", "google-chrome"):
        found = shutil.which(name)
        if found:
            return found
    sys.exit("docs/make_report_png.py: no Chromium found; install it (apt-get install chromium)")


def main() -> None:
    """Calibrate the sample log, screenshot its report, write docs/report.png."""
    browser = chromium()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "drive_60s"
        subprocess.run([sys.executable, "-m", "roamcal", "calibrate",
                        str(SAMPLE / "drive.mcap"), "--config", str(SAMPLE / "config.yaml"),
                        "--out", str(out)], check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
        shot = Path(tmp) / "shot.png"
        subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu",
                        "--disable-background-networking", "--disable-component-update",
                        "--disable-sync", "--no-first-run", "--hide-scrollbars",
                        f"--user-data-dir={Path(tmp) / 'profile'}",
                        f"--window-size={WIDTH},{HEIGHT}", f"--screenshot={shot}",
                        (out / "report.html").as_uri()],
                       check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        image = Image.open(shot).convert("RGB").quantize(colors=256)
        image.save(TARGET, optimize=True)
    print(f"wrote {TARGET.relative_to(ROOT)} ({TARGET.stat().st_size // 1024} KiB)")


if __name__ == "__main__":
    main()
