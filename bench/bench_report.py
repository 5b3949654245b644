"""Benchmark ``roamcal report``: time to rebuild report.html from a calibrate run's folder.

Usage: python bench/bench_report.py [--duration 30 300] [--repeat 3]

For each length a simulated drive is calibrated once into a temporary folder; then the page is
built from that folder ``--repeat`` times (in this process, after one warm-up build) and the
best and median wall times are printed with the page size, one JSON line per length. The
report reads only the run's files (plotdata.npz is decimated), so its time grows little with
the log; the tests check what it reads, this script how long it takes.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path


def run_one(duration: float, repeat: int) -> dict:
    """Calibrate one simulated drive and time build_report on its folder."""
    from roamcal import pipeline, sim
    from roamcal.config import load_config
    from roamcal.report.html import build_report

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        sim.simulate_to_dir(folder, sim.SimOptions(duration_s=duration, seed=0),
                            formats=("mcap",))
        out = folder / "out"
        pipeline.calibrate([folder / "drive.mcap"], load_config(folder / "config.yaml"), out)
        build_report(out)  # warm-up: imports and matplotlib's font cache
        times, size = [], 0
        for _ in range(repeat):
            tic = time.perf_counter()
            size = len(build_report(out))
            times.append(time.perf_counter() - tic)
    return {"duration_s": duration, "repeat": repeat, "best_s": round(min(times), 3),
            "median_s": round(statistics.median(times), 3), "page_bytes": size}


def main() -> None:
    """Print one JSON line per log length."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, nargs="*", default=[30.0, 300.0])
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    for d in a.duration:
        print(json.dumps(run_one(d, a.repeat)), flush=True)


if __name__ == "__main__":
    main()
