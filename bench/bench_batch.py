"""Benchmark `roamcal batch`: wall time of --jobs 1 and --jobs 2 over simulated logs, speed-up.

Usage: python bench/bench_batch.py [--logs 4] [--duration 120] [--repeat 1]

Simulates the logs once into bench/logs/batch/ (kept between runs), then runs the CLI as a user
would (a fresh process each time, so worker start-up and imports are included) and prints the
wall time of each setting, the mean per-log time the batch reported, and the speed-up.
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


def run(logs: list[Path], config: Path, jobs: int) -> tuple[float, dict]:
    """Run the batch CLI once; return wall seconds and summary.json."""
    with tempfile.TemporaryDirectory(prefix="bench-batch-") as tmp:
        cmd = [sys.executable, "-c", "from roamcal.cli import main; main()", "batch",
               *map(str, logs), "--config", str(config), "--out", tmp, "--jobs", str(jobs)]
        tic = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        wall = time.perf_counter() - tic
        if proc.returncode != 0:
            sys.exit(f"roamcal batch --jobs {jobs} exited {proc.returncode}:\n{proc.stderr}")
        return wall, json.loads((Path(tmp) / "summary.json").read_text())


def main() -> None:
    """Parse options, run both settings, print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", type=int, default=4)
    ap.add_argument("--duration", type=float, default=120.0, help="seconds per simulated log")
    ap.add_argument("--repeat", type=int, default=1, help="runs per setting (best is kept)")
    args = ap.parse_args()
    logs = make_logs(HERE / "logs" / "batch", args.logs, args.duration)
    config = logs[0].parent / "config.yaml"
    print(f"{args.logs} simulated logs of {args.duration:g} s each")
    print(f"{'jobs':>4}  {'wall s':>7}  {'per-log s':>9}  {'logs/min':>8}")
    best: dict[int, float] = {}
    for jobs in (1, 2):
        walls, per_log = [], []
        for _ in range(args.repeat):
            wall, doc = run(logs, config, jobs)
            walls.append(wall)
            per_log += [e["duration_s"] for e in doc["logs"]]
        best[jobs] = min(walls)
        print(f"{jobs:>4}  {best[jobs]:7.2f}  {statistics.mean(per_log):9.2f}  "
              f"{60 * args.logs / best[jobs]:8.1f}")
    print(f"speed-up of --jobs 2 over --jobs 1: {best[1] / best[2]:.2f}x")


if __name__ == "__main__":
    main()
