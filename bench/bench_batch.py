"""Benchmark `roamcal batch`: wall time of --jobs 1 and --jobs 2 over simulated logs, speed-up.

Usage: python bench/bench_batch.py [--logs 4] [--duration 300] [--repeat 1] [--dask]

Simulates the logs once into bench/logs/batch/ (kept between runs), then runs the CLI as a user
would (a fresh process each time, so worker start-up and imports are included) and prints the
wall time of each setting, the mean per-log time the batch reported, and the speed-up.
``--dask`` adds a run on a 2-worker LocalCluster on loopback (``--scheduler``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from roamcal import sim

HERE = Path(__file__).resolve().parent


def make_logs(root: Path, n: int, duration: float) -> list[Path]:
    """Simulate n drives (seeds 0..n-1) unless already there; return their MCAP paths."""
    logs = []
    for seed in range(n):
        folder = root / f"drive_{int(duration)}s_seed{seed}"
        log = folder / "drive.mcap"
        if not log.exists():
            sim.simulate_to_dir(folder, sim.SimOptions(duration_s=duration, seed=seed),
                                formats=("mcap",))
        logs.append(log)
    return logs


def run(logs: list[Path], config: Path, *how: str) -> tuple[float, dict]:
    """Run the batch CLI once (``how``: --jobs N or --scheduler ADDR); return wall s, summary."""
    with tempfile.TemporaryDirectory(prefix="bench-batch-") as tmp:
        cmd = [sys.executable, "-c", "from roamcal.cli import main; main()", "batch",
               *map(str, logs), "--config", str(config), "--out", tmp, *how]
        tic = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        wall = time.perf_counter() - tic
        if proc.returncode != 0:
            sys.exit(f"roamcal batch {' '.join(how)} exited {proc.returncode}:\n{proc.stderr}")
        return wall, json.loads((Path(tmp) / "summary.json").read_text())


def row(label: str, walls: list[float], per_log: list[float], n: int) -> float:
    """Print one table row; return the best wall time."""
    best = min(walls)
    print(f"{label:>12}  {best:7.2f}  {statistics.mean(per_log):9.2f}  {60 * n / best:8.1f}")
    return best


def main() -> None:
    """Parse options, run both settings, print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", type=int, default=4)
    ap.add_argument("--duration", type=float, default=300.0, help="seconds per simulated log")
    ap.add_argument("--repeat", type=int, default=1, help="runs per setting (best is kept)")
    ap.add_argument("--dask", action="store_true", help="also run on a 2-worker LocalCluster")
    args = ap.parse_args()
    logs = make_logs(HERE / "logs" / "batch", args.logs, args.duration)
    config = logs[0].parent / "config.yaml"
    print(f"{args.logs} simulated logs of {args.duration:g} s each")
    print(f"{'run':>12}  {'wall s':>7}  {'per-log s':>9}  {'logs/min':>8}")
    settings = [("--jobs 1", ("--jobs", "1")), ("--jobs 2", ("--jobs", "2"))]
    best: dict[str, float] = {}
    cluster = None
    if args.dask:
        from distributed import LocalCluster

        cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                               host="127.0.0.1", dashboard_address=None)
        settings.append(("dask 2x1", ("--scheduler", cluster.scheduler_address)))
    try:
        for label, how in settings:
            walls, per_log = [], []
            for _ in range(args.repeat):
                wall, doc = run(logs, config, *how)
                walls.append(wall)
                per_log += [e["duration_s"] for e in doc["logs"]]
            best[label] = row(label, walls, per_log, args.logs)
    finally:
        if cluster is not None:
            cluster.close()
    print(f"speed-up of --jobs 2 over --jobs 1: {best['--jobs 1'] / best['--jobs 2']:.2f}x")


if __name__ == "__main__":
    main()
