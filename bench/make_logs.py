"""Make the simulated 1, 10 and 60-minute logs the benchmarks read (into bench/logs/, git-ignored).

Usage: ``python bench/make_logs.py [--minutes 1 10 60] [--format mcap ...] [--force]``.
Each log goes to ``bench/logs/drive_<N>min/`` with its truth.yaml, truth.csv and config.yaml,
exactly as ``roamcal simulate`` writes them; existing logs are kept unless ``--force``.
Prints the time to simulate and to write each format, and the message count.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from roamcal import sim
from roamcal.fsutil import atomic_write_text
from roamcal.io import writer

LOGS = Path(__file__).resolve().parent / "logs"


def make(minutes: float, formats: list[str], seed: int, force: bool) -> None:
    """Simulate one drive and write it in each format, printing timings."""
    out = LOGS / f"drive_{minutes:g}min"
    name = "drive"
    if not force and all(sim.log_path(out, name, f).exists() for f in formats) \
            and (out / "config.yaml").exists():
        print(f"{out}: exists (use --force to remake)")
        return
    opts = sim.SimOptions(duration_s=60.0 * minutes, seed=seed)
    t0 = time.perf_counter()
    result = sim.simulate(opts)
    t_sim = time.perf_counter() - t0
    n = result.stream.n_messages
    print(f"{out.name}: simulated {n} messages in {t_sim:.2f} s")
    out.mkdir(parents=True, exist_ok=True)
    for fmt in formats:
        target = sim.log_path(out, name, fmt)
        t0 = time.perf_counter()
        if fmt == "csv":
            writer.write_csv_dir(target, result.stream, base_config=result.config)
        else:
            writer.write_log(target, result.stream, fmt, frame_ids=sim.FRAME_IDS)
        dt = time.perf_counter() - t0
        size = sum(p.stat().st_size for p in target.rglob("*")) if target.is_dir() \
            else target.stat().st_size
        print(f"  {fmt:5s} {dt:7.2f} s  {n / dt:9.0f} msg/s  {size / 1e6:8.1f} MB  {target}")
    atomic_write_text(out / "truth.yaml", writer.dump_yaml(result.calibration, "true calibration"))
    sim.write_truth_csv(out / "truth.csv", result.truth)
    atomic_write_text(out / "config.yaml", writer.dump_yaml(result.config, "config"))


def main() -> None:
    """Parse arguments and make the logs."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, nargs="+", default=[1, 10, 60])
    ap.add_argument("--format", dest="formats", nargs="+", default=["mcap"],
                    choices=list(sim.FORMATS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--force", action="store_true", help="remake logs that exist")
    args = ap.parse_args()
    for minutes in args.minutes:
        make(minutes, args.formats, args.seed, args.force)


if __name__ == "__main__":
    main()
