"""Issue 14 target: a differential-drive robot, 10 min, odometry + 5 Hz poses (5 cm), no IMU.

Prints per seed the wheel radii and track width errors (%), the horizontal ATE against the
truth, and the largest |error|/sigma over every estimated parameter; then the pass line
(radii < 0.1 %, track < 0.2 %, ATE < 3 cm, every parameter within 3 sigma).
Usage: python bench/bench_odometry.py [SEEDS] [DURATION_S]
"""

from __future__ import annotations

import sys
import time

import numpy as np

from roamcal.config import parse_config
from roamcal.sim import SimOptions, simulate
from roamcal.vehicle.calibrate import calibrate


def run(seed: int, duration: float) -> dict[str, float]:
    """Calibrate one simulated drive; return its error figures."""
    opts = SimOptions(duration_s=duration, seed=seed, diff_drive=True, pose_rate_hz=5.0,
                      pose_sigma_m=0.05, leave_out=("imu", "gnss", "mag", "wheels"),
                      terrain_scale=0.0, bump_scale=0.0)
    sim = simulate(opts)
    tic = time.perf_counter()
    sol = calibrate(sim.stream, parse_config(sim.config, "<sim>"))
    truth = sim.calibration["sensors"]
    out: dict[str, float] = {"seconds": time.perf_counter() - tic,
                             "converged": float(sol.solver.converged)}
    worst = 0.0
    for p in sol.params:
        if not p.estimated or p.sigma is None:
            continue
        ref = np.asarray(truth[p.sensor][p.name]["value"], float)
        worst = max(worst, float(np.max(np.abs(np.asarray(p.value) - ref) / np.asarray(p.sigma))))
    out["max_z"] = worst
    for name in ("wheel_radius_left", "wheel_radius_right", "track_width"):
        ref = truth["diff"][name]["value"]
        out[name] = 100.0 * abs(float(sol.param("diff", name).value) / ref - 1.0)
    tr = sol.trajectory
    t = tr["t_ns"].to_numpy()
    d = [tr[a].to_numpy() - np.interp(t, sim.truth["t_ns"].to_numpy(), sim.truth[a].to_numpy())
         for a in "xy"]
    out["ate_m"] = float(np.sqrt(np.mean(d[0] ** 2 + d[1] ** 2)))
    return out


def main() -> None:
    """Run the seeds and print the table."""
    seeds = int(sys.argv[1]) if len(sys.argv) > 1 else 10
    duration = float(sys.argv[2]) if len(sys.argv) > 2 else 600.0
    print(f"{'seed':>4} {'r_left %':>9} {'r_right %':>9} {'track %':>8} {'ATE m':>7} "
          f"{'max|e|/s':>9} {'conv':>5} {'s':>6}")
    rows = []
    for seed in range(seeds):
        r = run(seed, duration)
        rows.append(r)
        print(f"{seed:>4} {r['wheel_radius_left']:>9.4f} {r['wheel_radius_right']:>9.4f} "
              f"{r['track_width']:>8.4f} {r['ate_m']:>7.4f} {r['max_z']:>9.2f} "
              f"{int(r['converged']):>5} {r['seconds']:>6.1f}", flush=True)
    ok = all(r["wheel_radius_left"] < 0.1 and r["wheel_radius_right"] < 0.1
             and r["track_width"] < 0.2 and r["ate_m"] < 0.03 and r["max_z"] < 3.0
             for r in rows)
    print(f"targets (radii < 0.1 %, track < 0.2 %, ATE < 3 cm, all within 3 sigma): "
          f"{'met' if ok else 'NOT met'} over {len(rows)} seeds")


if __name__ == "__main__":
    main()
