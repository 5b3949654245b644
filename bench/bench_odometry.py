"""Issue 14 target: a differential-drive robot, 10 min, odometry + 5 Hz poses (5 cm), no IMU.

Prints per seed the wheel radii and track width errors (%), the horizontal ATE against the
truth, and the largest |error|/sigma over every estimated parameter; then the pass line
(radii < 0.1 %, track < 0.2 %, ATE < 3 cm, every parameter within 3 sigma). Then the same
log tracked in fixed-lag mode (5 s, iSAM2) with that calibration: the causal and smoothed
horizontal ATE and the median per-update latency.
Usage: python bench/bench_odometry.py [SEEDS] [DURATION_S]
"""

from __future__ import annotations

import sys
import time

import numpy as np

from roamcal.config import parse_config
from roamcal.report.calibration import calibration_doc
from roamcal.sim import SimOptions, simulate
from roamcal.track import TrackMode, TrackOptions, track_stream, tracking_config
from roamcal.vehicle.calibrate import calibrate


def ate(traj, truth) -> float:
    """Return the horizontal RMS distance of a trajectory table from the truth (m)."""
    t = traj["t_ns"].to_numpy()
    d = [traj[a].to_numpy() - np.interp(t, truth["t_ns"].to_numpy(), truth[a].to_numpy())
         for a in "xy"]
    return float(np.sqrt(np.mean(d[0] ** 2 + d[1] ** 2)))


def run(seed: int, duration: float) -> dict[str, float]:
    """Calibrate one simulated drive; return its error figures."""
    opts = SimOptions(duration_s=duration, seed=seed, diff_drive=True, pose_rate_hz=5.0,
                      pose_sigma_m=0.05, leave_out=("imu", "gnss", "mag", "wheels"),
                      terrain_scale=0.0, bump_scale=0.0)
    sim = simulate(opts)
    tic = time.perf_counter()
    config = parse_config(sim.config, "<sim>")
    sol = calibrate(sim.stream, config)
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
    out["ate_m"] = ate(sol.trajectory, sim.truth)
    fixed, _ = tracking_config(config, calibration_doc(sol, config=config))
    res = track_stream(sim.stream, fixed, TrackOptions(mode=TrackMode.FIXED_LAG, lag_s=5.0,
                                                       sigmas=False))
    out["causal_m"] = ate(res.fixed_lag.causal, sim.truth)
    out["smoothed_m"] = ate(res.fixed_lag.smoothed, sim.truth)
    out["p50_ms"] = res.fixed_lag.latency_stats()["p50_ms"]
    return out


def main() -> None:
    """Run the seeds and print the table."""
    seeds = int(sys.argv[1]) if len(sys.argv) > 1 else 10
    duration = float(sys.argv[2]) if len(sys.argv) > 2 else 600.0
    print(f"{'seed':>4} {'r_left %':>9} {'r_right %':>9} {'track %':>8} {'ATE m':>7} "
          f"{'max|e|/s':>9} {'conv':>5} {'s':>6} {'FL causal m':>11} {'FL smooth m':>11} "
          f"{'p50 ms':>6}")
    rows = []
    for seed in range(seeds):
        r = run(seed, duration)
        rows.append(r)
        print(f"{seed:>4} {r['wheel_radius_left']:>9.4f} {r['wheel_radius_right']:>9.4f} "
              f"{r['track_width']:>8.4f} {r['ate_m']:>7.4f} {r['max_z']:>9.2f} "
              f"{int(r['converged']):>5} {r['seconds']:>6.1f} {r['causal_m']:>11.4f} "
              f"{r['smoothed_m']:>11.4f} {r['p50_ms']:>6.2f}", flush=True)
    ok = all(r["wheel_radius_left"] < 0.1 and r["wheel_radius_right"] < 0.1
             and r["track_width"] < 0.2 and r["ate_m"] < 0.03 and r["max_z"] < 3.0
             for r in rows)
    print(f"targets (radii < 0.1 %, track < 0.2 %, ATE < 3 cm, all within 3 sigma): "
          f"{'met' if ok else 'NOT met'} over {len(rows)} seeds")


if __name__ == "__main__":
    main()
