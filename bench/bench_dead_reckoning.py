"""IMU + diff-drive wheels without a position source: track width and speed scale over seeds.

Issue 14's target: track width < 0.5 %, the speed scale reported as not observable or with an
honest sigma. Each seed simulates a drive, drops GNSS, magnetometer and Ackermann wheels, and
calibrates through the vehicle graph (roamcal.vehicle.dead_reckoning).

    python bench/bench_dead_reckoning.py [--seeds 5] [--minutes 5]
"""

from __future__ import annotations

import argparse
import copy
import time

import numpy as np

from roamcal.config import parse_config
from roamcal.errors import SolveError
from roamcal.sim import SimOptions, simulate
from roamcal.stream import MeasurementStream
from roamcal.vehicle.calibrate import calibrate


def run(seed: int, minutes: float) -> dict[str, float] | None:
    """Return the errors and sigmas of one seed's drive."""
    sim = simulate(SimOptions(duration_s=60.0 * minutes, seed=seed, diff_drive=True))
    stream = MeasurementStream()
    for name in ("imu", "diff"):
        stream.add(sim.stream[name])
    doc = copy.deepcopy(sim.config)
    doc["sensors"] = {k: v for k, v in doc["sensors"].items() if k in ("imu", "diff")}
    tic = time.perf_counter()
    try:
        sol = calibrate(stream, parse_config(doc, "<bench>"))
    except SolveError as e:  # reported, not hidden: the 5 min drives hit this today
        print(f"seed {seed}: {e}", flush=True)
        return None
    out = {"seconds": time.perf_counter() - tic, "converged": float(sol.solver.converged)}
    true = sim.calibration["sensors"]["diff"]
    for name in ("track_width", "wheel_radius_left", "wheel_radius_right"):
        p = sol.param("diff", name)
        t = float(true[name]["value"])
        out[name] = (float(p.value) - t) / t
        out[name + "_sigma"] = float(p.sigma) / t if p.sigma is not None else float("nan")
    return out


def main() -> None:
    """Print one row per seed and the summary."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--minutes", type=float, default=5.0)
    args = ap.parse_args()
    print(f"{'seed':>4} {'track err %':>11} {'sigma %':>8} {'r_l err %':>10} {'sigma %':>8} "
          f"{'r_r err %':>10} {'sigma %':>8} {'conv':>4} {'s':>6}")
    rows = []
    for seed in range(args.seeds):
        r = run(seed, args.minutes)
        if r is None:
            continue
        rows.append(r)
        print(f"{seed:4d} {100 * r['track_width']:11.3f} {100 * r['track_width_sigma']:8.3f} "
              f"{100 * r['wheel_radius_left']:10.3f} {100 * r['wheel_radius_left_sigma']:8.3f} "
              f"{100 * r['wheel_radius_right']:10.3f} {100 * r['wheel_radius_right_sigma']:8.3f} "
              f"{int(r['converged']):4d} {r['seconds']:6.1f}", flush=True)
    if not rows:
        return
    tw = np.array([r["track_width"] for r in rows])
    z = tw / np.array([r["track_width_sigma"] for r in rows])
    print(f"track width: max |err| {100 * np.abs(tw).max():.3f} %, max |err|/sigma "
          f"{np.abs(z).max():.2f}")


if __name__ == "__main__":
    main()
